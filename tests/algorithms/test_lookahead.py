"""The shield's look-ahead (`cpo_agent.algorithms.lookahead`): what a kW moved now costs later, worked by hand on a
three-bus case, and what it does to the shield's corrections on the 34-bus feeder (less taken from the EVs ahead
of a deeper trough; nothing changed without a forecast)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cpo_agent.algorithms.lookahead import EnergyAtBuses, later_value_pu_per_kw, net_load_changes_kw
from cpo_agent.algorithms.shield import VoltageShield, violation_pu
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from simulator.physics.forecast import Forecast

# d|V_k| / dP_b [p.u./kW] of a slack and two loaded buses; |V| now just inside the band.
JACOBIAN = np.array([[0.0, 0.0, 0.0], [0.0, -1e-4, -0.5e-4], [0.0, -0.5e-4, -2e-4]])
VM_NOW = np.array([1.0, 0.955, 0.96])
# Step 1: 100 kW more at bus 1 (|V| 0.945, 0.955: bus 1 below); step 2: 200 kW more at both (0.925, 0.91: both).
CHANGES = np.array([[0.0, 100.0, 0.0], [0.0, 200.0, 200.0]])


def energy(give_kwh, per_step_kwh=5.0):
    zero = np.zeros(3)
    return EnergyAtBuses(
        np.array(give_kwh, dtype=float), zero, np.array([0.0, per_step_kwh, per_step_kwh]), zero, step_h=0.25
    )


@pytest.mark.parametrize(
    ("give_kwh", "per_step_kwh", "expected_less"),
    [
        ([0.0, 0.0, 0.0], 5.0, [0.0, 1.5e-4, 2.5e-4]),  # empty EVs: the deepest step's value (step 2: both low)
        ([0.0, 10.0, 10.0], 5.0, [0.0, 0.0, 0.0]),  # 20 kW EVs: both steps need full power (2 x 5 kWh): held
        ([0.0, 5.0, 5.0], 5.0, [0.0, 0.75e-4, 1.25e-4]),  # half of what the two steps would take: half the value
        # 200 kW EVs at both buses, sharing the work: at full power they lift bus 1 by 0.03 p.u. and bus 2 by 0.05.
        # Step 1 needs 1/6 of full power (bus 1 is 0.005 below), step 2 5/6 (bus 1 0.025 below; bus 2's 0.04 is
        # 4/5): 50 kWh from each bus, half of it held: half the value (at full power every step: 1 - 25/100).
        ([0.0, 25.0, 25.0], 50.0, [0.0, 0.75e-4, 1.25e-4]),
    ],
)
def test_a_kw_less_now_costs_the_violation_it_would_remove_at_the_deepest_coming_step(
    give_kwh, per_step_kwh, expected_less
):
    more, less = later_value_pu_per_kw(VM_NOW, JACOBIAN, CHANGES, energy(give_kwh, per_step_kwh), low=0.95, high=1.05)
    np.testing.assert_allclose(less, expected_less, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(more, 0.0)  # nothing above the band ahead: more load now costs nothing later


def test_a_forecast_reads_as_changes_from_now_and_a_missing_one_as_none():
    load = np.array([[10.0, 20.0], [12.0, 25.0], [9.0, 20.0]])
    pv = np.array([[0.0, 5.0], [0.0, 10.0], [1.0, 5.0]])
    zero = np.zeros(3)
    forecast = Forecast(load, load * 0.1, pv, zero, zero)
    changes = net_load_changes_kw([forecast, None])
    np.testing.assert_allclose(changes[0], [[2.0, 0.0], [-2.0, 0.0]])
    assert changes[1] is None
    assert net_load_changes_kw([Forecast(load[:1], load[:1], pv[:1], zero[:1], zero[:1])])[0].shape == (0, 2)


@pytest.fixture(scope="module")
def evening():
    """The 34-bus feeder's steps out of the band under full charging (its evening), with the EVs' energies."""
    feeder = feeders.load("34bus")
    day = scenario.generate(feeder, seed=5, n_chargers=150, n_steps=96)
    env = ChargingEnv(feeder, n_chargers=150)
    env.reset([day])
    states = []
    for _ in range(96):
        proposed, _ = env.physics.apply_setpoints(env.energy, torch.full_like(env.energy, 1e9), env.exo_now)
        if violation_pu(env.physics.voltages(proposed, env.exo_now).vm_pu.numpy())[0] > 0:
            states.append((env.energy.clone(), env.exo_now, proposed))
        env.step_setpoints(torch.full_like(env.energy, 1e9))
    assert len(states) >= 5
    return env.physics, feeder, states


def trough(feeder, extra_kw):
    """A forecast whose next 15 steps add ``extra_kw`` to every bus's load (row 0: now, unchanged)."""
    n = len(feeder.bus_ids)
    load = np.zeros((16, n))
    load[1:] = extra_kw
    zero = np.zeros(16)
    return Forecast(load, np.zeros((16, n)), np.zeros((16, n)), zero, zero)


def test_ahead_of_a_deeper_trough_the_shield_takes_less_from_the_evs_and_without_a_forecast_nothing_changes(evening):
    physics, feeder, states = evening
    deeper = trough(feeder, 200.0)
    moved = {"alone": 0.0, "ahead": 0.0}
    for energy, exo, proposed in states:
        alone = VoltageShield(physics).project(energy, proposed, exo)
        assert torch.equal(VoltageShield(physics, lookahead=0.0).project(energy, proposed, exo, forecasts=[deeper]),
                           alone)  # fmt: skip
        assert torch.equal(VoltageShield(physics).project(energy, proposed, exo, forecasts=[None]), alone)
        ahead = VoltageShield(physics).project(energy, proposed, exo, forecasts=[deeper])
        before = violation_pu(physics.voltages(proposed, exo).vm_pu.numpy())[0]
        assert violation_pu(physics.voltages(ahead, exo).vm_pu.numpy())[0] <= before + 1e-12  # never worse
        clipped, _ = physics.apply_setpoints(energy, ahead, exo)
        np.testing.assert_allclose(clipped.numpy(), ahead.numpy(), atol=1e-9)  # within every limit
        moved["alone"] += float((proposed - alone).abs().sum())
        moved["ahead"] += float((proposed - ahead).abs().sum())
    assert moved["ahead"] < moved["alone"]


def test_the_evaluation_looks_ahead_only_on_a_forecast_and_its_weight_zero_is_the_step_alone_shield(tmp_path):
    """`evaluate --shield-forecast` hands a policy that reads no forecast's shield one; at weight 0 the day is the
    step-alone shield's, bit for bit (CAFAP charges flat out: its evening is out of the band)."""
    import json

    from typer.testing import CliRunner

    from cpo_agent.algorithms.evaluate import app

    def day(*options):
        out = tmp_path / f"eval{len(list(tmp_path.iterdir()))}.json"
        result = CliRunner().invoke(app, ["--policy", "cafap+shield", "--scenarios", "1", "--seed", "901",
                                          "--json", str(out), *options])  # fmt: skip
        assert result.exit_code == 0, result.output
        row = json.loads(out.read_text())["policies"]["cafap+shield"]["scenarios"][0]
        return {k: v for k, v in row.items() if k != "step_time_s"}  # a wall-clock time, not the day's

    alone = day()
    assert day("--shield-forecast", "--shield-lookahead", "0") == alone
    assert day("--shield-lookahead", "1") == alone  # no forecast read, none handed: each step alone
    ahead = day("--shield-forecast")
    assert ahead["total_reward"] != alone["total_reward"]


@pytest.mark.parametrize("weight", [-0.5, float("inf"), float("nan"), 1e4])
def test_a_look_ahead_weight_the_lp_cannot_price_is_refused_with_its_value(weight):
    from typer.testing import CliRunner

    from cpo_agent.algorithms.evaluate import app

    physics = ChargingEnv(feeders.load("34bus"), n_chargers=3).physics
    with pytest.raises(ValueError, match="look-ahead weight"):
        VoltageShield(physics, lookahead=weight)
    options = ["--policy", "cafap+shield", "--scenarios", "1", "--shield-lookahead", str(weight)]
    result = CliRunner().invoke(app, options)
    assert result.exit_code == 2 and "shield-lookahead" in result.output
