"""The EV fleet, scenarios, the batched environment, its differentiable transition, heuristics and metrics."""

import io
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from typer.testing import CliRunner

from cpo_agent.algorithms import evaluate
from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
from simulator.physics import feeders, fleet, scenario
from simulator.physics.dynamics import RewardWeights
from simulator.physics.env import ChargingEnv, ExogenousSeries
from simulator.physics.fleet import EVParameters
from simulator.physics.gym_env import ChargingGymEnv

STEPS = 120


@pytest.fixture(scope="module")
def feeder():
    return feeders.load("34bus")


def small_set(feeder, *, count=3, seed=5, ev=None, n_chargers=40, n_steps=STEPS):
    return scenario.generate_many(feeder, count=count, seed=seed, n_chargers=n_chargers, n_steps=n_steps, ev=ev)


def run_episode(env, scenarios, policy):
    observation = env.reset(scenarios)
    powers, energies = [], []
    done = False
    while not done:
        result = env.step(policy(observation, env))
        powers.append(result.info["power_kw"].numpy())
        energies.append(result.info["energy_after_kwh"].numpy())
        observation, done = result.observation, result.done
    return np.stack(powers), np.stack(energies)


def random_policy(seed):
    generator = torch.Generator().manual_seed(seed)

    def act(observation, env):
        return torch.rand(observation.shape[0], env.n_chargers, generator=generator, dtype=torch.float64) * 2 - 1

    return act


def test_energy_bookkeeping_and_bounds_for_every_ev(feeder):
    ev = EVParameters(efficiency=0.9)
    scenarios = small_set(feeder, ev=ev)
    env = ChargingEnv(feeder, n_chargers=40)
    powers, energies = run_episode(env, scenarios, random_policy(0))
    dt = 0.25
    checked = 0
    for k, sc in enumerate(scenarios):
        for s in sc.sessions():
            stay = slice(s.arrival_step, s.departure_step)
            p = powers[stay, k, s.charger]
            expected = (
                s.arrival_energy_kwh
                + (np.clip(p, 0, None).sum() * ev.efficiency - np.clip(-p, 0, None).sum() / ev.efficiency) * dt
            )
            assert energies[s.departure_step - 1, k, s.charger] == pytest.approx(expected, abs=1e-9)
            trajectory = energies[stay, k, s.charger]
            assert trajectory.max() <= ev.capacity_kwh + 1e-9
            assert trajectory.min() >= min(s.arrival_energy_kwh, ev.min_energy_kwh) - 1e-9
            assert np.all(np.abs(p) <= 22.0 + 1e-12)
            checked += 1
        idle = ~sc.dense_sessions()["present"]
        assert np.all(powers[:, k][idle] == 0), "an empty port must draw no power"
    assert checked > 50


def test_cafap_reaches_desired_energy_whenever_the_stay_allows(feeder):
    ev = EVParameters(efficiency=0.95)
    scenarios = small_set(feeder, ev=ev, seed=9)
    env = ChargingEnv(feeder, n_chargers=40)
    cafap = ChargeAsFastAsPossible(40)
    _, energies = run_episode(env, scenarios, lambda obs, _: cafap.act(obs))
    reachable = 0
    for k, sc in enumerate(scenarios):
        for s in sc.sessions():
            needed = ev.desired_energy_kwh - s.arrival_energy_kwh
            possible = (s.departure_step - s.arrival_step) * 0.25 * ev.max_charge_kw * ev.efficiency
            final = energies[s.departure_step - 1, k, s.charger]
            if possible >= needed:
                reachable += 1
                assert final == pytest.approx(ev.desired_energy_kwh, abs=1e-9)
            else:
                assert final == pytest.approx(s.arrival_energy_kwh + possible, abs=1e-9)
    assert reachable > 0
    assert env.metrics.user_satisfaction_pct().min() <= 100.0


def test_differentiable_transition_reproduces_the_simulator_step(feeder):
    scenarios = small_set(feeder, count=2, n_chargers=40)
    env = ChargingEnv(feeder, n_chargers=40)
    observation = env.reset(scenarios)
    physics, series = env.physics, ExogenousSeries.from_scenarios(scenarios)
    energy = env.energy.clone()
    policy = random_policy(1)
    for t in range(STEPS - 1):
        action = policy(observation, env)
        result = env.step(action)
        exo = series.at(t)
        a = action.clone().requires_grad_(True)
        power, after = physics.apply_action(energy, a, exo)
        flow = physics.voltages(power, exo)
        assert flow.vm_pu.requires_grad, "the model must run the differentiable power-flow path"
        terms = physics.reward(power, after, flow.vm_pu, exo)
        torch.testing.assert_close(power.detach(), result.info["power_kw"], rtol=0, atol=0)
        torch.testing.assert_close(after.detach(), result.info["energy_after_kwh"], rtol=0, atol=0)
        torch.testing.assert_close(flow.vm_pu.detach(), result.info["vm_pu"], rtol=0, atol=1e-9)
        torch.testing.assert_close(terms.total.detach(), result.reward, rtol=1e-9, atol=1e-4)
        energy = physics.next_energy(after.detach(), series.at(t + 1))
        torch.testing.assert_close(energy, env.energy, rtol=0, atol=0)
        torch.testing.assert_close(physics.observe(energy, series.at(t + 1)), result.observation, rtol=0, atol=0)
        observation = result.observation


def test_reward_terms_add_up_and_user_term_applies_near_departure(feeder):
    scenarios = small_set(feeder, count=1, n_chargers=40)
    env = ChargingEnv(feeder, n_chargers=40, weights=RewardWeights(departure_window_steps=4))
    observation = env.reset(scenarios)
    saw_user_penalty = False
    for _ in range(STEPS):
        result = env.step(torch.zeros(1, 40, dtype=torch.float64))
        info = result.info
        total = info["reward_voltage"] + info["reward_profit"] + info["reward_user"]
        torch.testing.assert_close(total, result.reward)
        assert float(info["reward_profit"]) == 0.0
        exo = env.exogenous.at(info["t"])
        near = bool(((exo.steps_left > 0) & (exo.steps_left < 4)).any())
        assert (float(info["reward_user"]) < 0) == near
        saw_user_penalty |= near
        violated = bool(((info["vm_pu"] < 0.95) | (info["vm_pu"] > 1.05)).any())
        assert (float(info["reward_voltage"]) < 0) == violated
        if result.done:
            break
    assert saw_user_penalty
    del observation


def test_metrics_follow_the_paper_definitions(feeder):
    scenarios = small_set(feeder, count=2, n_chargers=40)
    env = ChargingEnv(feeder, n_chargers=40, record_voltages=True)
    powers, _ = run_episode(env, scenarios, random_policy(2))
    vm = np.stack(env.voltage_history)
    outside = (vm < 0.95) | (vm > 1.05)
    rows = env.metrics.per_scenario()
    for k, row in enumerate(rows):
        assert row["voltage_violations_per_bus"] == outside[:, k].sum()
        assert row["voltage_violation_steps"] == outside[:, k].any(axis=1).sum()
        assert row["voltage_violation_pu"] == pytest.approx(np.minimum(0, 0.05 - np.abs(1 - vm[:, k])).sum())
        assert row["energy_charged_mwh"] == pytest.approx(np.clip(powers[:, k], 0, None).sum() * 0.25 / 1000)
        assert row["energy_discharged_mwh"] == pytest.approx(np.clip(-powers[:, k], 0, None).sum() * 0.25 / 1000)
        assert row["ev_departures"] == scenarios[k].n_sessions


def test_seeds_reproduce_scenarios_and_frozen_files_replay_identically(feeder, tmp_path):
    first = small_set(feeder, count=2)
    again = small_set(feeder, count=2)
    other = small_set(feeder, count=2, seed=6)
    for a, b in zip(first, again, strict=True):
        for name, value in a.to_arrays().items():
            np.testing.assert_array_equal(value, b.to_arrays()[name])
    assert not np.array_equal(first[0].session_arrival, other[0].session_arrival)
    path = tmp_path / "frozen.npz"
    scenario.save_scenarios(path, first)
    loaded = scenario.load_scenarios(path)
    for a, b in zip(first, loaded, strict=True):
        assert a.start == b.start and a.ev == b.ev and a.seed == b.seed
        for name, value in a.to_arrays().items():
            np.testing.assert_array_equal(value, b.to_arrays()[name])
    metrics = []
    for scenarios in (first, loaded):
        env = ChargingEnv(feeder, n_chargers=40)
        run_episode(env, scenarios, random_policy(3))
        metrics.append(env.metrics.per_scenario())
    assert metrics[0] == metrics[1]


def test_real_sessions_from_csv(feeder):
    base = small_set(feeder, count=1)[0]
    start = base.start
    text = (
        "charger,arrival,departure,energy\n"
        f"0,{(start + np.timedelta64(60, 'm')).isoformat()},{(start + np.timedelta64(300, 'm')).isoformat()},20.5\n"
        "3,10,40,55.0\n"
    )
    sessions = fleet.sessions_from_csv(io.StringIO(text), start=start, step_minutes=15)
    assert [(s.charger, s.arrival_step, s.departure_step) for s in sessions] == [(0, 4, 20), (3, 10, 40)]
    replay = base.with_sessions(sessions)
    env = ChargingEnv(feeder, n_chargers=40)
    run_episode(env, [replay], lambda obs, e: ChargeAsFastAsPossible(40).act(obs))
    assert env.metrics.per_scenario()[0]["energy_charged_mwh"] == pytest.approx((70 - 20.5 + 70 - 55.0) / 1000)


def test_bad_inputs_get_clear_errors(feeder):
    scenarios = small_set(feeder, count=2)
    env = ChargingEnv(feeder, n_chargers=40)
    env.reset(scenarios)
    with pytest.raises(ValueError, match=r"shape \[2, 40\]"):
        env.step(torch.zeros(2, 39))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((2, 40), float("nan")))
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        env.step(torch.full((2, 40), 1.5))
    with pytest.raises(ValueError, match="40 chargers"):
        ChargingEnv(feeder, n_chargers=41).reset(scenarios)
    with pytest.raises(ValueError, match="efficiency"):
        EVParameters(efficiency=1.2)
    with pytest.raises(ValueError, match="min_energy_kwh"):
        EVParameters(min_energy_kwh=80)
    with pytest.raises(scenario.ScenarioError, match="load_multiplier"):
        scenario.generate(feeder, n_chargers=4, seed=0, load_multiplier=-1)
    base = scenarios[0]
    with pytest.raises(scenario.ScenarioError, match="unknown charger"):
        base.with_sessions([fleet.Session(40, 3, 10, 20.0)])
    with pytest.raises(scenario.ScenarioError, match="overlaps"):
        base.with_sessions([fleet.Session(1, 3, 10, 20.0), fleet.Session(1, 8, 20, 20.0)])
    with pytest.raises(scenario.ScenarioError, match="arrival energy"):
        base.with_sessions([fleet.Session(1, 3, 10, 90.0)])
    with pytest.raises(scenario.ScenarioError, match="NaN"):
        replace(base, load_kw=np.full_like(base.load_kw, np.nan))


def test_gymnasium_wrapper_passes_env_checker():
    env = ChargingGymEnv("34bus", n_chargers=40, n_steps=30)
    check_env(env, skip_render_check=True)
    observation, _ = env.reset(seed=3)
    assert observation.shape == (3 + 2 * 33 + 3 * 40,)


def test_evaluate_cli_writes_table_and_json(tmp_path):
    out = tmp_path / "eval.json"
    result = CliRunner().invoke(
        evaluate.app,
        [
            "--policy",
            "cafap",
            "--policy",
            "no_charging",
            "--scenarios",
            "2",
            "--seed",
            "4",
            "--chargers",
            "30",
            "--json",
            str(out),
            "--plots",
            str(tmp_path / "plots"),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "| cafap |" in result.output and "| no_charging |" in result.output
    payload = json.loads(out.read_text())
    assert payload["feeder"] == "34bus" and payload["seed"] == 4
    keys = {
        "costs_eur",
        "user_satisfaction_pct",
        "voltage_violations_per_bus",
        "voltage_violation_steps",
        "voltage_violation_pu",
        "energy_charged_mwh",
        "energy_discharged_mwh",
        "step_time_s",
        "total_reward",
    }
    for policy in ("cafap", "no_charging"):
        rows = payload["policies"][policy]["scenarios"]
        assert len(rows) == 2 and keys <= set(rows[0])
    assert (tmp_path / "plots" / "voltage_day.png").exists()
    bad = CliRunner().invoke(evaluate.app, ["--policy", "sac_unknown", "--scenarios", "1"])
    assert bad.exit_code != 0 and "unknown policy" in bad.output
