import io
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from simulator.physics import feeders
from simulator.physics.feeders import FeederError

CASES = Path(__file__).parent / "cases" / "bad_feeders"


def test_34bus_matches_published_tables():
    feeder = feeders.load("34bus")
    assert (feeder.n_buses, feeder.n_lines) == (34, 33)
    assert feeder.z_base_ohm == pytest.approx(121.0)
    assert feeder.pd_kw.sum() == pytest.approx(7803.2295)
    assert feeder.qd_kvar.sum() == pytest.approx(5150.6175)
    assert np.count_nonzero(feeder.pd_kw) == 29
    assert feeder.bus_ids[0] == 1


def test_123bus_loads_every_bus_with_the_papers_totals():
    small, large = feeders.load("34bus"), feeders.load("123bus")
    assert (large.n_buses, large.n_lines) == (123, 122)
    # the paper's node table: every non-slack bus loaded, 32.0 MW and 21.1 Mvar in all
    assert large.pd_kw[0] == 0 and np.all(large.pd_kw[1:] > 0) and np.all(large.qd_kvar[1:] > 0)
    assert large.pd_kw.sum() == pytest.approx(32_000.0)
    assert large.qd_kvar.sum() / 1000 == pytest.approx(21.1, abs=0.05)
    # each bus is a loaded 34-bus bus (in order, repeated) scaled by one factor, so its power factor is kept
    loaded = [k for k in range(1, 34) if small.pd_kw[k] > 0]
    assert len(loaded) == 29
    scale = large.pd_kw[1] / small.pd_kw[loaded[0]]
    for k in range(1, large.n_buses):
        donor = loaded[(k - 1) % 29]
        assert large.pd_kw[k] == pytest.approx(scale * small.pd_kw[donor])
        assert large.qd_kvar[k] == pytest.approx(scale * small.qd_kvar[donor])
    assert scale == pytest.approx(32_000.0 / sum(small.pd_kw[loaded[(k - 1) % 29]] for k in range(1, 123)))
    donors = [loaded[(k - 1) % 29] for k in range(1, 123)]
    np.testing.assert_array_equal(feeders.donor_nodes(123)[1:], small.bus_ids[donors])
    np.testing.assert_array_equal(feeders.donor_nodes(34), small.bus_ids)
    assert "32.0 MW" in large.notes


def test_unknown_feeder_name():
    with pytest.raises(FeederError, match="unknown feeder 'ieee13'"):
        feeders.load("ieee13")


def test_csv_round_trip(tmp_path):
    feeder = feeders.load("34bus")
    nodes, lines = feeder.to_tables()
    nodes.to_csv(tmp_path / "nodes.csv", index=False)
    lines.to_csv(tmp_path / "lines.csv", index=False)
    again = feeders.from_csv(tmp_path / "nodes.csv", tmp_path / "lines.csv")
    assert again.name == "nodes"
    np.testing.assert_array_equal(again.admittance_matrix, feeder.admittance_matrix)
    np.testing.assert_array_equal(again.pd_kw, feeder.pd_kw)


def test_admittance_rows_sum_to_zero_without_shunts():
    ybus = feeders.load("123bus").admittance_matrix
    np.testing.assert_allclose(ybus.sum(axis=1), 0, atol=1e-9)


@pytest.mark.parametrize("case", sorted(p.name for p in CASES.iterdir()))
def test_bad_feeder_reports_every_problem(case):
    folder = CASES / case
    expected = json.loads((folder / "expected.json").read_text())["problems"]
    with pytest.raises(FeederError) as excinfo:
        feeders.from_csv(folder / "nodes.csv", folder / "lines.csv")
    assert excinfo.value.problems == expected
    assert str(excinfo.value) == "; ".join(expected)
    nodes, lines = pd.read_csv(folder / "nodes.csv"), pd.read_csv(folder / "lines.csv")
    assert feeders.validate_tables(nodes, lines) == expected


def test_valid_feeder_has_no_problems():
    nodes, lines = feeders.load("34bus").to_tables()
    assert feeders.validate_tables(nodes, lines) == []


def test_valid_tiny_feeder_loads_with_out_of_service_line():
    nodes = io.StringIO("NODES,Tb,PD,QD\n1,1,0,0\n2,0,100,50\n3,0,80,40\n")
    lines = io.StringIO("FROM,TO,R,X,B,STATUS,TAP\n1,2,0.1,0.05,0,1,1\n2,3,0.1,0.05,0,1,1\n1,3,0.1,0.05,0,0,1\n")
    feeder = feeders.from_csv(nodes, lines, name="tiny")
    assert (feeder.name, feeder.n_buses, feeder.n_lines) == ("tiny", 3, 2)


def test_123bus_series_follow_the_donor_node_of_each_bus():
    from simulator.physics import timeseries

    large = feeders.load("123bus")
    series = timeseries.for_feeder(large)
    raw = timeseries.raw_series()
    for bus in (1, 2, 30, 31, 122):
        node = int(feeders.donor_nodes(123)[bus])
        shape = raw[f"active_power_node_{node}"].to_numpy()
        np.testing.assert_allclose(series.load_kw[:, bus], 0.8 * large.pd_kw[bus] * shape / shape.max())
        np.testing.assert_allclose(series.load_kvar[:, bus], 0.8 * large.qd_kvar[bus] * shape / shape.max())
    assert np.all(series.load_kw[:, 1:].max(axis=0) == pytest.approx(0.8 * large.pd_kw[1:]))
