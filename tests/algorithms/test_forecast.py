"""The DSO's forecast (`simulator.physics.forecast`) and the MPC that plans on it (`--forecast dso`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from cpo_agent.algorithms.evaluation import evaluate_policy
from cpo_agent.algorithms.registry import load_policy
from simulator.physics import feeders, scenario
from simulator.physics.forecast import dso_forecast


@pytest.fixture(scope="module")
def day():
    return scenario.generate(feeders.load("34bus"), seed=31, n_chargers=30, n_steps=96)


def test_the_forecast_is_exact_now_and_errs_more_with_lead_time_as_stated(day):
    exact = dso_forecast(day, 10, horizon=16, error=0.0)
    np.testing.assert_array_equal(exact.load_kw, day.load_kw[10:26])
    np.testing.assert_array_equal(exact.price_charge_eur_mwh, day.price_charge_eur_mwh[10:26])
    errs = []
    for t in range(0, 60):
        f = dso_forecast(day, t, horizon=16, error=0.05, seed=3)
        np.testing.assert_array_equal(f.load_kw[0], day.load_kw[t])  # step t itself is the feed's: exact
        assert (f.pv_kw >= 0).all()
        truth = day.load_kw[t : t + 16]
        busy = truth > 1.0
        errs.append(np.where(busy, f.load_kw / np.where(busy, truth, 1.0) - 1.0, np.nan))
    relative = np.stack(errs)  # [t, lead, bus]
    sd_at = [float(np.nanstd(relative[:, k])) for k in (1, 8, 15)]
    assert sd_at[0] < sd_at[1] < sd_at[2]
    assert sd_at[2] == pytest.approx(0.05 * np.sqrt(15 / 16), rel=0.15)  # the stated error at that lead time
    again = dso_forecast(day, 7, horizon=16, error=0.05, seed=3)
    np.testing.assert_array_equal(again.load_kw, dso_forecast(day, 7, horizon=16, error=0.05, seed=3).load_kw)
    assert dso_forecast(day, 90, horizon=16).load_kw.shape[0] == 6  # the day's end
    with pytest.raises(ValueError, match=">= 0"):
        dso_forecast(day, 0, error=-0.1)


def _relative_sd(day, horizon: int, leads: tuple[int, ...]) -> list[float]:
    """The forecast's relative load error (one standard deviation) at each of ``leads``, over the day's steps."""
    errs = []
    for t in range(0, day.n_steps - horizon):
        f = dso_forecast(day, t, horizon=horizon, error=0.05, seed=3)
        truth = day.load_kw[t : t + horizon]
        busy = truth > 1.0
        errs.append(np.where(busy, f.load_kw / np.where(busy, truth, 1.0) - 1.0, np.nan))
    relative = np.stack(errs)
    return [float(np.nanstd(relative[:, k])) for k in leads]


def test_a_forecast_that_reaches_further_is_no_more_accurate_where_both_reach():
    # A 16-step and a 48-step forecast of the same day: the same error at lead 15 (before, sigma scaled with the
    # horizon asked, and the 48-step one erred sqrt(3) times less there), and the longer one's error goes on growing
    # with the lead as stated. Tolerance: ~1000 busy samples per lead, the sd's own sampling error ~3 %.
    day = scenario.generate(feeders.load("34bus"), seed=31, n_chargers=30, n_steps=200)
    short = _relative_sd(day, 16, (15,))[0]
    at_15, at_47 = _relative_sd(day, 48, (15, 47))
    assert at_15 == pytest.approx(short, rel=0.15)
    assert at_15 == pytest.approx(0.05 * np.sqrt(15 / 16), rel=0.15)
    assert at_47 == pytest.approx(0.05 * np.sqrt(47 / 16), rel=0.15)


def test_the_mpc_on_the_dso_forecast_is_its_own_row_and_steps_without_the_scenarios(day):
    feeder = feeders.load("34bus")
    policy = load_policy("mpc", feeder=feeder, n_chargers=30, forecast="dso", horizon=8)
    result = evaluate_policy(policy, feeder, [day], batch_size=1)
    assert result.policy == "mpc_dso" and len(result.scenarios) == 1
    persistence = evaluate_policy(load_policy("mpc", feeder=feeder, n_chargers=30, horizon=8), feeder, [day])
    assert persistence.policy == "mpc"
    assert np.isfinite(result.scenarios[0]["total_reward"])


def test_the_forecast_mpc_decides_step_by_step_on_what_it_is_handed():
    """Not a planner (it runs online); handed a forecast it plans on it, without one on persistence."""
    from cpo_agent.algorithms.policies import is_planner, takes_forecasts
    from simulator.physics.env import ChargingEnv
    from simulator.physics.layout import ObservationLayout

    feeder = feeders.load("34bus")
    day = scenario.generate(feeder, seed=5, n_chargers=30, n_steps=96)
    policy = load_policy("mpc", feeder=feeder, n_chargers=30, forecast="dso", horizon=8)
    assert takes_forecasts(policy) and not is_planner(policy)
    env = ChargingEnv(feeder, n_chargers=30)
    observation = env.reset([day])
    for _ in range(40):  # to mid-morning, EVs connected
        observation = env.step(torch.zeros(1, 30, dtype=torch.float64)).observation
    assert (observation[0, ObservationLayout(feeder.n_buses, 30).block("steps_left")] > 0).any()
    persistence = load_policy("mpc", feeder=feeder, n_chargers=30, horizon=8)
    policy.take_forecasts([None])
    assert torch.equal(policy.act(observation), persistence.act(observation))
    exact = dso_forecast(day, env.t, horizon=8, error=0.0)
    changed = dataclasses.replace(exact, load_kw=exact.load_kw * 1.5)
    policy.take_forecasts([changed])
    assert not torch.equal(policy.act(observation), persistence.act(observation))
