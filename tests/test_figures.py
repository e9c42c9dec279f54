"""Figures are drawn from evaluation JSON alone."""

import json

import pytest
import typer

from cpo_agent import seeds
from cpo_agent.scale_plots import PANELS, violin_figure


def test_violin_figure_from_an_evaluation_json(tmp_path):
    rows = [{key: float(k) for key, _ in PANELS} for k in range(5)]
    flat = [{key: 1.0 for key, _ in PANELS} for _ in range(5)]  # a constant metric still draws
    payload = {
        "feeder": "123bus",
        "chargers": 500,
        "seed": 1,
        "policies": {"cafap": {"scenarios": rows}, "no_charging": {"scenarios": flat}},
    }
    path = violin_figure(payload, tmp_path / "out" / "metrics_violin.png")
    assert path.exists() and path.stat().st_size > 10_000


def test_seed_tables_average_per_seed_means_and_refuse_mixed_scenarios(tmp_path):

    def evaluation(name, rewards, *, seed=7, load=1.0):
        rows = [{metric: float(r) for metric, _, _ in seeds.METRICS} for r in rewards]
        payload = {"feeder": "34bus", "seed": seed, "chargers": 150, "load_multiplier": load, "scenario_file": None}
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(payload | {"policies": {"pi_td3": {"scenarios": rows}}}))
        return path

    runs = [("A", evaluation("a1", [1, 3])), ("A", evaluation("a2", [5, 7])), ("A", evaluation("a3", [9, 11]))]
    rows = seeds.aggregate([*runs, ("B", evaluation("b1", [0, 0], load=1.1))])
    a, b = rows
    assert a["per_seed"]["total_reward"] == [2.0, 6.0, 10.0] and a["mean"]["total_reward"] == 6.0
    assert a["sd"]["total_reward"] == pytest.approx(4.0) and a["seeds"] == 3  # sd over seeds, ddof 1
    assert a["per_scenario_reward_mean_over_seeds"] == [5.0, 7.0]
    assert b["load_multiplier"] == 1.1 and b["sd"]["total_reward"] == 0.0
    assert "| A | 1 | 3 |" in seeds.markdown(rows)
    oracle_rows = [{"total_reward": r} for r in (4.0, 100.0)]  # below seed a2's first scenario (5)
    payload = {"feeder": "34bus", "seed": 7, "chargers": 150, "load_multiplier": 1.0, "scenario_file": None}
    (tmp_path / "table.json").write_text(json.dumps(payload | {"policies": {"oracle": {"scenarios": oracle_rows}}}))
    seeds.check_bound(rows, tmp_path / "table.json")
    assert a["oracle_beaten_on_scenarios"] == 1 and "oracle_beaten_on_scenarios" not in b  # b: another load
    with pytest.raises(typer.BadParameter, match="different scenarios"):
        seeds.aggregate([runs[0], ("A", evaluation("a4", [1, 2], seed=8))])
