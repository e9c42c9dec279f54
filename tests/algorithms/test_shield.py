"""The voltage shield (`cpo_agent.algorithms.shield`) against the exact power flow: on random operating points of both
feeders it never increases a step's violation, keeps every setpoint within its limits, moves only ports with an
EV, and changes nothing where every bus is in the band."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cpo_agent.algorithms.shield import VoltageShield, violation_pu
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv

CASES = {"34bus": (150, 1.0), "123bus": (120, 1.0)}
"""Chargers and load (times the feeder's default: 1.0 on 34 buses, the stressed 2.8 on 123) of each case."""


@pytest.fixture(scope="module", params=sorted(CASES))
def world(request):
    feeder = feeders.load(request.param)
    chargers, load = CASES[request.param]
    day = scenario.generate(feeder, seed=5, n_chargers=chargers, n_steps=96,
                            load_multiplier=scenario.default_load_multiplier(request.param) * load)  # fmt: skip
    env = ChargingEnv(feeder, n_chargers=chargers)
    env.reset([day])
    states = []
    for _ in range(96):  # the day's states under full charging: many steps out of the band
        states.append((env.energy.clone(), env.exo_now))
        env.step_setpoints(torch.full_like(env.energy, 1e9))
    return env.physics, states, request.param


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(step=st.integers(0, 95), scale=st.floats(-1.0, 1.0), seed=st.integers(0, 2**16))
def test_the_shield_never_makes_a_step_worse_and_respects_every_limit(world, step, scale, seed):
    physics, states, _ = world
    energy, exo = states[step]
    rng = np.random.default_rng(seed)
    command = torch.as_tensor(scale * 1e3 * rng.random(energy.shape), dtype=torch.float64)
    proposed, _ = physics.apply_setpoints(energy, command, exo)
    shielded = VoltageShield(physics).project(energy, proposed, exo)
    before = violation_pu(physics.voltages(proposed, exo).vm_pu.numpy())
    after = violation_pu(physics.voltages(shielded, exo).vm_pu.numpy())
    assert after[0] <= before[0] + 1e-12
    clipped, _ = physics.apply_setpoints(energy, shielded, exo)
    np.testing.assert_allclose(clipped.numpy(), shielded.numpy(), atol=1e-9)  # within every limit already
    empty = exo.present.numpy() == 0
    assert np.all(shielded.numpy()[empty] == 0)
    if before[0] == 0:
        assert torch.equal(shielded, proposed)  # in the band: untouched


def test_the_shield_removes_full_charging_violation_as_far_as_the_chargers_can(world):
    """On 34 buses the EVs make the violation, and the shield removes most of it; on the stressed 123-bus feeder
    the base load makes most of it, and the chargers can take away only part (they may discharge, not shed load)."""
    physics, states, feeder = world
    shield = VoltageShield(physics)
    before = after = 0.0
    for energy, exo in states:
        proposed, _ = physics.apply_setpoints(energy, torch.full_like(energy, 1e9), exo)
        shielded = shield.project(energy, proposed, exo)
        before += float(violation_pu(physics.voltages(proposed, exo).vm_pu.numpy())[0])
        after += float(violation_pu(physics.voltages(shielded, exo).vm_pu.numpy())[0])
    assert before > 0 and shield.stats.activations > 0
    assert after < (0.5 if feeder == "34bus" else 0.99) * before
    assert shield.stats.removed_violation_pu == pytest.approx(before - after, rel=1e-6)


def test_the_evaluation_names_shielded_rows_and_refuses_to_shield_a_planner(tmp_path):
    import json

    from typer.testing import CliRunner

    from cpo_agent.algorithms.evaluate import app

    out = tmp_path / "eval.json"
    result = CliRunner().invoke(app, ["--policy", "cafap", "--policy", "no_charging+shield", "--shield",
                                      "--scenarios", "1", "--seed", "901", "--json", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    policies = json.loads(out.read_text())["policies"]
    assert list(policies) == ["cafap", "cafap+shield", "no_charging+shield"]
    assert set(policies["cafap+shield"]["shield"]) == {"activations", "steps", "removed_violation_pu", "moved_kw"}
    assert "| cafap+shield |" in result.output
    refused = CliRunner().invoke(app, ["--policy", "oracle+shield", "--scenarios", "1"])
    assert refused.exit_code == 2 and "step-by-step" in refused.output


def test_planners_are_told_apart_by_their_protocol_not_by_an_attribute_probe():
    from cpo_agent.algorithms.policies import PlanningPolicy, is_planner
    from cpo_agent.algorithms.registry import load_policy

    feeder = feeders.load("34bus")
    kinds = {name: is_planner(load_policy(name, feeder=feeder, n_chargers=150, **extra))
             for name, extra in (("oracle", {}), ("mpc", {}), ("cafap", {}), ("pi_td3", {}))}  # fmt: skip
    assert kinds == {"oracle": True, "mpc": False, "cafap": False, "pi_td3": False}
    perfect = load_policy("mpc", feeder=feeder, n_chargers=150, forecast="perfect")
    assert isinstance(perfect, PlanningPolicy)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(step=st.integers(30, 95), share=st.floats(0.1, 0.9))
def test_under_a_dsos_site_limit_the_shield_keeps_the_limit_and_does_no_worse_than_the_uniform_cut(world, step, share):
    """The site's total within the DSO's limit (its LP row, and the cut that guarantees it), and the band kept at
    least as well as by the least-squares cut alone: the LP moves power between buses within the limit."""
    from cpo_agent.algorithms.site_limit import SiteLimit, cap_site_kw

    physics, states, _ = world
    energy, exo = states[step]
    proposed, _ = physics.apply_setpoints(energy, torch.full_like(energy, 1e9), exo)
    limit = SiteLimit(share * float(proposed.sum()), 0.0)
    shielded = VoltageShield(physics).project(energy, proposed, exo, site_limits=[limit])
    uniform = torch.as_tensor(cap_site_kw(proposed[0].numpy(), limit))[None, :]
    assert float(shielded.sum()) <= limit.import_kw + 1e-6 and float(shielded.sum()) >= -1e-6
    after = violation_pu(physics.voltages(shielded, exo).vm_pu.numpy())[0]
    cut = violation_pu(physics.voltages(uniform, exo).vm_pu.numpy())[0]
    assert after <= cut + 1e-12
    clipped, _ = physics.apply_setpoints(energy, shielded, exo)
    np.testing.assert_allclose(clipped.numpy(), shielded.numpy(), atol=1e-9)


def test_within_a_dsos_limit_the_lp_beats_the_uniform_cut_on_some_steps(world):
    """Full charging cut to 60 % by the DSO, every step of the day with EVs: the shield's LP (the limit as a row)
    removes violation the least-squares cut alone leaves (`pytest -s` prints how often and how much)."""
    from cpo_agent.algorithms.site_limit import SiteLimit, cap_site_kw

    physics, states, feeder = world
    better, removed, steps = 0, 0.0, 0
    for energy, exo in states:
        proposed, _ = physics.apply_setpoints(energy, torch.full_like(energy, 1e9), exo)
        if float(proposed.sum()) <= 1.0:
            continue
        limit = SiteLimit(0.6 * float(proposed.sum()), 0.0)
        shielded = VoltageShield(physics).project(energy, proposed, exo, site_limits=[limit])
        uniform = torch.as_tensor(cap_site_kw(proposed[0].numpy(), limit))[None, :]
        gain = (violation_pu(physics.voltages(uniform, exo).vm_pu.numpy())
                - violation_pu(physics.voltages(shielded, exo).vm_pu.numpy()))[0]  # fmt: skip
        steps, better, removed = steps + 1, better + int(gain > 1e-9), removed + float(gain)
        assert gain >= -1e-12 and float(shielded.sum()) <= limit.import_kw + 1e-6
    print(f"\n{feeder}: the LP beat the uniform cut on {better} of {steps} steps, {removed:.3f} p.u. more removed")
    assert better >= 1
