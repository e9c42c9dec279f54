"""The departure floor (`cpo_agent.algorithms.departure_floor`): worked by hand, and on a day against
charge-as-fast-as-possible, which must end every EV where the floor behind doing nothing does."""

import json
from types import SimpleNamespace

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


class LineGrid:
    """A stand-in for the physics: each row one bus whose |V| drops ``drop_pu_per_kw`` per kW the ports draw."""

    weights = SimpleNamespace(v_min=0.95, v_max=1.05)

    def __init__(self, drop_pu_per_kw: list[float]) -> None:
        self.drop = torch.tensor(drop_pu_per_kw, dtype=torch.float64)[:, None]

    def apply_action(self, energy, action, exo):
        return action * EV.max_charge_kw, None

    def voltages(self, power_kw, exo):
        return SimpleNamespace(vm_pu=1.0 - self.drop * power_kw.sum(dim=1, keepdim=True))


def test_in_band_the_floor_holds_only_on_the_rows_whose_floored_setpoints_keep_the_band():
    own = [-1.0, -1.0, 0.9, -0.5, 0.2]
    policy = Fixed(own)
    policy.action = policy.action.repeat(2, 1)
    floored = DepartureFloor(policy, LAYOUT, EV, step_minutes=15, in_band=True)
    raised = [1.0, -3.5 / 5.5, 0.9, -0.5, 1.0]  # the floor of the case above
    total_kw = sum(raised) * EV.max_charge_kw  # what the floored setpoints draw (the own ones draw less)
    grid = LineGrid([0.04 / total_kw, 0.06 / total_kw])  # floored: 0.96 p.u. on row 0, 0.94 on row 1
    acted = floored.act_in_band(observation().repeat(2, 1), grid, None, None)
    assert acted[0].tolist() == pytest.approx(raised, abs=1e-12)
    assert acted[1].tolist() == pytest.approx(own, abs=1e-12)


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
    # In band, the floor gives way at the steps where its charging would leave the band: never more energy.
    in_band_args = ["--departure-floor", "all", "--departure-floor-in-band", "--scenarios", "2", "--seed", "903"]
    result = CliRunner().invoke(app, ["--policy", "no_charging", *in_band_args, "--json", str(out)])
    assert result.exit_code == 0, result.output
    in_band = json.loads(out.read_text())["policies"]["no_charging+floor"]["scenarios"]
    for floored, banded in zip(runs["no_charging+floor"]["scenarios"], in_band, strict=True):
        assert banded["energy_charged_mwh"] <= floored["energy_charged_mwh"] * (1 + 1e-12)
    refused = CliRunner().invoke(app, ["--policy", "no_charging", "--departure-floor", "some", "--scenarios", "1"])
    assert refused.exit_code == 2 and "all or feasible" in refused.output
