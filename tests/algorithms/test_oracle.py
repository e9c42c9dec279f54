"""The perfect-foresight oracle against an analytically known optimum, and its replay within every bound."""

import io

import numpy as np
import pandas as pd
import pytest

from cpo_agent.algorithms.oracle import OracleConfig, solve_scenario
from simulator.physics import feeders, power_flow, scenario
from simulator.physics.fleet import EVParameters, Session

STEPS = 12


@pytest.fixture(scope="module")
def tiny():
    nodes = io.StringIO("NODES,Tb,PD,QD\n1,1,0,0\n2,0,50,20\n3,0,50,20\n")
    lines = io.StringIO("FROM,TO,R,X\n1,2,2.0,1.0\n2,3,2.0,1.0\n")
    return feeders.from_csv(nodes, lines, name="tiny")


def tiny_scenario(feeder, prices, sessions, load_kw=10.0, discharge_factor=0.5):
    load = np.full((STEPS, 3), load_kw)
    load[:, 0] = 0
    columns = {
        "session_charger": np.array([s.charger for s in sessions]),
        "session_arrival": np.array([s.arrival_step for s in sessions]),
        "session_departure": np.array([s.departure_step for s in sessions]),
        "session_energy_kwh": np.array([s.arrival_energy_kwh for s in sessions], dtype=float),
    }
    return scenario.Scenario(
        feeder="tiny",
        start=pd.Timestamp("2020-09-01 05:00", tz="UTC"),
        step_minutes=15,
        load_kw=load,
        load_kvar=load * 0.4,
        pv_kw=np.zeros_like(load),
        price_charge_eur_mwh=np.asarray(prices, float),
        price_discharge_eur_mwh=np.asarray(prices, float) * discharge_factor,
        charger_bus=np.array([1, 2]),
        ev=EVParameters(),
        **columns,
    )


def test_cheapest_steps_are_charged_first(tiny):
    prices = [50, 40, 10, 60, 30, 70, 20, 80, 90, 45, 35, 55]
    need_kwh = 22.0 * 0.25 * 2.5
    # Discharging earns nothing here, so the optimum never discharges (no arbitrage to exploit).
    sc = tiny_scenario(tiny, prices, [Session(0, 1, 11, 70.0 - need_kwh)], discharge_factor=0.0)
    result = solve_scenario(tiny, sc, OracleConfig(objective="targets", passes=1))
    power = result.power_kw[:, 0]
    # Fractional knapsack: full power at the two cheapest steps of the stay (10, 20 EUR/MWh), half at the third (30).
    expected = np.zeros(STEPS)
    expected[[2, 6]] = 22.0
    expected[4] = 11.0
    np.testing.assert_allclose(power, expected, atol=1e-6)
    assert result.power_kw[:, 1].max() == 0  # an empty port never draws power
    assert result.simulated_reward == pytest.approx(-sum(expected * 0.25 * np.array(prices) / 1000), abs=1e-6)


def test_discharge_supports_voltage_and_replay_respects_every_bound(tiny):
    prices = [40.0] * STEPS
    sessions = [Session(0, 0, 12, 60.0), Session(1, 2, 9, 30.0)]
    sc = tiny_scenario(tiny, prices, sessions, load_kw=830.0)
    heavy = power_flow.solve(tiny, sc.load_kw - sc.pv_kw, sc.load_kvar).vm_pu
    assert heavy.min() < 0.95, "the case needs an under-voltage that V2G can relieve"
    result = solve_scenario(tiny, sc, OracleConfig(objective="targets", shortfall_weight=1.0))
    power = result.power_kw
    assert power.min() < 0, "the oracle should discharge to lift the voltage"
    assert np.all(np.abs(power) <= 22.0 + 1e-9)
    for s in sessions:
        energy = s.arrival_energy_kwh + np.cumsum(power[s.arrival_step : s.departure_step, s.charger]) * 0.25
        assert energy.max() <= 70 + 1e-9 and energy.min() >= min(15.0, s.arrival_energy_kwh) - 1e-9
        idle = np.ones(STEPS, bool)
        idle[s.arrival_step : s.departure_step] = False
        assert np.all(power[idle, s.charger] == 0)
    assert result.solve_time_s < 10


@pytest.mark.slow
def test_the_reward_exact_oracle_is_above_every_policy_and_its_lp_predicts_the_replay():
    """On held-out 34-bus days the oracle maximises the scored reward itself, so no policy may beat it. Days of
    150 steps, half the default, so each LP solves in about half the time (the rewards and solve times print with
    ``pytest -s -k above_every_policy``); docs/results.md has the full days."""
    from cpo_agent.algorithms.evaluation import evaluate_policy
    from cpo_agent.algorithms.registry import load_policy

    feeder = feeders.load("34bus")
    days = scenario.generate_many(feeder, count=2, seed=1, n_chargers=150, n_steps=150)
    results = {
        name: evaluate_policy(load_policy(name, feeder=feeder, n_chargers=150), feeder, days).scenarios
        for name in ("oracle", "pi_td3", "td3", "cafap", "no_charging")
    }
    for k in range(len(days)):
        oracle = results["oracle"][k]
        print(
            f"day {k}: LP {oracle['solve_time_s']:.1f} s,", {n: round(r[k]["total_reward"]) for n, r in results.items()}
        )
        for name, rows in results.items():
            assert oracle["total_reward"] >= rows[k]["total_reward"], (k, name)
        assert abs(oracle["lp_reward"] - oracle["total_reward"]) <= 0.03 * abs(oracle["total_reward"])
        assert oracle["solve_time_s"] <= 60


@pytest.mark.slow
def test_mpc_decides_from_the_observation_alone_and_the_perfect_one_plans_offline():
    from cpo_agent.algorithms.evaluation import evaluate_policy
    from cpo_agent.algorithms.mpc import MPCPolicy, PerfectMPCPolicy
    from cpo_agent.algorithms.registry import load_policy
    from simulator.physics.env import ChargingEnv

    feeder = feeders.load("34bus")
    day = scenario.generate_many(feeder, count=1, seed=1, n_chargers=150)[0]
    online = load_policy("mpc", feeder=feeder, n_chargers=150)
    assert isinstance(online, MPCPolicy) and not hasattr(online, "plan")  # runnable by the agent service
    env = ChargingEnv(feeder, n_chargers=150)
    observation = env.reset([day])
    for _ in range(30):
        action = online.act(observation)
        assert action.shape == (1, 150) and bool((action.abs() <= 1).all())
        observation = env.step(action).observation
    assert max(online.decision_times_s) < 5.0
    perfect = load_policy("mpc", feeder=feeder, n_chargers=150, forecast="perfect", horizon=16)
    assert isinstance(perfect, PerfectMPCPolicy) and perfect.name == "mpc_perfect"
    mpc = evaluate_policy(perfect, feeder, [day], batch_size=1).scenarios[0]
    cafap = evaluate_policy(load_policy("cafap", feeder=feeder, n_chargers=150), feeder, [day]).scenarios[0]
    assert mpc["total_reward"] > cafap["total_reward"] and mpc["step_time_s"] < 1.0
    with pytest.raises(ValueError, match="forecast"):
        load_policy("mpc", feeder=feeder, n_chargers=150, forecast="crystal ball")


@pytest.mark.slow
def test_on_a_rated_grid_the_oracle_is_above_every_policy_the_shielded_ones_included():
    """A SimBench LV day on which charging at full power overloads the transformer (two chargers per household):
    the oracle plans the thermal term too and stays above every policy, the shielded heuristics and the shielded
    MPC on the DSO's forecast included; the shield itself leaves no overload (rewards print with ``pytest -s``)."""
    from cpo_agent.algorithms.evaluation import evaluate_policy
    from cpo_agent.algorithms.registry import load_policy

    name, chargers = "simbench:1-LV-semiurb4--0-sw", 82
    grid = feeders.load(name)
    day = scenario.generate(grid, n_chargers=chargers, seed=4, n_steps=96, profiles="simbench", days="test")
    rows = {}
    for policy in ("oracle", "cafap", "no_charging", "mpc"):
        agent = load_policy(
            policy, feeder=grid, n_chargers=chargers, forecast="dso" if policy == "mpc" else "persistence"
        )
        rows[policy] = evaluate_policy(agent, grid, [day]).scenarios[0]
        if policy != "oracle":
            rows[f"{policy}+shield"] = evaluate_policy(agent, grid, [day], shield=True).scenarios[0]
    print({k: (round(r["total_reward"], 1), r["overloaded_branch_steps"]) for k, r in rows.items()})
    assert rows["cafap"]["overloaded_branch_steps"] > 0 and rows["cafap+shield"]["overloaded_branch_steps"] == 0
    for policy, row in rows.items():
        assert rows["oracle"]["total_reward"] >= row["total_reward"], policy


def test_under_a_dsos_site_limit_the_mpc_plans_within_it():
    """The DSO's limits ahead as rows of the MPC's LP (one per window step): its decisions stay within them, and
    without them the same days would exceed the limit (so it binds)."""
    import torch

    from cpo_agent.algorithms.registry import load_policy
    from cpo_agent.algorithms.site_limit import SiteLimit
    from simulator.physics.env import ChargingEnv

    feeder = feeders.load("34bus")
    day = scenario.generate_many(feeder, count=1, seed=1, n_chargers=150)[0]
    limited, free = (load_policy("mpc", feeder=feeder, n_chargers=150) for _ in range(2))
    limit = SiteLimit(60.0, 10.0)
    env = ChargingEnv(feeder, n_chargers=150)
    observation = env.reset([day])
    over_without = 0
    for _ in range(48):
        assert env.physics is not None
        limited.take_site_limits([[limit] * 16])
        action = limited.act(observation)
        power, _ = env.physics.apply_action(env.energy, action.clamp(-1.0, 1.0), env.exo_now)
        free_power, _ = env.physics.apply_action(env.energy, free.act(observation).clamp(-1.0, 1.0), env.exo_now)
        over_without += int(float(free_power.sum()) > limit.import_kw + 1e-3)
        # HiGHS's feasibility tolerance (1e-7 of a row of ~1e3 kW) is well below 1 W.
        assert -limit.export_kw - 1e-3 <= float(power.sum()) <= limit.import_kw + 1e-3
        observation = env.step_setpoints(torch.as_tensor(power)).observation
    assert over_without >= 1
