"""Figures are drawn from evaluation JSON alone."""

import json

import pytest
import typer

from cpo_agent.reports import seeds
from cpo_agent.reports.scale_plots import PANELS, violin_figure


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


def _evaluation_json(tmp_path, name, policies, *, seed=1, load=2.8):
    """An evaluation JSON of the 123-bus case whose policies have these per-scenario total rewards."""
    payload = {"feeder": "123bus", "seed": seed, "chargers": 500, "load_multiplier": load, "scenario_file": None}
    blocks = {
        policy: {"scenarios": [{metric: float(r) for metric, _, _ in seeds.METRICS} | {"step_time_s": 0.1} for r in rs]}
        for policy, rs in policies.items()
    }
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(payload | {"policies": blocks}))
    return path


def test_combined_table_keeps_the_shared_first_scenarios_and_lists_where_the_bound_is_beaten(tmp_path):
    from cpo_agent.reports import combine

    cheap = _evaluation_json(tmp_path, "cheap", {"cafap": [-9, -8, -7, -6], "pi_td3": [-3, -1, -5, -1]})
    slow = _evaluation_json(tmp_path, "slow", {"oracle": [-2, -2, -1]})
    combined = combine.combine([cheap, slow])
    assert [len(b["scenarios"]) for b in combined["policies"].values()] == [3, 3, 3]
    assert combined["parts"] == [str(cheap), str(slow)] and combined["load_multiplier"] == 2.8
    assert combine.scenarios_beating(combined, "oracle") == {"cafap": [], "pi_td3": [1]}
    assert len(combine.combine([cheap], scenarios=2)["policies"]["cafap"]["scenarios"]) == 2
    cases = [
        ([cheap, _evaluation_json(tmp_path, "other", {"oracle": [0]}, seed=2)], None, "different cases"),
        ([cheap, _evaluation_json(tmp_path, "twice", {"cafap": [0, 0, 0]})], None, "more than one part"),
        ([cheap, slow], 4, "between 1 and 3"),
    ]
    for parts, count, message in cases:
        with pytest.raises(ValueError, match=message):
            combine.combine(parts, scenarios=count)


def test_combine_takes_one_named_row_of_a_file_under_another_name(tmp_path):
    from cpo_agent.reports import combine

    old = _evaluation_json(tmp_path, "old", {"cafap": [-9, -8], "pi_td3": [-5, -5]})
    new = _evaluation_json(tmp_path, "new", {"pi_td3": [-3, -4], "pi_td3+shield": [-2, -3]})
    combined = combine.combine([old, f"pi_td3 (new)={new}#pi_td3", f"{new}#pi_td3+shield"])
    assert list(combined["policies"]) == ["cafap", "pi_td3", "pi_td3 (new)", "pi_td3+shield"]
    assert [r["total_reward"] for r in combined["policies"]["pi_td3 (new)"]["scenarios"]] == [-3, -4]
    for part, message in ((f"x={new}", "a NAME= part must be one policy"), (f"{new}#td3", "has no policy 'td3'")):
        with pytest.raises(ValueError, match=message):
            combine.combine([old, part])
    (tmp_path / "load=2.8").mkdir()  # a folder with "=" in its name is a path, not a NAME
    moved = tmp_path / "load=2.8" / "new.json"
    moved.write_text(new.read_text())
    assert list(combine.combine([f"{moved}#pi_td3", f"shielded={moved}#pi_td3+shield"])["policies"]) == [
        "pi_td3",
        "shielded",
    ]


def test_combine_cli_prints_the_table_and_writes_the_json(tmp_path, capsys):
    from typer.testing import CliRunner

    from cpo_agent.reports import combine

    cheap = _evaluation_json(tmp_path, "cheap", {"cafap": [-9, -8]})
    slow = _evaluation_json(tmp_path, "slow", {"oracle": [-1, -1]})
    result = CliRunner().invoke(
        combine.app, [str(cheap), str(slow), "--bound", "oracle", "--json", str(tmp_path / "t.json")]
    )
    assert result.exit_code == 0, result.output
    assert "| oracle |" in result.output and "oracle >= every policy on all 2 scenarios" in result.output
    assert json.loads((tmp_path / "t.json").read_text())["bound"]["beaten_on_scenarios"] == {"cafap": []}
    result = CliRunner().invoke(combine.app, [str(cheap), str(slow), "--bound", "mpc"])
    assert result.exit_code == 2 and "no 'mpc'" in result.output
