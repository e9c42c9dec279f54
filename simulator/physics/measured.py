"""A DSO's own measured series, from a CSV or Parquet file, as the exogenous inputs of a feeder's scenarios.

``--profiles measured:<path>`` (every command that takes ``--profiles``: training, evaluation, the stack's DSO
feed and simulator) reads the file once per process. The schema, one row per time and bus (or element):

=============  ===========================================================================================
``timestamp``  start of the 15-minute interval, ISO 8601; a time without offset is UTC; every interval from
               the first to the last, none twice for one id
``bus``        the network's bus id (`Feeder.bus_ids`: the node number of an RL-ADN table, the bus index of
               a pandapower net; buses a closed switch joins are named by either)
``element``    instead of ``bus``: ``load <index>``, ``sgen <index>`` or ``storage <index>`` of the imported
               pandapower net
``p_kw``       active load [kW], load convention, PV not netted in
``q_kvar``     reactive load [kvar]
``pv_kw``      PV generation [kW], >= 0 (optional: 0)
=============  ===========================================================================================

Values of one interval are summed per bus; a bus the file never names has no load. Prices come from the Dutch
day-ahead series of the same hours (`simulator.physics.elaad`). A file that does not fit the network is refused
with every problem named (`MeasuredSeriesError`): missing or misnamed columns (``p_mw`` is refused with the unit it
should be in), unreadable times, gaps and duplicates, unknown ids, NaN or infinite values, negative PV, and
powers no bus of the network could draw (50 x its nominal load and at least 1 MW: W taken for kW).
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from simulator.physics import elaad, grids
from simulator.physics.network import Feeder
from simulator.physics.timeseries import STEP_MINUTES, FeederSeries

__all__ = ["PREFIX", "MeasuredSeriesError", "read", "series_for"]

PREFIX = "measured:"
_WRONG_UNITS = {"p_mw": "p_kw (kW = MW x 1000)", "p_w": "p_kw (kW = W / 1000)", "q_mvar": "q_kvar",
                "q_var": "q_kvar", "pv_mw": "pv_kw", "pv_w": "pv_kw", "p": "p_kw", "q": "q_kvar"}  # fmt: skip
_IMPLAUSIBLE = 50.0
"""A bus drawing more than this many times its nominal load (and at least 1 MW) is a unit error, not a load."""


class MeasuredSeriesError(ValueError):
    """A measured-series file that does not fit the network: ``problems`` lists every one."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.problems = problems
        super().__init__(f"{path}: " + "; ".join(problems))


def series_for(profiles: str, feeder: Feeder) -> FeederSeries:
    """The series of ``profiles = "measured:<path>"`` on ``feeder`` (read once per file version)."""
    path = profiles.removeprefix(PREFIX)
    stamp = os.stat(path).st_mtime_ns if os.path.isfile(path) else None
    return _cached(path, stamp, feeder)


@lru_cache(maxsize=4)
def _cached(path: str, _stamp: int | None, feeder: Feeder) -> FeederSeries:
    return read(path, feeder)


def read(path: str | os.PathLike[str], feeder: Feeder) -> FeederSeries:
    """Read and check a measured-series file (module doc) for ``feeder``.

    Raises:
        MeasuredSeriesError: every problem found; nothing is returned then.
    """
    name = os.fspath(path)
    try:
        table = pd.read_parquet(name) if Path(name).suffix.lower() in (".parquet", ".pq") else pd.read_csv(name)
    except (OSError, ValueError, ImportError) as exc:
        raise MeasuredSeriesError(name, [f"cannot read the file: {exc}"]) from exc
    table = table.rename(columns=lambda c: str(c).strip())
    problems = _column_problems(table)
    if problems:
        raise MeasuredSeriesError(name, problems)
    id_column = "bus" if "bus" in table.columns else "element"
    if "pv_kw" not in table.columns:
        table["pv_kw"] = 0.0
    if len(table) == 0:
        raise MeasuredSeriesError(name, ["the file has no rows"])
    times = pd.to_datetime(table["timestamp"], utc=True, errors="coerce", format="ISO8601")
    _report_rows(problems, times.isna().to_numpy(), "timestamp is not an ISO 8601 time", table["timestamp"])
    values = {}
    for column in ("p_kw", "q_kvar", "pv_kw"):
        numbers = pd.to_numeric(table[column], errors="coerce").to_numpy(dtype=float)
        _report_rows(problems, ~np.isfinite(numbers), f"{column} is not a finite number", table[column])
        values[column] = numbers
    _report_rows(problems, values["pv_kw"] < 0, "pv_kw is negative", table["pv_kw"])
    bus = _buses(table[id_column], id_column, feeder, problems)
    if problems:
        raise MeasuredSeriesError(name, problems)
    frame = pd.DataFrame({"time": times, "bus": bus, **values})
    step = pd.Timedelta(minutes=STEP_MINUTES)
    grid = pd.date_range(frame["time"].min(), frame["time"].max(), freq=step)
    _grid_problems(frame, grid, problems)
    named = table[id_column].astype(str).str.strip()
    duplicated = pd.DataFrame({"time": times, "id": named}).duplicated()
    _report_rows(problems, duplicated.to_numpy(), "the same id twice at one time", named)
    if problems:
        raise MeasuredSeriesError(name, problems)
    series = _per_bus(frame, grid, feeder)
    _implausible_loads(series["p_kw"], feeder, problems)
    try:
        price = elaad.nl_day_ahead_prices(grid[0], n_steps=len(grid), step_minutes=STEP_MINUTES)
    except ValueError as exc:
        problems.append(f"no price for these dates: {exc}")
        price = np.zeros(0)
    if problems:
        raise MeasuredSeriesError(name, problems)
    return FeederSeries(timestamps=pd.DatetimeIndex(grid), load_kw=series["p_kw"], load_kvar=series["q_kvar"],
                        pv_kw=series["pv_kw"], price_eur_mwh=price)  # fmt: skip


def _column_problems(table: pd.DataFrame) -> list[str]:
    """The columns the schema needs and the ones in units it does not take."""
    problems = []
    for column, instead in _WRONG_UNITS.items():
        if column in table.columns:
            problems.append(f"column {column!r}: this schema is in kW and kvar, use {instead}")
    ids = [c for c in ("bus", "element") if c in table.columns]
    if len(ids) != 1:
        problems.append("exactly one of the columns 'bus' and 'element' is needed" + (f", got {ids}" if ids else ""))
    missing = [c for c in ("timestamp", "p_kw", "q_kvar") if c not in table.columns]
    if missing:
        problems.append(f"missing column(s) {', '.join(missing)}; the file has {', '.join(map(str, table.columns))}")
    return problems


def _grid_problems(frame: pd.DataFrame, grid: pd.DatetimeIndex, problems: list[str]) -> None:
    """Rows off the 15-minute grid of the first time, and intervals with no row (gaps)."""
    off_grid = ~frame["time"].isin(grid)
    if off_grid.any():
        shown = ", ".join(f"{t:%Y-%m-%d %H:%M}" for t in frame.loc[off_grid, "time"].unique()[:5])
        problems.append(
            f"{int(off_grid.sum())} row(s) not on the {STEP_MINUTES}-minute grid from the first time: {shown}"
        )
    gaps = grid.difference(pd.DatetimeIndex(frame["time"].unique()))
    if len(gaps):
        shown = ", ".join(f"{t:%Y-%m-%d %H:%M}" for t in gaps[:5])
        problems.append(f"{len(gaps)} interval(s) missing (gaps): {shown}" + (" …" if len(gaps) > 5 else ""))


def _per_bus(frame: pd.DataFrame, grid: pd.DatetimeIndex, feeder: Feeder) -> dict[str, np.ndarray]:
    """Each column summed per interval and bus (the slack bus's own load changes no voltage: 0)."""
    rows = ((frame["time"] - grid[0]) / pd.Timedelta(minutes=STEP_MINUTES)).astype(int).to_numpy()
    series = {column: np.zeros((len(grid), feeder.n_buses)) for column in ("p_kw", "q_kvar", "pv_kw")}
    for column, array in series.items():
        np.add.at(array, (rows, frame["bus"].to_numpy()), frame[column].to_numpy())
        array[:, 0] = 0.0
    return series


def _implausible_loads(p_kw: np.ndarray, feeder: Feeder, problems: list[str]) -> None:
    """Buses whose measured peak is far above their nominal load: a file in W, not kW."""
    peak = np.abs(p_kw).max(axis=0)
    nominal = np.maximum(np.abs(feeder.pd_kw), 1e-9)
    implausible = np.flatnonzero((peak > _IMPLAUSIBLE * nominal) & (peak > 1000.0))
    for b in implausible[:5]:
        problems.append(f"bus {feeder.bus_ids[b]}: p_kw reaches {peak[b]:.4g}, {peak[b] / nominal[b]:.3g} times its "
                        f"nominal {feeder.pd_kw[b]:.4g} kW: are these W, not kW?")  # fmt: skip


def _report_rows(problems: list[str], bad: np.ndarray, what: str, column: pd.Series) -> None:
    rows = np.flatnonzero(bad)
    if rows.size:
        shown = ", ".join(f"{r + 2} ({_shown(column.iloc[r])})" for r in rows[:5])  # the header is line 1
        problems.append(f"{rows.size} row(s) where {what}: line {shown}" + (" …" if rows.size > 5 else ""))


def _shown(value: object) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def _buses(ids: pd.Series, kind: str, feeder: Feeder, problems: list[str]) -> np.ndarray:
    """The feeder bus index of each row's ``bus`` or ``element`` id (unknown ones reported)."""
    text = ids.astype(str).str.strip()
    if kind == "bus":
        lookup = {str(int(b)): k for k, b in enumerate(feeder.bus_ids)}
        if grids.is_grid_name(feeder.name):  # every pandapower bus, those joined into another too
            lookup |= {str(b): k for b, k in grids.load(feeder.name).bus_index.items()}
    else:
        if not grids.is_grid_name(feeder.name):
            problems.append(f"'element' ids need an imported grid (simbench:, pandapower:), not {feeder.name}")
            return np.zeros(len(ids), dtype=np.int64)
        grid = grids.load(feeder.name)
        lookup = {f"load {i}": int(b) for i, b in zip(grid.load_ids, grid.load_bus, strict=True)}
        lookup |= {f"sgen {i}": int(b) for i, b in zip(grid.sgen_ids, grid.sgen_bus, strict=True)}
        lookup |= {f"storage {i}": int(b) for i, b in zip(grid.storage_ids, grid.storage_bus, strict=True)}
    known = text.isin(list(lookup))
    if not known.all():
        unknown = sorted(set(text[~known]))
        problems.append(f"{len(unknown)} unknown {kind} id(s), not in {feeder.name}: {', '.join(unknown[:8])}"
                        + (" …" if len(unknown) > 8 else ""))  # fmt: skip
    return text.map(lookup).fillna(0).astype(np.int64).to_numpy()
