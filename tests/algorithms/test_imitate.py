"""The actor taught by the oracle: faithful demonstrations, a fit that learns them, a checkpoint every command reads."""

import csv

import numpy as np
import pytest
import torch

from cpo_agent.algorithms import imitate
from cpo_agent.algorithms.evaluation import evaluate_policy
from cpo_agent.algorithms.imitate import (
    ImitateArgs,
    VoltageTerm,
    demonstration,
    fit,
    masked_mse,
    voltage_jacobians,
)
from cpo_agent.algorithms.mpc import perfect_schedule
from cpo_agent.algorithms.networks import build_networks
from cpo_agent.algorithms.oracle import OracleConfig, solve_scenario
from cpo_agent.algorithms.policies import takes_forecasts
from cpo_agent.algorithms.registry import load_policy
from simulator.physics import scenario
from simulator.physics.layout import ObservationLayout

CHARGERS, STEPS = 8, 48


@pytest.fixture(scope="module")
def day(grid):
    return scenario.generate(grid, seed=77, n_chargers=CHARGERS, n_steps=STEPS, load_multiplier=1.2)


@pytest.fixture(scope="module")
def demo(day):
    return demonstration("34bus", day)


def test_a_demonstration_is_the_oracles_schedule_replayed(grid, day, demo):
    observations, actions, reward = demo
    layout = ObservationLayout(grid.n_buses, CHARGERS)
    assert observations.shape == (STEPS, layout.size) and actions.shape == (STEPS, CHARGERS)
    assert np.abs(actions).max() <= 1.0
    oracle = solve_scenario(grid, day, OracleConfig(objective="reward"), initial_kw=perfect_schedule(grid, day))
    # The replay steps the same simulator with the same actions: the same reward, to float64 rounding over T steps.
    assert reward == pytest.approx(oracle.simulated_reward, rel=1e-9, abs=1e-9)
    empty = observations[:, layout.block("steps_left")] <= 0
    assert np.all(actions[empty] == 0)  # the oracle never powers an empty port


def test_the_loss_counts_only_ports_with_an_ev(grid, demo):
    observations, actions, _ = demo
    layout = ObservationLayout(grid.n_buses, CHARGERS)
    actor, _ = build_networks("per_charger", layout, (16,), 8)
    obs, target = torch.as_tensor(observations), torch.as_tensor(actions)
    empty = obs[:, layout.block("steps_left")] <= 0
    assert empty.any() and (~empty).any()
    changed = target.clone()
    changed[empty] = torch.rand(int(empty.sum()))  # anything at an empty port
    with torch.no_grad():
        anything, teacher = (float(masked_mse(actor, layout, obs, t)) for t in (changed, target))
    assert anything == pytest.approx(teacher)


def test_fitting_beats_the_best_constant_action(grid, demo):
    observations, actions, _ = demo
    layout = ObservationLayout(grid.n_buses, CHARGERS)
    torch.manual_seed(0)
    actor, _ = build_networks("per_charger", layout, (64, 64), 16)
    _, epoch = fit(actor, layout, observations, actions, batch_size=8, learning_rate=3e-3,
                   generator=torch.Generator().manual_seed(0))  # fmt: skip
    for _ in range(60):
        epoch()
    obs, target = torch.as_tensor(observations), torch.as_tensor(actions)
    present = (obs[:, layout.block("steps_left")] > 0).numpy()
    constant = float(np.mean((actions[present] - actions[present].mean()) ** 2))  # the best constant's error
    with torch.no_grad():
        fitted = float(masked_mse(actor, layout, obs, target))
    assert fitted < 0.5 * constant


def test_a_run_writes_a_pi_td3_checkpoint_and_reuses_its_solves(tmp_path, grid, monkeypatch):
    args = ImitateArgs(out=tmp_path / "run", chargers=CHARGERS, n_steps=STEPS, demos=2, epochs=2,
                       validation_scenarios=2, demo_cache=tmp_path / "demos", hidden=(16,), port_width=8)  # fmt: skip
    best = imitate.run(args)
    with (args.out / "evaluations.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    assert len(list((tmp_path / "demos").glob("*.npz"))) == 2
    policy = load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=best)
    assert takes_forecasts(policy)  # the default actor reads the DSO's forecast: the evaluation hands it over
    assert policy.metadata["trained_by"] == "imitate" and "imitate" in policy.metadata["command"]
    chosen = max(rows, key=lambda r: float(r["mean_reward_shield"]))  # selected through the shield, as it runs
    assert policy.metadata["validation"]["mean_reward_shield"] == pytest.approx(float(chosen["mean_reward_shield"]))
    days = scenario.generate_many(grid, count=2, seed=5, n_chargers=CHARGERS, n_steps=STEPS)
    assert len(evaluate_policy(policy, grid, days).scenarios) == 2

    def no_solve(*_args, **_kwargs):
        raise AssertionError("a cached scenario was solved again")

    monkeypatch.setattr(imitate, "demonstration", no_solve)
    again = imitate.run(ImitateArgs(**{**args.__dict__, "out": tmp_path / "again"}))
    reloaded = load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=again)
    assert reloaded.metadata["validation"] == policy.metadata["validation"]  # same seed, same demos: same run


def test_without_the_forecast_the_actor_reads_eq_14_alone(tmp_path, grid):
    args = ImitateArgs(out=tmp_path / "plain", chargers=CHARGERS, n_steps=STEPS, demos=1, epochs=1, forecast=False,
                       validation_scenarios=1, demo_cache=tmp_path / "demos", hidden=(16,), port_width=8)  # fmt: skip
    policy = load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=imitate.run(args))
    assert not takes_forecasts(policy) and policy.metadata["forecast_features"] == 0


def test_the_voltage_term_is_the_power_flows_change_of_an_action_error(grid, day, demo):
    """The action of the port at the weakest bus off by 0.1 at the busiest step: the term's ΔV is what the power
    flow gives for that extra power at the port's bus (central difference, to the second-order remainder of a
    2.2 kW change)."""
    from simulator.physics import power_flow

    _, actions, _ = demo
    jacobians = voltage_jacobians(grid, day, actions)
    t = int(np.argmax(np.abs(actions).sum(axis=1)))
    port = int(np.argmax(np.abs(jacobians[t][:, day.charger_bus]).sum(axis=0)))  # the port at the weakest bus
    dense = day.dense_sessions()
    power = np.where(actions >= 0, actions * dense["max_charge_kw"], actions * dense["max_discharge_kw"])
    bus_kw = day.load_kw[t] - day.pv_kw[t]
    np.add.at(bus_kw, day.charger_bus, power[t])
    delta_kw = 0.1 * day.ev.max_charge_kw
    change = np.zeros(grid.n_buses)
    change[day.charger_bus[port]] = delta_kw
    moved = [power_flow.solve(grid, (bus_kw + sign * change)[None], day.load_kvar[t][None]).vm_pu.numpy()[0]
             for sign in (1, -1)]  # fmt: skip
    expected = (moved[0] - moved[1]) / 2
    predicted = jacobians[t] @ change
    assert np.abs(expected).max() > 1e-5  # the change is felt
    np.testing.assert_allclose(predicted, expected, atol=1e-3 * np.abs(expected).max())


def test_fitting_with_the_voltage_term_lowers_the_voltage_the_error_moves(grid, day, demo):
    observations, actions, _ = demo
    layout = ObservationLayout(grid.n_buses, CHARGERS)
    port_kw = np.zeros((CHARGERS, grid.n_buses), dtype=np.float32)
    port_kw[np.arange(CHARGERS), day.charger_bus] = day.ev.max_charge_kw
    term = VoltageTerm(torch.as_tensor(voltage_jacobians(grid, day, actions)), torch.as_tensor(port_kw), 1e4)
    obs, target = torch.as_tensor(observations), torch.as_tensor(actions)
    present = (obs[:, layout.block("steps_left")] > 0).to(obs.dtype)

    def moved_pu(actor):
        with torch.no_grad():
            error_kw = ((actor(obs) - target) * present) @ term.port_kw
            return float((torch.einsum("bij,bj->bi", term.jacobians, error_kw) ** 2).sum(dim=1).mean())

    torch.manual_seed(0)
    actor, _ = build_networks("per_charger", layout, (64, 64), 16)
    before = moved_pu(actor)
    _, epoch = fit(actor, layout, observations, actions, batch_size=8, learning_rate=3e-3, epochs=20, voltage=term,
                   generator=torch.Generator().manual_seed(0))  # fmt: skip
    for _ in range(20):
        epoch()
    assert moved_pu(actor) < 0.5 * before


def test_dagger_labels_the_students_own_states_with_the_mpcs_actions(tmp_path, grid, monkeypatch):
    """The student steers, the perfect MPC only labels: the relabelled states are the student's (not the oracle's),
    the first label is the MPC's decision at the day's first state, and the relabelled day joins the oracle's
    demonstrations, cached once per student file."""
    from cpo_agent.algorithms.mpc import PerfectMPCPolicy

    args = ImitateArgs(out=tmp_path / "student", chargers=CHARGERS, n_steps=STEPS, demos=1, epochs=1, seed=3,
                       validation_scenarios=1, demo_cache=tmp_path / "demos", hidden=(16,), port_width=8)  # fmt: skip
    student = imitate.run(args)
    pooled = ImitateArgs(**{**args.__dict__, "out": tmp_path / "dagger", "dagger_from": student})
    observations, actions, _ = imitate.demonstrations(pooled, grid)
    assert observations.shape[0] == actions.shape[0] == 2 * STEPS
    oracle_states, student_states, labels = observations[:STEPS], observations[STEPS:], actions[STEPS:]
    size = ObservationLayout(grid.n_buses, CHARGERS).size
    np.testing.assert_allclose(student_states[0], oracle_states[0], atol=1e-6)  # one day, one start (float32)
    assert not np.allclose(student_states[:, :size], oracle_states[:, :size])  # then the student's own way
    teacher = PerfectMPCPolicy(grid, CHARGERS)
    teacher.plan([imitate._scenarios(args, grid)[0]])
    first = teacher.act(torch.as_tensor(student_states[:1, :size], dtype=torch.float64))
    np.testing.assert_allclose(labels[0], first[0].numpy(), atol=1e-6)

    def no_relabel(*_args, **_kwargs):
        raise AssertionError("a cached day was relabelled again")

    monkeypatch.setattr(imitate, "relabelled_day", no_relabel)
    assert len(imitate.demonstrations(pooled, grid)[0]) == 2 * STEPS
