"""The stress scan against the simulator: what No Charging, CAFAP and all-discharging do to the voltages."""

import numpy as np
import pytest

from cpo_agent.reports.stress import stress_level
from simulator.physics import feeders, scenario


@pytest.mark.slow
def test_the_fleet_brackets_the_voltages_between_all_discharging_and_cafap():
    level = stress_level(feeders.load("34bus"), load_multiplier=1.0, scenarios=4, seed=3, n_chargers=150)
    base, cafap, discharge = (level["policies"][name] for name in ("no_charging", "cafap", "discharge_all"))
    for key in ("voltage_violation_pu", "lowest_voltage_pu"):
        low, mid, high = (np.array(p["per_scenario"][key]) for p in (cafap, base, discharge))
        assert np.all(low <= mid + 1e-12) and np.all(mid <= high + 1e-12), key
    assert level["ev_range"]["lowest_voltage_pu_mean"] > 0
    assert level["cafap_worse_than_no_charging"] == pytest.approx(
        (cafap["violation_pu_mean"] - base["violation_pu_mean"]) / base["violation_pu_mean"]
    )
    assert level["stressed"] == (base["out_of_band_share"] >= 0.8 and level["cafap_worse_than_no_charging"] >= 0.1)


@pytest.mark.slow
def test_the_123bus_default_load_stresses_the_feeder_as_the_issue_asks():
    """No Charging out of the band in >= 80 % of 50 scenarios, CAFAP >= 10 % worse in p.u. (issue 13, item 3)."""
    multiplier = scenario.default_load_multiplier("123bus")
    level = stress_level(feeders.load("123bus"), load_multiplier=multiplier, scenarios=50, seed=1, n_chargers=500)
    assert level["policies"]["no_charging"]["out_of_band_share"] >= 0.8
    assert level["cafap_worse_than_no_charging"] >= 0.1
    assert level["stressed"]
    assert scenario.generate(feeders.load("123bus"), n_chargers=500, seed=5).load_multiplier == multiplier
    assert scenario.generate(feeders.load("34bus"), n_chargers=150, seed=5).load_multiplier == 1.0
