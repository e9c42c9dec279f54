"""Any radial pandapower network as a `Feeder`: SimBench's grids by code, a user's net saved with `pandapower.to_json`.

Names: ``simbench:<code>`` (any code of `simbench.collect_all_simbench_codes` whose switching state is radial, e.g.
``simbench:1-LV-semiurb4--0-sw``, read from the ``simbench`` package's own data) and ``pandapower:<path.json>``.

What is kept of pandapower's balanced model (the defaults of ``pandapower.runpp``):

- **lines**: pi sections; series ``r_ohm_per_km``, ``x_ohm_per_km`` times ``length_km`` over ``parallel``; the shunt
  ``g_us_per_km`` and ``c_nf_per_km`` (at the net's ``f_hz``) times length and ``parallel``, half at each end;
  rating ``max_i_ka * df * parallel``.
- **two-winding transformers**: the short-circuit impedance from ``vk_percent``, ``vkr_percent`` on ``sn_mva``
  referred to the low-voltage side, the magnetising admittance from ``pfe_kw`` and ``i0_percent``, pandapower's
  default T model turned into its exact pi equivalent (the leakage split ``leakage_*_ratio_hv``, 0.5 by default),
  and the off-nominal ratio (``vn_hv_kv / vn_lv_kv`` over the buses' nominal ratio) with a ratio tap changer's
  position (``tap_changer_type`` ``"Ratio"`` or ``"Symmetrical"`` without a step angle; pandapower, too, ignores
  the position when the type is empty); rating ``sn_mva * df * parallel`` at either side's rated voltage.
  **Dropped: the phase shift** (``shift_degree``). On a radial network it turns the angle of every voltage below the
  transformer by the shift and changes no magnitude, current or loading; the power flow's angles there differ
  from pandapower's by the shift.
- **switches**: a closed bus-bus switch joins its buses (one bus, the lowest index names it), an open one leaves
  them apart; an open line or transformer switch takes its branch out; a closed one changes nothing.
- **loads** and **static generators** (``sgen``, PV), in service, ``p_mw * scaling`` and ``q_mvar * scaling``
  summed per bus as constant-power injections: the bus's nominal load (``pd_kw``, ``qd_kvar``, net of the
  generators' reactive power) and nominal PV (``pv_kw``). Loads and generators at the slack bus do not change any
  voltage and are left out.
- the **external grid** is the slack, at its ``vm_pu``; parallel branches between two buses stay separate branches
  (each keeps its current and rating) and count as one connection for radiality.

- **shunts** (``shunt``): a bus admittance, pandapower's ``p_mw`` and ``q_mvar`` at 1 p.u. times ``step``.
- **storage** (``storage``): a constant-power element like a load (``p_mw`` > 0 charging), with its own series (a
  SimBench future scenario's batteries); not part of the bus's nominal load.

Anything else the net holds in service (three-winding transformers, voltage-controlled generators, wards,
impedances, DC lines, asymmetric elements, voltage- or current-dependent loads, phase-shifting taps) is named as a
problem, together with loops (their buses), buses cut off from the slack, zero-impedance branches
and a missing or second external grid: `load` raises one `FeederError` that lists every problem.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
import pandas as pd

from simulator.physics.network import Feeder, FeederError

from .grid_elements import UNSUPPORTED, branch_terms, check_elements, element_powers, shunt_elements
from .grid_topology import bus_label, check_radial, join_switched_buses, root

__all__ = ["PREFIXES", "Grid", "from_pandapower", "is_grid_name", "load", "load_net", "simbench_codes"]

PREFIXES = ("simbench:", "pandapower:")


@dataclass(frozen=True, eq=False)
class Grid:
    """A pandapower net and the `Feeder` made of it, with where each of its loads and generators sits."""

    name: str
    net: Any
    """The source ``pandapowerNet`` (not to be changed: the feeder was computed from it)."""
    feeder: Feeder
    bus_index: dict[int, int]
    """pandapower bus -> feeder bus index (buses joined by a closed switch share one)."""
    load_ids: np.ndarray
    """pandapower indices of the in-service loads the feeder carries."""
    load_bus: np.ndarray
    """Feeder bus of each of them."""
    sgen_ids: np.ndarray
    sgen_bus: np.ndarray
    storage_ids: np.ndarray
    """pandapower indices of the in-service storage units (constant power, load convention)."""
    storage_bus: np.ndarray

    def on_buses(self, kind: str, values: np.ndarray) -> np.ndarray:
        """Per-element values [T, elements] of the grid's ``"load"``, ``"sgen"`` or ``"storage"`` elements (in
        ``load_ids`` / ``sgen_ids`` / ``storage_ids`` order) summed onto the feeder's buses [T, n_buses]; 0 at the
        slack."""
        where = {"load": self.load_bus, "sgen": self.sgen_bus, "storage": self.storage_bus}[kind]
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[1] != where.size:
            raise ValueError(f"{kind} values must have shape [T, {where.size}], got {values.shape}")
        out = np.zeros((values.shape[0], self.feeder.n_buses))
        np.add.at(out.T, where, values.T)
        out[:, 0] = 0.0
        return out


def is_grid_name(name: str) -> bool:
    """Whether ``name`` names a network this module imports (``simbench:`` or ``pandapower:``)."""
    return name.startswith(PREFIXES)


@cache
def simbench_codes() -> tuple[str, ...]:
    """Every SimBench code the installed ``simbench`` package knows."""
    import simbench

    return tuple(simbench.collect_all_simbench_codes())


def load_net(name: str) -> Any:
    """The pandapower net a grid name stands for (a fresh copy each call)."""
    if name.startswith("simbench:"):
        code = name.removeprefix("simbench:")
        if code not in simbench_codes():
            low_voltage = [c for c in simbench_codes() if "-LV-" in c and c.endswith("--0-sw")]
            raise FeederError(f"unknown SimBench code {code!r}; radial ones include {', '.join(low_voltage[:4])}, …")
        import simbench

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pandas and pandapower deprecation chatter while reading the CSVs
            return simbench.get_simbench_net(code)
    if name.startswith("pandapower:"):
        path = name.removeprefix("pandapower:")
        import pandapower

        if not os.path.isfile(path):
            raise FeederError(f"no pandapower network file {path!r}")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return pandapower.from_json(path)
        except Exception as exc:  # pandapower raises many kinds for a file that is not a saved net
            raise FeederError(f"{path!r} is not a network saved with pandapower.to_json: {exc}") from exc
    raise FeederError(f"{name!r} is not a grid name: use simbench:<code> or pandapower:<path.json>")


def load(name: str) -> Grid:
    """The grid of a name (see the module doc), imported once per process (a user's file again when it changed)."""
    if name.startswith("pandapower:"):
        path = name.removeprefix("pandapower:")
        stamp = os.stat(path).st_mtime_ns if os.path.isfile(path) else None
        return _load_cached(name, stamp)
    return _load_cached(name, None)


@cache
def _load_cached(name: str, _stamp: int | None) -> Grid:
    return from_pandapower(load_net(name), name=name)


def from_pandapower(net: Any, *, name: str) -> Grid:
    """Import a radial pandapower net (see the module doc).

    Raises:
        FeederError: with every problem found (``FeederError.problems``); nothing is built then.
    """
    buses = net.bus[net.bus["in_service"].astype(bool)]
    bus_name = {int(b): bus_label(b, buses.at[b, "name"]) for b in buses.index}
    problems, slacks = _unsupported(net)
    element_problems: list[str] = []  # apart: they do not keep the topology from being checked
    check_elements(net, bus_name, element_problems)
    parent = {b: b for b in bus_name}
    join_switched_buses(net, parent, bus_name, problems)
    rep = {b: root(parent, b) for b in bus_name}
    branches, bus_shunt = branch_terms(net, rep, bus_name, problems)
    if not branches and not problems:
        problems.append("no line or transformer in service: a network needs at least one branch")
    if problems:  # radiality needs one slack and sound branches
        raise FeederError(problems + element_problems)
    slack = rep[int(slacks.iloc[0]["bus"])]
    order = [slack] + [b for b in sorted(set(rep.values())) if b != slack]
    check_radial(order, branches, bus_name, problems)
    if problems or element_problems:
        raise FeederError(problems + element_problems)
    index = {b: k for k, b in enumerate(order)}
    bus_index = {b: index[rep[b]] for b in bus_name}
    vn_kv = np.array([float(buses.at[b, "vn_kv"]) for b in order])
    loads, sgens, storage = (element_powers(net, kind, bus_index) for kind in ("load", "sgen", "storage"))
    arrays = _bus_arrays(net, order, rep, bus_shunt, loads, sgens) | _branch_arrays(net, branches, index, vn_kv)
    arrays["bus_vn_kv"] = vn_kv
    for array in arrays.values():
        array.setflags(write=False)
    kinds = {kind: int(sum(b["name"].startswith(kind) for b in branches)) for kind in ("line", "trafo")}
    feeder = Feeder(
        name=name,
        s_base_kva=float(net.sn_mva) * 1000.0,
        v_base_kv=float(vn_kv[0]),
        slack_vm_pu=float(slacks.iloc[0]["vm_pu"]),
        charger_placement="load",
        branch_names=tuple(b["name"] for b in branches),
        notes=(
            f"pandapower net {getattr(net, 'name', '') or name}: {len(order)} buses, {kinds['line']} lines, "
            f"{kinds['trafo']} transformers, {len(loads['bus'])} loads, {len(sgens['bus'])} static generators, "
            f"{len(storage['bus'])} storage units; "
            "transformer phase shifts dropped (magnitudes exact on a radial net)"
        ),
        **arrays,
    )
    return Grid(
        name=name, net=net, feeder=feeder, bus_index=bus_index, load_ids=loads["ids"], load_bus=loads["bus"],
        sgen_ids=sgens["ids"], sgen_bus=sgens["bus"], storage_ids=storage["ids"], storage_bus=storage["bus"],
    )  # fmt: skip


def _unsupported(net: Any) -> tuple[list[str], pd.DataFrame]:
    """Elements the model cannot take, and the external grids in service (a problem unless exactly one)."""
    problems = []
    for element, what in UNSUPPORTED.items():
        table = net.get(element, None)
        if table is not None and len(table) and table["in_service"].astype(bool).any():
            ids = ", ".join(str(i) for i in table.index[table["in_service"].astype(bool)][:5])
            problems.append(f"{element} {ids}: {what} is not supported (radial constant-power model)")
    slacks = net.ext_grid[net.ext_grid["in_service"].astype(bool)] if "ext_grid" in net else pd.DataFrame()
    if len(slacks) == 0:
        problems.append("no external grid in service: exactly one is needed as the slack")
    elif len(slacks) > 1:
        problems.append(f"{len(slacks)} external grids in service (ext_grid {', '.join(map(str, slacks.index))}): "
                        "exactly one is needed as the slack")  # fmt: skip
    return problems, slacks


def _bus_arrays(
    net: Any, order: list[int], rep: dict[int, int], bus_shunt: dict[int, complex], loads: dict[str, np.ndarray],
    sgens: dict[str, np.ndarray],
) -> dict[str, np.ndarray]:  # fmt: skip
    """Per bus, in the feeder's order: nominal load and PV (none at the slack), shunt admittance [p.u.]."""
    index = {b: k for k, b in enumerate(order)}
    n = len(order)
    pd_kw, qd_kvar, pv_kw = np.zeros(n), np.zeros(n), np.zeros(n)
    np.add.at(pd_kw, loads["bus"], loads["p_kw"])
    np.add.at(qd_kvar, loads["bus"], loads["q_kvar"])
    np.add.at(pv_kw, sgens["bus"], sgens["p_kw"])
    np.add.at(qd_kvar, sgens["bus"], -sgens["q_kvar"])
    for array in (pd_kw, qd_kvar, pv_kw):
        array[0] = 0.0
    shunt_bus_pu = np.zeros(n, dtype=np.complex128)
    for bus, y in [*bus_shunt.items(), *shunt_elements(net, rep)]:
        shunt_bus_pu[index[bus]] += y
    return {"bus_ids": np.array(order, dtype=np.int64), "pd_kw": pd_kw, "qd_kvar": qd_kvar, "pv_kw": pv_kw,
            "shunt_bus_pu": shunt_bus_pu}  # fmt: skip


def _branch_arrays(
    net: Any, branches: list[dict[str, Any]], index: dict[int, int], vn_kv: np.ndarray
) -> dict[str, np.ndarray]:
    """Per branch: its buses, series impedance in ohm at its receiving bus's voltage, ratio, pi shunts, ratings."""
    columns = {key: np.array([b[key] for b in branches]) for key in branches[0]}
    z_base_to = vn_kv[[index[b["to"]] for b in branches]] ** 2 * 1000.0 / (float(net.sn_mva) * 1000.0)
    return {
        "line_from": np.array([index[b["from"]] for b in branches], dtype=np.int64),
        "line_to": np.array([index[b["to"]] for b in branches], dtype=np.int64),
        "r_ohm": columns["z_pu"].real * z_base_to,
        "x_ohm": columns["z_pu"].imag * z_base_to,
        "tap_ratio": columns["ratio"].astype(float),
        "shunt_from_pu": columns["y_from"].astype(np.complex128),
        "shunt_to_pu": columns["y_to"].astype(np.complex128),
        "rating_from_ka": columns["rating_from"].astype(float),
        "rating_to_ka": columns["rating_to"].astype(float),
    }
