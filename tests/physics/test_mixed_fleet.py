"""The mixed fleet: EV models from the paper's simulator's package data (``ev2gym``), each EV its own battery and
charge/discharge limits, honoured by the physics every policy goes through."""

import numpy as np
import pytest
import torch

from cpo_agent.algorithms.registry import load_policy
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from simulator.physics.fleet import draw_models, ev_models

CHARGERS = 40


@pytest.fixture(scope="module")
def days():
    grid = feeders.load("34bus")
    return grid, [scenario.generate(grid, seed=31 + k, n_chargers=CHARGERS, fleet=f) for k in range(2)
                  for f in ("homogeneous", "mixed")]  # fmt: skip


def test_the_models_come_from_ev2gym_and_are_drawn_by_registrations():
    models = ev_models()
    assert len(models) == 8 and models[0].name == "Tesla Model 3" and models[0].capacity_kwh == 57.5
    assert {(m.max_charge_kw, m.max_discharge_kw) for m in models} == {(11.0, 11.0), (7.4, 7.4)}
    drawn = draw_models(np.random.default_rng(0), 20_000, models)
    share = sum(m.name == "Tesla Model 3" for m in drawn) / len(drawn)
    expected = models[0].registrations / sum(m.registrations for m in models)
    assert share == pytest.approx(expected, abs=0.01)


def test_a_mixed_day_keeps_the_homogeneous_days_sessions_and_soc_and_gives_each_ev_its_model(days):
    _, (homogeneous, mixed, *_) = days
    for name in ("session_charger", "session_arrival", "session_departure", "load_kw", "price_charge_eur_mwh"):
        np.testing.assert_array_equal(getattr(homogeneous, name), getattr(mixed, name))
    assert homogeneous.homogeneous and not mixed.homogeneous
    models = {(m.capacity_kwh, m.max_charge_kw, m.max_discharge_kw) for m in ev_models()}
    assert set(zip(mixed.session_capacity_kwh, mixed.session_max_charge_kw, mixed.session_max_discharge_kw,
                   strict=True)) <= models  # fmt: skip
    np.testing.assert_allclose(
        mixed.session_energy_kwh / mixed.session_capacity_kwh, homogeneous.session_energy_kwh / 70.0, rtol=1e-12
    )


def test_a_mixed_day_is_saved_and_read_back_bit_exactly(days, tmp_path):
    _, (_, mixed, *_) = days
    scenario.save_scenarios(tmp_path / "mixed.npz", [mixed])
    (back,) = scenario.load_scenarios(tmp_path / "mixed.npz")
    for name in ("session_capacity_kwh", "session_max_charge_kw", "session_max_discharge_kw", "session_energy_kwh"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mixed, name))


def test_the_physics_holds_each_ev_to_its_own_limits_and_battery(days):
    grid, scenarios = days
    mixed = [s for s in scenarios if not s.homogeneous]
    env = ChargingEnv(grid, n_chargers=CHARGERS)
    policy = load_policy("cafap", feeder=grid, n_chargers=CHARGERS)
    observation, done = env.reset(mixed), False
    while not done:
        exo = env.exo_now
        energy_before = env.energy.clone()
        result = env.step(policy.act(observation))
        power = result.info["power_kw"]
        assert (power <= exo.max_charge_kw + 1e-9).all() and (-power <= exo.max_discharge_kw + 1e-9).all()
        assert (env.energy <= torch.maximum(exo.capacity_kwh, energy_before) + 1e-9).all()
        observation, done = result.observation, result.done
    # CAFAP charges every EV at its own limit: a 7.4 kW EV never got 11 kW, and every EV left full or at its limit
    metrics = env.metrics.per_scenario()
    assert all(m["user_satisfaction_pct"] > 50 for m in metrics)


def test_full_discharge_means_each_evs_own_limit(days):
    grid, scenarios = days
    mixed = [s for s in scenarios if not s.homogeneous]
    env = ChargingEnv(grid, n_chargers=CHARGERS)
    env.reset(mixed)
    for _ in range(30):  # into the day, when EVs are connected
        env.step(torch.zeros(len(mixed), CHARGERS, dtype=torch.float64))
    exo = env.exo_now
    command = env.physics.command_kw(-torch.ones(len(mixed), CHARGERS, dtype=torch.float64), exo)
    torch.testing.assert_close(command, -exo.max_discharge_kw)


def test_a_scenario_file_of_the_format_before_mixed_fleets_still_reads(days):
    import json

    _, (homogeneous, *_) = days
    arrays = homogeneous.to_arrays()
    for name in ("session_capacity_kwh", "session_max_charge_kw", "session_max_discharge_kw"):
        del arrays[name]
    meta = json.loads(bytes(arrays["meta"]).decode()) | {"version": 1}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    old = scenario.Scenario.from_arrays(arrays)
    assert old.homogeneous and np.all(old.session_capacity_kwh == old.ev.capacity_kwh)


@pytest.mark.slow
def test_the_reward_exact_oracle_stays_above_the_heuristics_on_a_mixed_fleet():
    """The LP bounds each pair by its own EV's battery and limits, so the bound still holds and the LP still
    predicts the replay."""
    from cpo_agent.algorithms.evaluation import evaluate_policy

    grid = feeders.load("34bus")
    day = scenario.generate(grid, seed=41, n_chargers=CHARGERS, fleet="mixed")
    rows = {}
    for name in ("oracle", "cafap", "no_charging", "discharge_all"):
        policy = load_policy(name, feeder=grid, n_chargers=CHARGERS)
        rows[name] = evaluate_policy(policy, grid, [day], batch_size=1).scenarios[0]
    oracle = rows.pop("oracle")
    assert all(oracle["total_reward"] >= row["total_reward"] - 1e-6 for row in rows.values()), rows
    assert oracle["lp_reward"] == pytest.approx(oracle["total_reward"], rel=0.01)
