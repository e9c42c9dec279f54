"""Radial distribution feeders: a small typed model, the two feeders of the paper, a CSV loader, and the names of
the grids `simulator.physics.grids` imports from pandapower (``simbench:<code>``, ``pandapower:<path.json>``).

The CSV format is RL-ADN's two-table format: a node table (``NODES, Tb, PD, QD[, Pct, Ict, Zct]``; ``Tb = 1``
marks the slack, PD/QD in kW/kvar) and a line table (``FROM, TO, R, X[, B, STATUS, TAP]``; R and X in total
ohms). The two published feeders ship inside the ``rl-adn`` package and are read from there.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from functools import cache
from importlib import resources

import numpy as np
import pandas as pd

from simulator.physics import grids
from simulator.physics.network import Feeder, FeederError

__all__ = [
    "FEEDER_NAMES",
    "PAPER_123BUS_PD_KW",
    "Feeder",
    "FeederError",
    "donor_nodes",
    "from_csv",
    "from_tables",
    "load",
    "validate_tables",
]

_RL_ADN_NETWORKS = "power_network_rl.data_sources.network_data"
_PACKAGED = {
    "34bus": ("node_34", "Nodes_34.csv", "Lines_34.csv"),
    "123bus": ("node_123", "Nodes_123.csv", "Lines_123.csv"),
}
FEEDER_NAMES: tuple[str, ...] = tuple(_PACKAGED)

PathOrBuffer = str | os.PathLike[str] | io.TextIOBase


PAPER_123BUS_PD_KW = 32_000.0
"""Total nominal active load of the paper's 123-bus node table (its public code loads every non-slack bus with
34-bus values; its reactive total is 21.1 Mvar)."""


def donor_nodes(n_buses: int) -> np.ndarray:
    """The 1-based 34-bus node that each bus of a feeder with ``n_buses`` buses borrows its load from.

    Up to 34 buses, bus k is node k + 1. A larger feeder (the 123-bus one, whose node table has no loads) maps the
    slack to node 1 and cycles its other buses through the 29 *loaded* 34-bus buses in order, so that every
    non-slack bus carries a load, as in the paper. `load` takes the nominal PD/QD from these nodes and
    `simulator.physics.timeseries` the load and PV series, so each bus keeps the shape of the node it borrows from.
    """
    if n_buses <= 34:
        return np.arange(n_buses) + 1
    loaded = np.array(_loaded_34bus_nodes())
    k = np.arange(n_buses)
    return np.where(k == 0, 1, loaded[(k - 1) % loaded.size]).astype(int)


@cache
def _loaded_34bus_nodes() -> tuple[int, ...]:
    """The loaded non-slack nodes of the 34-bus table, in order (read once: every scenario of a larger feeder maps
    its series through them)."""
    donor, _ = _read_packaged("34bus")
    return tuple(
        int(n) for n in donor["NODES"].to_numpy()[(donor["PD"].to_numpy() > 0) & (donor["Tb"].to_numpy() != 1)]
    )


def load(name: str) -> Feeder:
    """A feeder by name: one of the paper's, ``"34bus"`` (34-bus 11 kV radial) or ``"123bus"``, as published with
    RL-ADN, or a pandapower network, ``simbench:<code>`` or ``pandapower:<path.json>`` (`simulator.physics.grids`).

    The 123-bus node table carries no loads. Every non-slack bus gets the nominal PD/QD of its `donor_nodes`
    (the loaded 34-bus buses repeated in order, 33.5 MW / 22.1 Mvar in all), scaled by one factor so that
    ΣPD is the paper's 32.0 MW (ΣQD is then 21.1 Mvar, its figure too; each bus keeps its power factor).
    """
    if grids.is_grid_name(name):
        return grids.load(name).feeder
    if name not in _PACKAGED:
        raise FeederError(
            f"unknown feeder {name!r}; choose one of {', '.join(FEEDER_NAMES)}, simbench:<code> (e.g. "
            "simbench:1-LV-semiurb4--0-sw) or pandapower:<path.json>"
        )
    nodes, lines = _read_packaged(name)
    notes = f"RL-ADN {_PACKAGED[name][0]} tables from the rl-adn package"
    if name == "123bus":
        donor, _ = _read_packaged("34bus")
        rows = donor_nodes(len(nodes)) - 1
        pd_kw = np.where(np.arange(len(nodes)) == 0, 0.0, donor["PD"].to_numpy()[rows])
        qd_kvar = np.where(np.arange(len(nodes)) == 0, 0.0, donor["QD"].to_numpy()[rows])
        scale = PAPER_123BUS_PD_KW / pd_kw.sum()
        nodes["PD"] = pd_kw * scale
        nodes["QD"] = qd_kvar * scale
        notes += (
            "; nominal loads: every non-slack bus takes a loaded 34-bus bus's PD/QD (in order, repeated),"
            f" scaled by {scale:.4f} to the paper's 32.0 MW"
        )
    return from_tables(nodes, lines, name=name, notes=notes)


def _read_packaged(name: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    folder, nodes_file, lines_file = _PACKAGED[name]
    root = resources.files(_RL_ADN_NETWORKS).joinpath(folder)
    return (
        pd.read_csv(io.StringIO(root.joinpath(nodes_file).read_text())),
        pd.read_csv(io.StringIO(root.joinpath(lines_file).read_text())),
    )


def from_csv(
    nodes_csv: PathOrBuffer,
    lines_csv: PathOrBuffer,
    *,
    name: str | None = None,
    s_base_kva: float = 1000.0,
    v_base_kv: float = 11.0,
) -> Feeder:
    """Load a user's feeder from a node CSV and a line CSV in the RL-ADN format (see the module doc)."""
    try:
        nodes = pd.read_csv(nodes_csv)
        lines = pd.read_csv(lines_csv)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise FeederError(f"cannot read feeder tables: {exc}") from exc
    if name is None:
        name = os.path.splitext(os.path.basename(str(nodes_csv)))[0] if not hasattr(nodes_csv, "read") else "custom"
    return from_tables(nodes, lines, name=name, s_base_kva=s_base_kva, v_base_kv=v_base_kv)


def from_tables(
    nodes: pd.DataFrame,
    lines: pd.DataFrame,
    *,
    name: str,
    s_base_kva: float = 1000.0,
    v_base_kv: float = 11.0,
    notes: str = "",
) -> Feeder:
    """Validate RL-ADN-style node and line tables and build a `Feeder`.

    Raises:
        FeederError: with every problem `validate_tables` finds (``FeederError.problems``).
    """
    problems, checked = _validate(nodes, lines, s_base_kva=s_base_kva, v_base_kv=v_base_kv)
    if problems or checked is None:
        raise FeederError(problems)
    for array in checked.values():
        array.setflags(write=False)
    return Feeder(
        name=name,
        s_base_kva=float(s_base_kva),
        v_base_kv=float(v_base_kv),
        notes=notes,
        bus_ids=checked["bus_ids"],
        line_from=checked["line_from"],
        line_to=checked["line_to"],
        r_ohm=checked["r_ohm"],
        x_ohm=checked["x_ohm"],
        pd_kw=checked["pd_kw"],
        qd_kvar=checked["qd_kvar"],
    )


def validate_tables(
    nodes: pd.DataFrame, lines: pd.DataFrame, *, s_base_kva: float = 1000.0, v_base_kv: float = 11.0
) -> list[str]:
    """Every problem that keeps the node and line tables from describing a valid radial feeder; empty when valid.

    Each problem names its table row (1-based, header excluded) and column. Checks that depend on an earlier
    one (radiality needs valid line ends) run only once that earlier check passed.
    """
    return _validate(nodes, lines, s_base_kva=s_base_kva, v_base_kv=v_base_kv)[0]


def _validate(
    nodes: pd.DataFrame, lines: pd.DataFrame, *, s_base_kva: float, v_base_kv: float
) -> tuple[list[str], dict[str, np.ndarray] | None]:
    """(problems, the feeder's arrays when there are none)."""
    problems: list[str] = []
    if not (np.isfinite(s_base_kva) and s_base_kva > 0 and np.isfinite(v_base_kv) and v_base_kv > 0):
        problems.append(f"bases must be positive and finite, got S_base={s_base_kva} kVA, V_base={v_base_kv} kV")
    node_table = _require_columns(nodes, "node", ("NODES", "Tb"), {"PD": 0.0, "QD": 0.0}, problems)
    line_table = _require_columns(
        lines, "line", ("FROM", "TO", "R", "X"), {"B": 0.0, "STATUS": 1.0, "TAP": 1.0}, problems
    )
    if node_table is None or line_table is None:
        return problems, None
    bad_nodes = _check_finite(node_table, "node", problems)
    bad_lines = _check_finite(line_table, "line", problems)
    bus_index = _check_nodes(node_table, bad_nodes, problems)
    line_from, line_to, kept = _check_lines(line_table, bus_index, bad_lines, problems)
    if problems:
        return problems, None  # radiality is only meaningful for a node table and lines without faults
    bus_ids = node_table["NODES"].to_numpy().astype(np.int64)
    _check_radial(bus_ids.size, line_from, line_to, bus_ids, problems)
    if problems:
        return problems, None
    return problems, {
        "bus_ids": bus_ids,
        "line_from": np.asarray(line_from, dtype=np.int64),
        "line_to": np.asarray(line_to, dtype=np.int64),
        "r_ohm": line_table["R"].to_numpy(dtype=float)[kept].copy(),
        "x_ohm": line_table["X"].to_numpy(dtype=float)[kept].copy(),
        "pd_kw": node_table["PD"].to_numpy(dtype=float).copy(),
        "qd_kvar": node_table["QD"].to_numpy(dtype=float).copy(),
    }


def _check_nodes(nodes: pd.DataFrame, bad: set[tuple[int, str]], problems: list[str]) -> dict[int, int]:
    """Load model, bus ids and the slack, skipping the ``bad`` (row, column) cells already reported; returns
    bus id -> row index for the ids that are integers."""
    for column in ("Ict", "Zct"):
        if column in nodes:
            for index in np.flatnonzero(nodes[column].to_numpy(dtype=float) != 0.0):
                row = int(index)
                if (row, column) not in bad:
                    value = nodes[column].iloc[row]
                    problems.append(f"node row {row + 1}: {column}={value:g}; only constant-power loads are supported")
    seen: dict[int, int] = {}
    for row, bus in enumerate(nodes["NODES"].to_numpy()):
        if (row, "NODES") in bad:
            continue
        if bus != round(bus):
            problems.append(f"node row {row + 1}: bus id {bus:g} is not an integer")
        elif int(bus) in seen:
            problems.append(f"node row {row + 1}: bus {int(bus)} already defined in row {seen[int(bus)] + 1}")
        else:
            seen[int(bus)] = row
    slack_rows = [int(r) for r in np.flatnonzero(nodes["Tb"].to_numpy(dtype=float) == 1) if (int(r), "Tb") not in bad]
    if not slack_rows:
        problems.append("no slack bus: exactly one node row must have Tb = 1")
    elif len(slack_rows) > 1:
        rows = ", ".join(str(r + 1) for r in slack_rows)
        problems.append(f"more than one slack bus: node rows {rows} have Tb = 1")
    elif slack_rows[0] != 0:
        problems.append(f"node row {slack_rows[0] + 1}: the slack bus must be the first row of the node table")
    slack_load = [nodes[column].iloc[0] for column in ("PD", "QD") if (0, column) not in bad]
    if any(value != 0 for value in slack_load):
        problems.append("node row 1: the slack bus cannot carry a load (PD and QD must be 0)")
    return seen


def _check_lines(
    lines: pd.DataFrame, bus_index: dict[int, int], bad: set[tuple[int, str]], problems: list[str]
) -> tuple[list[int], list[int], np.ndarray]:
    """Ends, impedance and the unsupported features of every in-service line, skipping the ``bad`` cells;
    returns (from, to, in service) of the lines whose ends are known buses."""
    in_service = lines["STATUS"].to_numpy(dtype=float) != 0
    line_from: list[int] = []
    line_to: list[int] = []
    for index in np.flatnonzero(in_service):
        row = int(index)
        if (row, "STATUS") in bad:
            continue
        record = lines.iloc[row]
        where = f"line row {row + 1} ({record['FROM']:g}->{record['TO']:g})"
        ends = []
        for column in ("FROM", "TO"):
            bus = record[column]
            if (row, column) in bad:
                continue
            if bus != round(bus) or int(bus) not in bus_index:
                problems.append(f"{where}: {column} bus {bus:g} is not in the node table")
            else:
                ends.append(bus_index[int(bus)])
        if len(ends) == 2 and ends[0] == ends[1]:
            problems.append(f"{where}: a line cannot connect a bus to itself")
        r, x = float(record["R"]), float(record["X"])
        if (row, "R") not in bad and (row, "X") not in bad and (r < 0 or x < 0 or (r == 0 and x == 0)):
            problems.append(f"{where}: impedance R={r:g}, X={x:g} ohm; R and X must be >= 0 and not both zero")
        if (row, "B") not in bad and record["B"] != 0:
            problems.append(f"{where}: line charging B={record['B']:g} is not supported (shunt-free model)")
        if (row, "TAP") not in bad and record["TAP"] != 1:
            problems.append(f"{where}: off-nominal tap {record['TAP']:g} is not supported")
        if len(ends) == 2:
            line_from.append(ends[0])
            line_to.append(ends[1])
    return line_from, line_to, in_service


def _require_columns(
    table: pd.DataFrame,
    kind: str,
    required: tuple[str, ...],
    optional: Mapping[str, float],
    problems: list[str],
) -> pd.DataFrame | None:
    """The table with stripped column names, defaults for optional columns and every value numeric; None (and
    the problems) when a required column is missing or the table is empty."""
    table = table.rename(columns=lambda c: str(c).strip())
    missing = [c for c in required if c not in table.columns]
    if missing:
        problems.append(f"{kind} table is missing column(s) {', '.join(missing)}; it has {', '.join(table.columns)}")
        return None
    if len(table) == 0:
        problems.append(f"{kind} table has no rows")
        return None
    table = table.copy()
    for column, default in optional.items():
        if column not in table.columns:
            table[column] = default
    for column in table.columns:
        converted = pd.to_numeric(table[column], errors="coerce")
        text = converted.isna().to_numpy() & table[column].notna().to_numpy()
        for row in np.flatnonzero(text):
            problems.append(f"{kind} row {row + 1}: {column}={table[column].iloc[row]!r} is not a number")
        table[column] = converted
        table.attrs.setdefault("text_cells", set()).update((int(row), column) for row in np.flatnonzero(text))
    return table


def _check_finite(table: pd.DataFrame, kind: str, problems: list[str]) -> set[tuple[int, str]]:
    """Report every NaN or infinite value (text cells were reported as such); returns those (row, column)."""
    values = table.to_numpy(dtype=float)
    text_cells = table.attrs.get("text_cells", set())
    for row, col in np.argwhere(~np.isfinite(values)):
        if (int(row), table.columns[col]) in text_cells:
            continue
        problems.append(f"{kind} row {row + 1}: {table.columns[col]} is {values[row, col]} (must be a finite number)")
    return {(int(row), str(table.columns[col])) for row, col in np.argwhere(~np.isfinite(values))}


def _check_radial(
    n_buses: int, line_from: list[int], line_to: list[int], bus_ids: np.ndarray, problems: list[str]
) -> None:
    parent = list(range(n_buses))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for k, (a, b) in enumerate(zip(line_from, line_to, strict=True)):
        ra, rb = root(a), root(b)
        if ra == rb:
            problems.append(
                f"in-service line {k + 1} ({bus_ids[a]}->{bus_ids[b]}) closes a loop: the feeder must be radial"
            )
            continue
        parent[ra] = rb
    slack_root = root(0)
    islanded = [int(bus_ids[i]) for i in range(n_buses) if root(i) != slack_root]
    if islanded:
        shown = ", ".join(str(b) for b in islanded[:10]) + (" ..." if len(islanded) > 10 else "")
        problems.append(f"bus(es) {shown} are not connected to the slack bus")
