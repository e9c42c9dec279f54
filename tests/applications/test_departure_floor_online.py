"""The agent's in-band departure floor (`cpo_agent.service.decision.floored_in_band`): which decisions get it, and
that a floored decision is the evaluation's (`DepartureFloor.act_in_band`, then the shield) on a real day."""

from types import SimpleNamespace

import pytest
import torch

from cpo_agent.algorithms.departure_floor import VALIDATED_MARGIN_STEPS, DepartureFloor, act_on
from cpo_agent.algorithms.registry import load_policy
from cpo_agent.algorithms.shield import VoltageShield
from cpo_agent.service.decision import Observed, power_kw
from cpo_agent.service.main import floor_margin_steps
from simulator.physics.env import ChargingEnv
from simulator.physics.layout import ObservationLayout
from simulator.physics.scenario_source import ScenarioSource

SHIPPED = SimpleNamespace(name="pi_td3")


def settings(**changed):
    return SimpleNamespace(**{"departure_floor": True, "shield": True, "departure_floor_margin_steps": None,
                              "checkpoint": None} | changed)  # fmt: skip


@pytest.mark.parametrize(
    ("changed", "policy", "feeder", "expected"),
    [
        ({}, SHIPPED, "34bus", VALIDATED_MARGIN_STEPS["34bus"]),
        ({}, SHIPPED, "123bus", VALIDATED_MARGIN_STEPS["123bus"]),
        ({}, SHIPPED, "simbench-1-LV-semiurb4--0-sw", None),  # no margin validated for it
        ({"checkpoint": "runs/x/best.pt"}, SHIPPED, "34bus", None),  # another file: not what validation chose for
        ({}, SimpleNamespace(name="mpc"), "34bus", None),
        ({"departure_floor_margin_steps": 3.0}, SimpleNamespace(name="mpc"), "34bus", 3.0),
        ({"departure_floor": False}, SHIPPED, "34bus", None),
        ({"shield": False}, SHIPPED, "34bus", None),  # the floor's band test is the shield's
    ],
)
def test_which_decisions_are_floored(changed, policy, feeder, expected):
    assert floor_margin_steps(settings(**changed), policy, feeder) == expected


def test_the_agents_floored_decisions_are_the_evaluations_on_a_day():
    source = ScenarioSource("34bus", chargers=150, seed=1, steps=96, scenario_index=1)  # the demo's day
    day, margin = source.day(0), VALIDATED_MARGIN_STEPS["34bus"]
    policy = load_policy("pi_td3", feeder=source.feeder, n_chargers=150)
    floored = DepartureFloor(policy, ObservationLayout(source.feeder.n_buses, 150), day.ev, in_band=True,
                             step_minutes=day.step_minutes, margin_steps=margin)  # fmt: skip
    env = ChargingEnv(source.feeder, n_chargers=150)
    observation, done, held = env.reset([day]), False, 0
    offline, online = VoltageShield(env.physics), VoltageShield(env.physics)  # no forecast: steps alone, both
    while not done:
        action = act_on(floored, observation, env.physics, env.energy, env.exo_now)
        power, _ = env.physics.apply_action(env.energy, action.clamp(-1.0, 1.0), env.exo_now)
        expected = offline.project(env.energy, power, env.exo_now)
        own = policy.act(observation)
        decided, _ = power_kw(Observed(env.energy, env.exo_now, observation), own, physics=env.physics, shield=online,
                              floor_margin_steps=margin)  # fmt: skip
        assert decided.tolist() == expected[0].tolist()  # the same operations on the same inputs
        held += int(not torch.equal(action, own))
        result = env.step_setpoints(expected.to(torch.float64))
        observation, done = result.observation, result.done
    assert held > 0 and online.stats.steps == offline.stats.steps == 96
    assert online.stats.activations == offline.stats.activations
