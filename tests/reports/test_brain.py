"""The brain report: the seeds' mean against the MPC and the oracle, and the days the shield made worse, by hand."""

import json

import pytest
import typer
from typer.testing import CliRunner

from cpo_agent.reports import brain


def evaluation(rows: dict[str, list[tuple[float, float, float]]], seed: int = 7) -> dict:
    """An evaluation JSON of 34bus with per-scenario (reward, violation [p.u.], satisfaction [%]) per policy."""
    return {
        "feeder": "34bus", "seed": seed, "chargers": 150, "load_multiplier": 1.0, "scenario_file": None,
        "policies": {name: {"scenarios": [{"total_reward": r, "voltage_violation_pu": -v, "user_satisfaction_pct": s}
                                          for r, v, s in days]} for name, days in rows.items()},
    }  # fmt: skip


def test_the_targets_by_hand(tmp_path):
    runs = [
        evaluation({"pi_td3": [(-100, 0.2, 90), (-300, 0.4, 100)], "pi_td3+shield": [(-80, 0.1, 90), (-320, 0.3, 96)]}),
        evaluation({"pi_td3": [(-200, 0.2, 95), (-200, 0.2, 95)], "pi_td3+shield": [(-100, 0.1, 95), (-100, 0.1, 95)]}),
    ]
    baselines = evaluation(
        {"mpc_dso": [(-150, 0.1, 90), (-250, 0.1, 90)], "oracle": [(-50, 0.05, 90), (-150, 0.05, 90)]}
    )
    summary = brain.summarise(runs, baselines, "pi_td3")
    alone, shielded = summary["rows"]
    assert alone["reward_mean"] == pytest.approx(-200) and alone["reward_sd"] == pytest.approx(0)
    assert shielded["reward_mean"] == pytest.approx((-200 - 100) / 2)
    assert shielded["reward_sd"] == pytest.approx(70.710678, rel=1e-6)  # ddof 1 over the seeds' means -200, -100
    assert shielded["reward_over_mpc"] == pytest.approx(150 / 200) and shielded["gap_to_oracle_pct"] == pytest.approx(
        50
    )
    assert shielded["violation_over_oracle"] == pytest.approx(0.15 / 0.05)
    assert (alone["days_at_or_above_mpc"], shielded["days_at_or_above_mpc"]) == (2, 3)  # -100, -200; -80, -100, -100
    assert summary["shielded_below_alone_scenarios"] == 1 and summary["scenario_days"] == 4  # only (-320 < -300)
    # 34bus: 33 non-slack buses, 300-step days
    assert summary["oracle_per_bus_step_violation_pu"] == pytest.approx(0.05 / (33 * 300))
    assert "| pi_td3+shield | 2 | -150 ± 71 |" in brain.markdown(summary)


def test_runs_on_other_scenarios_than_the_baselines_are_refused():
    run = evaluation({"pi_td3": [(-1, 0, 100)], "pi_td3+shield": [(-1, 0, 100)]}, seed=1)
    baselines = evaluation({"mpc_dso": [(-1, 0, 100)], "oracle": [(-1, 0, 100)]}, seed=2)
    with pytest.raises(typer.BadParameter, match="different scenarios"):
        brain.summarise([run], baselines, "pi_td3")


def test_the_command_writes_its_json(tmp_path):
    paths = []
    for name, rows in (("run", {"pi_td3": [(-2, 0.1, 99)], "pi_td3+shield": [(-1, 0.05, 98)]}),
                       ("base", {"mpc_dso": [(-1.5, 0.1, 90)], "oracle": [(-1, 0.05, 90)]})):  # fmt: skip
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(evaluation(rows)))
    out = tmp_path / "brain.json"
    result = CliRunner().invoke(brain.app, ["--run", str(paths[0]), "--baselines", str(paths[1]), "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["rows"][1]["reward_over_mpc"] == pytest.approx(1 / 1.5)
