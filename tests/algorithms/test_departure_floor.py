"""The departure floor (`cpo_agent.algorithms.departure_floor`): worked by hand, and on a day against
charge-as-fast-as-possible, which must end every EV where the floor behind doing nothing does."""

import json

import pytest
import torch
from typer.testing import CliRunner

from cpo_agent.algorithms.departure_floor import DepartureFloor
from cpo_agent.algorithms.evaluate import app
from simulator.physics.fleet import EVParameters
from simulator.physics.layout import ObservationLayout

LAYOUT = ObservationLayout(n_buses=3, n_chargers=5)
EV = EVParameters()  # 70 kWh wanted of 70, 22 kW: 5.5 kWh a 15-minute step
# Per port: SoC, steps left (this one included); the floor is the least action. Port 0 needs 38.5 kWh with 7 steps:
# 6 later steps hold 33, so all of this one (with a step's margin 11 of 5.5: clipped); port 1 with 8 steps may
# give 3.5 kWh now (38.5 later); port 2 with 7 needs 2 of 5.5 now; port 3 is empty; port 4 needs 56 kWh with 3
# steps, which it cannot reach (full power all along, or, feasible only, left to the policy).
SOC = [0.45, 0.5, 0.5, 0.0, 0.2]
STEPS_LEFT = [7, 8, 7, 0, 3]

CASES = [
    # (feasible_only, margin_steps, expected floor per port)
    (False, 0.0, [1.0, -3.5 / 5.5, 2 / 5.5, -1.0, 1.0]),
    (True, 0.0, [1.0, -3.5 / 5.5, 2 / 5.5, -1.0, -1.0]),
    (False, 1.0, [1.0, 2 / 5.5, 1.0, -1.0, 1.0]),  # one step earlier: port 1 needs 2 now, port 2 7.5 (clipped)
]


class Fixed:
    name = "fixed"

    def __init__(self, action: list[float]) -> None:
        self.action = torch.tensor([action], dtype=torch.float64)

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        return self.action


def observation() -> torch.Tensor:
    obs = torch.zeros(1, LAYOUT.size, dtype=torch.float64)
    obs[0, LAYOUT.block("soc")] = torch.tensor(SOC, dtype=torch.float64)
    obs[0, LAYOUT.block("steps_left")] = torch.tensor(STEPS_LEFT, dtype=torch.float64) / 96.0
    return obs


@pytest.mark.parametrize(("feasible_only", "margin_steps", "expected"), CASES)
def test_the_floor_is_what_full_power_later_cannot_cover(feasible_only, margin_steps, expected):
    floor = DepartureFloor(Fixed([0.0] * 5), LAYOUT, EV, step_minutes=15, margin_steps=margin_steps,
                           feasible_only=feasible_only)  # fmt: skip
    assert floor.floor(observation())[0].tolist() == pytest.approx(expected, abs=1e-12)


def test_the_policys_actions_are_raised_to_the_floor_and_kept_above_it():
    policy = Fixed([-1.0, -1.0, 0.9, -0.5, 0.2])
    floored = DepartureFloor(policy, LAYOUT, EV, step_minutes=15)
    assert floored.act(observation())[0].tolist() == pytest.approx([1.0, -3.5 / 5.5, 0.9, -0.5, 1.0], abs=1e-12)
    assert floored.name == "fixed+floor"


def test_doing_nothing_behind_the_floor_ends_every_day_as_charging_at_once_does(tmp_path):
    # Every EV that can reach its target does (at the last moment), every other charges at full power all along:
    # the energies at departure, hence the satisfaction and the energy charged, are charge-as-fast-as-possible's.
    out = tmp_path / "eval.json"
    runs = {}
    for name, floor in (("cafap", []), ("no_charging", ["--departure-floor", "all"])):
        result = CliRunner().invoke(app, ["--policy", name, *floor, "--scenarios", "2", "--seed", "903",
                                          "--json", str(out)])  # fmt: skip
        assert result.exit_code == 0, result.output
        runs |= json.loads(out.read_text())["policies"]
    assert list(runs) == ["cafap", "no_charging+floor"]
    for asap, floored in zip(runs["cafap"]["scenarios"], runs["no_charging+floor"]["scenarios"], strict=True):
        assert floored["user_satisfaction_pct"] == pytest.approx(asap["user_satisfaction_pct"], abs=1e-9)
        assert floored["energy_charged_mwh"] == pytest.approx(asap["energy_charged_mwh"], rel=1e-9)
    refused = CliRunner().invoke(app, ["--policy", "no_charging", "--departure-floor", "some", "--scenarios", "1"])
    assert refused.exit_code == 2 and "all or feasible" in refused.output
