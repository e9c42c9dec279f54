"""A DSO's measured series in (CSV and Parquet): what fits the network is replayed as given, what does not is refused
with every problem named."""

import numpy as np
import pandas as pd
import pytest
import simbench

from simulator.physics import feeders, grids, measured, scenario, timeseries

GRID = "simbench:1-LV-rural1--0-sw"
FIRST, DAYS = "2016-03-07", 2


def element_rows(grid, first=FIRST, days=DAYS):
    """The grid's own SimBench profiles of a few days, written as a DSO would export them: one row per element."""
    profiles = simbench.get_absolute_values(grid.net, profiles_instead_of_study_cases=True)
    times = pd.date_range(first, periods=days * 96, freq="15min", tz="UTC")
    start = int((times[0] - pd.Timestamp("2016-01-01", tz="UTC")) / pd.Timedelta(minutes=15))
    rows = []
    for k, t in enumerate(times):
        for i in grid.load_ids:
            p = profiles[("load", "p_mw")].at[start + k, i] * 1000
            q = profiles[("load", "q_mvar")].at[start + k, i] * 1000
            rows.append({"timestamp": t.isoformat(), "element": f"load {i}", "p_kw": p, "q_kvar": q, "pv_kw": 0.0})
        for i in grid.sgen_ids:
            pv = profiles[("sgen", "p_mw")].at[start + k, i] * 1000
            rows.append({"timestamp": t.isoformat(), "element": f"sgen {i}", "p_kw": 0.0, "q_kvar": 0.0, "pv_kw": pv})
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def rows():
    return element_rows(grids.load(GRID))


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_file_of_the_grids_own_profiles_replays_them(tmp_path, rows, suffix):
    path = tmp_path / f"measured{suffix}"
    rows.to_csv(path, index=False) if suffix == ".csv" else rows.to_parquet(path)
    feeder = feeders.load(GRID)
    series = measured.read(path, feeder)
    year = timeseries.simbench_series(feeder)
    window = slice(*[int(year.timestamps.searchsorted(pd.Timestamp(d, tz="UTC"))) for d in (FIRST, "2016-03-09")])
    assert len(series) == DAYS * 96 and series.timestamps[0] == year.timestamps[window][0]
    np.testing.assert_allclose(series.load_kw, year.load_kw[window], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(series.load_kvar, year.load_kvar[window], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(series.pv_kw, year.pv_kw[window], rtol=1e-12, atol=1e-9)
    day = scenario.generate(GRID, n_chargers=13, seed=2, n_steps=96, profiles=f"measured:{path}")
    assert day.start.isoformat() == "2016-03-07T05:00:00+00:00"  # the only 96-step window starting at 05:00


def test_bus_ids_of_a_paper_feeder(tmp_path):
    feeder = feeders.load("34bus")
    times = pd.date_range("2020-08-03", periods=4, freq="15min", tz="UTC")
    frame = pd.DataFrame([{"timestamp": t, "bus": 5, "p_kw": 100.0 + k, "q_kvar": 20.0} for k, t in enumerate(times)])
    path = tmp_path / "bus.csv"
    frame.to_csv(path, index=False)
    series = measured.read(path, feeder)
    bus = int(np.flatnonzero(feeder.bus_ids == 5)[0])
    assert series.load_kw[:, bus].tolist() == [100.0, 101.0, 102.0, 103.0]
    assert series.load_kw.sum() == pytest.approx(406.0) and series.pv_kw.sum() == 0.0


def spoiled(rows, case):
    bad = rows.copy()
    if case == "units":
        bad = bad.rename(columns={"p_kw": "p_mw"})
    elif case == "unknown id":
        bad.loc[3, "element"] = "load 999"
    elif case == "gap":
        bad = bad[bad["timestamp"] != bad["timestamp"].iloc[200]]
    elif case == "nan":
        bad.loc[7, "q_kvar"] = np.nan
    elif case == "negative pv":
        bad.loc[bad["element"].str.startswith("sgen").idxmax(), "pv_kw"] = -1.0
    elif case == "duplicate":
        bad = pd.concat([bad, bad.iloc[[10]]])
    elif case == "time":
        bad.loc[4, "timestamp"] = "yesterday"
    elif case == "watts":
        bad["p_kw"] = bad["p_kw"] * 1000.0
    elif case == "missing column":
        bad = bad.drop(columns=["q_kvar"])
    return bad


EXPECTED = {
    "units": "column 'p_mw': this schema is in kW and kvar, use p_kw (kW = MW x 1000)",
    "unknown id": "1 unknown element id(s), not in simbench:1-LV-rural1--0-sw: load 999",
    "gap": "1 interval(s) missing (gaps): 2016-03-07 02:45",
    "nan": "1 row(s) where q_kvar is not a finite number: line 9 (nan)",
    "negative pv": "1 row(s) where pv_kw is negative",
    "duplicate": "1 row(s) where the same id twice at one time",
    "time": "1 row(s) where timestamp is not an ISO 8601 time: line 6 ('yesterday')",
    "watts": "are these W, not kW?",
    "missing column": "missing column(s) q_kvar",
}


@pytest.mark.parametrize("case", EXPECTED)
def test_a_file_that_does_not_fit_is_refused_naming_the_problem(tmp_path, rows, case):
    path = tmp_path / "bad.csv"
    spoiled(rows, case).to_csv(path, index=False)
    with pytest.raises(measured.MeasuredSeriesError) as raised:
        measured.read(path, feeders.load(GRID))
    assert any(EXPECTED[case] in problem for problem in raised.value.problems), raised.value.problems


def test_every_problem_at_once_and_through_the_scenario(tmp_path, rows):
    bad = spoiled(spoiled(spoiled(rows, "unknown id"), "nan"), "negative pv")
    path = tmp_path / "bad.csv"
    bad.to_csv(path, index=False)
    with pytest.raises(scenario.ScenarioError) as raised:
        scenario.generate(GRID, n_chargers=13, seed=1, n_steps=24, profiles=f"measured:{path}")
    message = str(raised.value)
    assert "unknown element id" in message and "not a finite number" in message and "negative" in message
