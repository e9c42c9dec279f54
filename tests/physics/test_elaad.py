"""The paper's scenario data (`simulator.physics.elaad`): EV2Gym's spawner on ElaadNL statistics and the Dutch
day-ahead prices, read from the ``ev2gym`` wheel."""

import itertools

import numpy as np
import pandas as pd
import pytest

from simulator.physics import elaad, feeders, scenario
from simulator.physics.fleet import EVParameters

START = pd.Timestamp("2020-08-03 00:00", tz="UTC")  # a Monday


def sessions(location="public", *, seed=0, n_chargers=400, start=START, n_steps=96):
    return elaad.elaadnl_sessions(
        np.random.default_rng(seed),
        n_chargers=n_chargers,
        n_steps=n_steps,
        start=start,
        step_minutes=15,
        ev=EVParameters(),
        location=location,
    )


def test_arrivals_follow_the_elaadnl_rate_of_each_quarter_hour():
    """Per free port and quarter hour, P(arrival) = τ · 0.25 · 5 / 100 (EV2Gym's rule and its grid configuration's
    spawn multiplier); counted over many ports."""
    drawn = sessions(n_chargers=20_000)
    rates = elaad._statistics()["weekday"]["public"].to_numpy()
    counts = np.bincount([s.arrival_step for s in drawn], minlength=96)
    # the small hours, before many ports are taken: arrivals ≈ free ports × probability
    expected = 20_000 * rates[8:24] * 0.25 * elaad.SPAWN_MULTIPLIER / 100
    assert counts[8:24].sum() == pytest.approx(expected.sum(), rel=0.1)
    assert counts[2:8].sum() > 0
    assert counts[:2].sum() == 0  # none before step 2


def test_every_session_is_a_valid_stay_with_a_plausible_battery():
    ev = EVParameters()
    drawn = sessions()
    assert drawn
    for s in drawn:
        assert 2 <= s.arrival_step < s.departure_step
        assert s.departure_step - s.arrival_step >= elaad.MIN_STAY_MINUTES // 15
        assert s.departure_step + 4 < 96  # EV2Gym leaves the ports empty at the end
        assert 0 < s.arrival_energy_kwh <= ev.capacity_kwh
    by_port: dict[int, list] = {}
    for s in drawn:
        by_port.setdefault(s.charger, []).append(s)
    for stays in by_port.values():  # one EV at a time, the port free two steps between
        for before, after in itertools.pairwise(stays):
            assert after.arrival_step >= before.departure_step + 2


def test_workplace_charging_has_no_weekend_and_no_night_arrivals():
    saturday = pd.Timestamp("2020-08-08 00:00", tz="UTC")
    assert sessions("workplace", start=saturday) == []
    for s in sessions("workplace"):
        hour = (START + pd.Timedelta(minutes=15 * s.arrival_step)).hour
        assert 6 <= hour <= 18
    with pytest.raises(ValueError, match="location"):
        sessions("garage")


def test_the_dutch_day_ahead_price_is_each_hours_repeated_over_its_quarters():
    prices = elaad.nl_day_ahead_prices(pd.Timestamp("2015-01-01 00:00", tz="UTC"), n_steps=8, step_minutes=15)
    # the first two hours of the series, as the CSV states them (34.94 and 32.19 EUR/MWh)
    np.testing.assert_allclose(prices, [34.94] * 4 + [32.19] * 4)
    same_day_2022 = elaad.nl_day_ahead_prices(
        pd.Timestamp("2020-01-01 00:00", tz="UTC"), n_steps=4, step_minutes=15, year=2022
    )
    np.testing.assert_array_equal(
        same_day_2022, elaad.nl_day_ahead_prices(pd.Timestamp("2022-01-01", tz="UTC"), n_steps=4, step_minutes=15)
    )
    with pytest.raises(ValueError, match="no Dutch day-ahead price"):
        elaad.nl_day_ahead_prices(pd.Timestamp("2030-01-01", tz="UTC"), n_steps=4, step_minutes=15)


def test_generate_offers_the_papers_data_beside_the_defaults():
    feeder = feeders.load("34bus")
    default = scenario.generate(feeder, seed=11, n_chargers=60)
    paper = scenario.generate(feeder, seed=11, n_chargers=60, arrivals="elaadnl", prices="nl-day-ahead")
    again = scenario.generate(feeder, seed=11, n_chargers=60, arrivals="elaadnl", prices="nl-day-ahead")
    assert paper.start == default.start  # the same day of grid data
    np.testing.assert_array_equal(paper.load_kw, default.load_kw)
    assert not np.array_equal(paper.price_charge_eur_mwh, default.price_charge_eur_mwh)
    np.testing.assert_array_equal(paper.session_arrival, again.session_arrival)  # reproducible
    mixed = scenario.generate(feeder, seed=11, n_chargers=60, arrivals="elaadnl", fleet="mixed")
    assert mixed.session_capacity_kwh is not None and np.isfinite(mixed.session_capacity_kwh).all()
    with pytest.raises(scenario.ScenarioError, match="arrivals"):
        scenario.generate(feeder, seed=1, n_chargers=10, arrivals="poisson")
    with pytest.raises(scenario.ScenarioError, match="prices"):
        scenario.generate(feeder, seed=1, n_chargers=10, prices="spot")
