"""The DSO's forecast as the actor's input: each window's change from now, at every bus and in the price."""

from dataclasses import asdict

import numpy as np
import pytest
import torch

from cpo_agent.algorithms.forecast_input import WINDOWS, feature_count, forecast_features, horizon_of, windows_for
from simulator.physics.forecast import Forecast
from simulator.physics.layout import ObservationLayout


def flat(grid, rows=16, load_kw=100.0, price=50.0):
    load = np.full((rows, grid.n_buses), load_kw)
    prices = np.full(rows, price)
    return Forecast(load_kw=load, load_kvar=load * 0.3, pv_kw=np.zeros_like(load), price_charge_eur_mwh=prices,
                    price_discharge_eur_mwh=prices.copy())  # fmt: skip


def observation_now(grid, layout, load_kw=100.0, price=50.0):
    """An observation whose p block and price are those of a flat day at ``load_kw`` and ``price``."""
    obs = torch.zeros(1, layout.size, dtype=torch.float64)
    obs[0, layout.block("p")] = -load_kw / grid.s_base_kva
    obs[0, 2] = price / 1000 * 10
    return obs


def test_a_flat_forecast_and_no_forecast_read_the_same(grid):
    layout = ObservationLayout(grid.n_buses, 4)
    obs = observation_now(grid, layout).repeat(2, 1)
    features = forecast_features(obs, [flat(grid), None], layout, grid.s_base_kva)
    assert features.shape == (2, feature_count(layout))
    np.testing.assert_allclose(features.numpy(), 0.0, atol=1e-12)


@pytest.mark.parametrize("rise_from", [1, 4, 8, 12, 15])
def test_a_coming_rise_shows_in_its_windows_only(grid, rise_from):
    layout = ObservationLayout(grid.n_buses, 4)
    forecast = flat(grid)
    forecast.load_kw[rise_from:, 5] += 50.0  # bus 5's load 50 kW higher from this lead on
    forecast.price_charge_eur_mwh[rise_from:] += 20.0
    features = forecast_features(observation_now(grid, layout), [forecast], layout, grid.s_base_kva).numpy()[0]
    per_bus = features[: len(WINDOWS) * layout.bus_block].reshape(len(WINDOWS), layout.bus_block)
    prices = features[len(WINDOWS) * layout.bus_block :]
    for w, (first, last) in enumerate(WINDOWS):
        share = len([k for k in range(first, last) if k >= rise_from]) / (last - first)
        assert per_bus[w, 4] == pytest.approx(-50.0 / grid.s_base_kva * share)  # column 4: bus 5 (no slack)
        assert prices[w] == pytest.approx(20.0 / 1000 * 10 * share)
    assert np.delete(per_bus, 4, axis=1) == pytest.approx(0.0)


def test_a_short_forecast_at_the_days_end_holds_its_last_row(grid):
    layout = ObservationLayout(grid.n_buses, 4)
    forecast = flat(grid, rows=3)
    forecast.load_kw[2:] += 10.0  # the last known row holds over the rest of the horizon
    features = forecast_features(observation_now(grid, layout), [forecast], layout, grid.s_base_kva).numpy()[0]
    per_bus = features[: len(WINDOWS) * layout.bus_block].reshape(len(WINDOWS), layout.bus_block)
    assert per_bus[1:, 0] == pytest.approx(-10.0 / grid.s_base_kva)
    assert per_bus[0, 0] == pytest.approx(-10.0 / grid.s_base_kva * 2 / 3)


def test_the_forecast_actor_shares_a_batch_across_sites_and_the_mpc_does_not(grid):
    """The MPC keeps each row's last plan, so several sites get one object each; the forecast-reading actor is handed
    every row's forecast with each call, so sites of one network share it (and its forward pass)."""
    from cpo_agent.algorithms.checkpoints import ActorPolicy, ForecastActorPolicy
    from cpo_agent.algorithms.networks import ForecastPerChargerActor, PerChargerActor
    from cpo_agent.algorithms.policies import keeps_row_state, takes_forecasts
    from cpo_agent.algorithms.registry import load_policy

    layout = ObservationLayout(grid.n_buses, 4)
    with torch.random.fork_rng():  # a seeded init: ~3 % of unseeded ones put the two rows within 1e-4 of each other
        torch.manual_seed(0)
        actor = ForecastPerChargerActor(layout, (8,), 4, feature_count(layout))
    reading = ForecastActorPolicy("pi_td3", actor, {}, grid.s_base_kva)
    mpc = load_policy("mpc", feeder=grid, n_chargers=4, forecast="dso")
    plain = ActorPolicy("pi_td3", PerChargerActor(layout, (8,), 4), {})
    assert takes_forecasts(reading) and not keeps_row_state(reading)
    assert takes_forecasts(mpc) and keeps_row_state(mpc)
    assert not takes_forecasts(plain) and not keeps_row_state(plain)
    # two rows, one forecast each (the second missing): each row's input is its own
    obs = observation_now(grid, layout).repeat(2, 1)
    coming = flat(grid)
    coming.load_kw[4:, 3] += 80.0
    reading.take_forecasts([coming, None])
    both = reading.act(obs)
    reading.take_forecasts([None])
    alone = reading.act(obs[1:])
    # (float32 rounding may differ with the batch's size: a tolerance of float32's last places, not equality)
    assert torch.allclose(both[1:], alone, atol=1e-6) and (both[0] - both[1]).abs().max() > 1e-4


def test_an_implausible_forecast_gives_bounded_actions_and_a_wrong_file_is_refused(grid, tmp_path):
    """A forecast of 10^12 kW (finite, so the schema lets it through from the DSO feed's identity) saturates the
    actor's inputs, not its outputs: every action stays finite within [-1, 1] (the limits and the shield follow).
    A checkpoint whose forecast inputs are not this project's count is refused with the counts named."""
    from cpo_agent.algorithms import checkpoints
    from cpo_agent.algorithms.checkpoints import CheckpointError, ForecastActorPolicy
    from cpo_agent.algorithms.networks import ForecastPerChargerActor
    from cpo_agent.algorithms.pi_td3 import PITD3Config

    layout = ObservationLayout(grid.n_buses, 4)
    actor = ForecastPerChargerActor(layout, (8,), 4, feature_count(layout))
    reading = ForecastActorPolicy("pi_td3", actor, {}, grid.s_base_kva)
    wild = flat(grid)
    wild.load_kw[1:] = 1e12
    reading.take_forecasts([wild])
    actions = reading.act(observation_now(grid, layout))
    assert torch.isfinite(actions).all() and actions.abs().max() <= 1.0
    config = PITD3Config(architecture="per_charger", hidden=(8,), port_width=4)
    path = tmp_path / "wrong.pt"
    checkpoints.save(path, {"algo": "pi_td3", "config": asdict(config), "feeder": grid.name, "n_buses": grid.n_buses,
                            "n_chargers": 4, "forecast_features": 5, "actor": actor.state_dict()})  # fmt: skip
    with pytest.raises(CheckpointError, match=f"5 forecast inputs, but its 4 windows make {feature_count(layout)}"):
        checkpoints.load_actor_policy(path, name="pi_td3", feeder=grid, n_chargers=4)


def test_windows_reaching_further_keep_the_first_four_hours_and_add_two_hour_ones():
    assert windows_for(16) == WINDOWS and horizon_of(WINDOWS) == 16
    assert windows_for(48) == (*WINDOWS, (16, 24), (24, 32), (32, 40), (40, 48))
    assert windows_for(20) == (*WINDOWS, (16, 20))
    with pytest.raises(ValueError, match="at least 16"):
        windows_for(8)


def test_an_actor_reading_twelve_hours_sees_a_rise_at_lead_40_and_is_saved_with_its_windows(grid, tmp_path):
    """A checkpoint names its windows (`forecast_windows`); the loaded policy asks the feed for as many steps, a rise
    40 steps ahead shows in its window (40-48) alone, and a feed that publishes only 16 steps reads as if the
    16th held on (the short forecast's rule). A file without the key reads the four windows of 16 steps."""
    from cpo_agent.algorithms import checkpoints
    from cpo_agent.algorithms.networks import ForecastPerChargerActor
    from cpo_agent.algorithms.pi_td3 import PITD3Config

    layout, windows = ObservationLayout(grid.n_buses, 4), windows_for(48)
    forecast = flat(grid, rows=48)
    forecast.load_kw[40:, 5] += 50.0
    features = forecast_features(observation_now(grid, layout), [forecast], layout, grid.s_base_kva, windows)[0]
    per_bus = features[: len(windows) * layout.bus_block].reshape(len(windows), layout.bus_block).numpy()
    assert per_bus[-1, 4] == pytest.approx(-50.0 / grid.s_base_kva)
    assert np.delete(per_bus, -1, axis=0) == pytest.approx(0.0)
    config = PITD3Config(architecture="per_charger", hidden=(8,), port_width=4)
    count = feature_count(layout, windows)
    actor = ForecastPerChargerActor(layout, (8,), 4, count)
    payload = {"algo": "pi_td3", "config": asdict(config), "feeder": grid.name, "n_buses": grid.n_buses,
               "n_chargers": 4, "forecast_features": count, "actor": actor.state_dict()}  # fmt: skip
    checkpoints.save(tmp_path / "long.pt", {**payload, "forecast_windows": [list(w) for w in windows]})
    policy = checkpoints.load_actor_policy(tmp_path / "long.pt", name="pi_td3", feeder=grid, n_chargers=4)
    assert policy.forecast_horizon == 48
    short = flat(grid, rows=16)
    short.load_kw[15:, 5] += 50.0
    held = forecast_features(observation_now(grid, layout), [short], layout, grid.s_base_kva, windows)[0].numpy()
    assert held[len(windows) * layout.bus_block - layout.bus_block + 4] == pytest.approx(-50.0 / grid.s_base_kva)
    old_actor = ForecastPerChargerActor(layout, (8,), 4, feature_count(layout))
    checkpoints.save(tmp_path / "old.pt", {**payload, "forecast_features": feature_count(layout),
                                           "actor": old_actor.state_dict()})  # fmt: skip
    old = checkpoints.load_actor_policy(tmp_path / "old.pt", name="pi_td3", feeder=grid, n_chargers=4)
    assert old.forecast_horizon == 16


def test_totals_read_a_coming_trough_beyond_four_hours_as_the_feeders_total_and_travel_with_the_file(grid, tmp_path):
    """`Reading.reaching(16, 48)`: the per-bus windows stop at four hours; beyond, per two-hour window, the
    feeder's total injection change and the price change (two inputs a window). A load rise at two buses 30 steps
    ahead shows, summed, in window 24-32 alone; a checkpoint keeps the reading and the policy asks for 48 steps."""
    from cpo_agent.algorithms import checkpoints
    from cpo_agent.algorithms.forecast_input import Reading
    from cpo_agent.algorithms.networks import ForecastPerChargerActor
    from cpo_agent.algorithms.pi_td3 import PITD3Config

    layout, reading = ObservationLayout(grid.n_buses, 4), Reading.reaching(16, 48)
    assert reading.windows == WINDOWS and reading.totals == ((16, 24), (24, 32), (32, 40), (40, 48))
    assert Reading.reaching(24, 36).totals == ((24, 32), (32, 36)) and Reading.reaching(24, 20).totals == ()
    assert reading.horizon == 48 and reading.count(layout) == feature_count(layout) + 8
    forecast = flat(grid, rows=48)
    forecast.load_kw[30:32, 3] += 40.0  # two of the window's eight steps
    forecast.load_kw[30:32, 7] += 40.0
    features = reading.features(observation_now(grid, layout), [forecast], layout, grid.s_base_kva)[0].numpy()
    per_bus, totals = features[: feature_count(layout)], features[feature_count(layout) :].reshape(2, 4)
    assert per_bus == pytest.approx(0.0)
    assert totals[0] == pytest.approx([0.0, -80.0 / grid.s_base_kva * 2 / 8, 0.0, 0.0])  # the totals' injections
    assert totals[1] == pytest.approx(0.0)  # the prices did not move
    config = PITD3Config(architecture="per_charger", hidden=(8,), port_width=4)
    actor = ForecastPerChargerActor(layout, (8,), 4, reading.count(layout))
    payload = {"algo": "pi_td3", "config": asdict(config), "feeder": grid.name, "n_buses": grid.n_buses,
               "n_chargers": 4, "actor": actor.state_dict(), "forecast_features": reading.count(layout)}  # fmt: skip
    checkpoints.save(tmp_path / "totals.pt", {**payload, **reading.to_payload()})
    policy = checkpoints.load_actor_policy(tmp_path / "totals.pt", name="pi_td3", feeder=grid, n_chargers=4)
    assert policy.reading == reading and policy.forecast_horizon == 48
