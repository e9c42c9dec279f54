"""The network model every solver reads: `Feeder`, a balanced radial network as plain arrays, and `FeederError`.

`simulator.physics.feeders` builds it from the paper's tables and CSV files, `simulator.physics.grids` from
pandapower networks.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

__all__ = ["Feeder", "FeederError"]


class FeederError(ValueError):
    """Feeder tables that cannot describe a valid radial network: ``problems`` lists every one found, each
    naming its row; the message joins them."""

    def __init__(self, problems: str | list[str]) -> None:
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("; ".join(self.problems))


@dataclass(frozen=True, eq=False)
class Feeder:
    """A balanced, radial distribution network with constant-power loads.

    Buses are indexed 0..n_buses-1 in node-table order; index 0 is the slack bus. Arrays are read-only. Plain
    data: solvers keep their own per-feeder state (`simulator.physics.power_flow.solver`).

    Each branch (a line or a two-winding transformer) is a pi section on the per-unit system base: a series
    impedance, a shunt admittance at each end and a real off-nominal ratio ``t`` at the sending end, so that its
    terms of the bus admittance matrix are Y_ff = (y_s + y_f) / t^2, Y_ft = Y_tf = -y_s / t, Y_tt = y_s + y_t
    (MATPOWER's branch model without phase shift). The paper's feeders are lines without shunts at one voltage
    level (t = 1, y_f = y_t = 0); the fields after ``notes`` default to that.
    """

    name: str
    bus_ids: np.ndarray
    """Bus identifiers as written in the node table, shape [n_buses]."""
    line_from: np.ndarray
    """Sending-end bus index of each line, shape [n_lines]."""
    line_to: np.ndarray
    """Receiving-end bus index of each line, shape [n_lines]."""
    r_ohm: np.ndarray
    """Series resistance of each branch in total ohms at its receiving-end bus's nominal voltage (a transformer's
    low-voltage side)."""
    x_ohm: np.ndarray
    """Series reactance of each branch in total ohms, referred as ``r_ohm``."""
    pd_kw: np.ndarray
    """Nominal active load per bus in kW (0 at the slack)."""
    qd_kvar: np.ndarray
    """Nominal reactive load per bus in kvar (0 at the slack)."""
    s_base_kva: float = 1000.0
    v_base_kv: float = 11.0
    notes: str = ""
    """How the data was obtained, e.g. where nominal loads come from."""
    bus_vn_kv: np.ndarray | None = None
    """Nominal voltage of each bus [kV], the per-unit base of its voltage; None: ``v_base_kv`` everywhere."""
    tap_ratio: np.ndarray | None = None
    """Off-nominal ratio of each branch at its sending end (1 for a line); None: 1 everywhere."""
    shunt_from_pu: np.ndarray | None = None
    """Shunt admittance of each branch at its sending end, complex p.u. on the system base; None: 0."""
    shunt_to_pu: np.ndarray | None = None
    """Shunt admittance of each branch at its receiving end, complex p.u.; None: 0."""
    rating_from_ka: np.ndarray | None = None
    """Current at which each branch is 100 % loaded, seen at its sending end [kA]; inf (or None): unrated."""
    rating_to_ka: np.ndarray | None = None
    """The same at its receiving end [kA] (a transformer's rated low-voltage current)."""
    shunt_bus_pu: np.ndarray | None = None
    """Shunt admittance at each bus, complex p.u. [n_buses] (e.g. a cable left open at its far end); None: 0."""
    branch_names: tuple[str, ...] | None = None
    """What each branch is in the source, e.g. ``"line 12"`` or ``"trafo 0"``; None: ``"line k"`` (1-based)."""
    pv_kw: np.ndarray | None = None
    """Nominal (peak) PV generation per bus [kW]; None: PV follows the load (`simulator.physics.timeseries`)."""
    slack_vm_pu: float = 1.0
    """Voltage magnitude the slack bus holds [p.u.]."""
    charger_placement: str = "even"
    """Where chargers go (`simulator.physics.fleet.charger_buses`): ``"even"`` over the buses (the paper's feeders)
    or ``"load"``, in proportion to each bus's nominal load (imported grids)."""

    def __post_init__(self) -> None:
        n_branches = int(self.line_from.shape[0])
        defaults: dict[str, np.ndarray] = {
            "bus_vn_kv": np.full(int(self.bus_ids.shape[0]), float(self.v_base_kv)),
            "tap_ratio": np.ones(n_branches),
            "shunt_from_pu": np.zeros(n_branches, dtype=np.complex128),
            "shunt_to_pu": np.zeros(n_branches, dtype=np.complex128),
            "rating_from_ka": np.full(n_branches, np.inf),
            "rating_to_ka": np.full(n_branches, np.inf),
            "shunt_bus_pu": np.zeros(int(self.bus_ids.shape[0]), dtype=np.complex128),
        }
        for name, default in defaults.items():  # frozen: filled once, so every array field is an array
            if getattr(self, name) is None:
                default.setflags(write=False)
                object.__setattr__(self, name, default)
        if self.branch_names is None:
            object.__setattr__(self, "branch_names", tuple(f"line {k + 1}" for k in range(n_branches)))

    @property
    def n_branches(self) -> int:
        """In-service branches: lines and transformers."""
        return int(self.line_from.shape[0])

    @property
    def rated(self) -> bool:
        """Whether any branch has a thermal rating (the paper's feeders have none)."""
        assert self.rating_from_ka is not None and self.rating_to_ka is not None
        return bool(np.isfinite(self.rating_from_ka).any() or np.isfinite(self.rating_to_ka).any())

    @property
    def multi_level(self) -> bool:
        """Whether the network has more than one nominal voltage, or any transformer or shunt term."""
        assert self.bus_vn_kv is not None and self.tap_ratio is not None
        assert self.shunt_from_pu is not None and self.shunt_to_pu is not None and self.shunt_bus_pu is not None
        return bool(
            np.any(self.bus_vn_kv != self.v_base_kv)
            or np.any(self.tap_ratio != 1.0)
            or np.any(self.shunt_from_pu != 0)
            or np.any(self.shunt_to_pu != 0)
            or np.any(self.shunt_bus_pu != 0)
            or self.slack_vm_pu != 1.0
        )

    def bus_current_base_ka(self) -> np.ndarray:
        """Current base of each bus [kA]: S_base / (sqrt(3) V_n)."""
        assert self.bus_vn_kv is not None
        return self.s_base_kva / 1000.0 / (np.sqrt(3.0) * self.bus_vn_kv)

    @property
    def n_buses(self) -> int:
        """Buses, slack included."""
        return int(self.bus_ids.shape[0])

    @property
    def n_lines(self) -> int:
        """In-service branches (the name of the paper's lines-only feeders; transformers count too)."""
        return int(self.line_from.shape[0])

    @property
    def slack_index(self) -> int:
        """Index of the slack bus (always 0)."""
        return 0

    @property
    def z_base_ohm(self) -> float:
        """Impedance base [ohm]."""
        return self.v_base_kv**2 * 1000.0 / self.s_base_kva

    @cached_property
    def series_admittance_pu(self) -> np.ndarray:
        """Series admittance y_s of each branch in p.u. on the system base, complex [n_branches]."""
        assert self.bus_vn_kv is not None
        z_base_ohm = self.bus_vn_kv[self.line_to] ** 2 * 1000.0 / self.s_base_kva
        return 1.0 / ((self.r_ohm + 1j * self.x_ohm) / z_base_ohm)

    @cached_property
    def branch_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Y_ff, Y_ft, Y_tf, Y_tt) of each branch, complex [n_branches] each (the class doc's pi section)."""
        assert self.tap_ratio is not None and self.shunt_from_pu is not None and self.shunt_to_pu is not None
        y_series = self.series_admittance_pu
        return (
            (y_series + self.shunt_from_pu) / self.tap_ratio**2,
            -y_series / self.tap_ratio,
            -y_series / self.tap_ratio,
            y_series + self.shunt_to_pu,
        )

    @cached_property
    def admittance_matrix(self) -> np.ndarray:
        """Bus admittance matrix Y in per unit, complex [n_buses, n_buses]."""
        y_ff, y_ft, y_tf, y_tt = self.branch_terms
        n = self.n_buses
        ybus = np.zeros((n, n), dtype=np.complex128)
        np.add.at(ybus, (self.line_from, self.line_from), y_ff)
        np.add.at(ybus, (self.line_to, self.line_to), y_tt)
        np.add.at(ybus, (self.line_from, self.line_to), y_ft)
        np.add.at(ybus, (self.line_to, self.line_from), y_tf)
        assert self.shunt_bus_pu is not None
        if np.any(self.shunt_bus_pu != 0):
            ybus[np.diag_indices(n)] += self.shunt_bus_pu
        return ybus

    def to_tables(self) -> tuple[pd.DataFrame, pd.DataFrame]:
        """The feeder as (nodes, lines) tables in the RL-ADN CSV format (one voltage level, lines only: an imported
        grid's transformers, shunts and slack voltage do not fit it, and `FeederError` says so)."""
        if self.multi_level:
            raise FeederError(f"{self.name} has transformers, shunts or several voltage levels: no RL-ADN tables")
        nodes = pd.DataFrame(
            {
                "NODES": self.bus_ids,
                "Tb": (np.arange(self.n_buses) == 0).astype(int),
                "PD": self.pd_kw,
                "QD": self.qd_kvar,
            }
        )
        lines = pd.DataFrame(
            {
                "FROM": self.bus_ids[self.line_from],
                "TO": self.bus_ids[self.line_to],
                "R": self.r_ohm,
                "X": self.x_ohm,
            }
        )
        return nodes, lines
