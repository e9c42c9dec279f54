"""TD3 and PI-TD3: updates, the physics-informed actor objective, checkpoints, determinism, and one test per
defect of the paper's public code (../shared/reference-notes.md)."""

import copy
import csv
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cpo_agent.algorithms import checkpoints, train
from cpo_agent.algorithms.checkpoints import ActorPolicy, MeanActor
from cpo_agent.algorithms.pi_td3 import PITD3, PITD3Config
from cpo_agent.algorithms.registry import PolicyError, load_policy
from cpo_agent.algorithms.replay import EpisodeReplay
from cpo_agent.algorithms.td3 import TD3, TD3Config
from simulator.physics import feeders, power_flow, scenario
from simulator.physics.dynamics import ChargingPhysics
from simulator.physics.env import ChargingEnv
from simulator.physics.layout import ObservationLayout
from tests.algorithms import rounding

CHARGERS, STEPS = 30, 48


@pytest.fixture(scope="module")
def world():
    feeder = feeders.load("34bus")
    scenarios = scenario.generate_many(
        feeder, count=4, seed=11, n_chargers=CHARGERS, n_steps=STEPS, load_multiplier=1.2
    )
    first = scenarios[0]
    physics = ChargingPhysics(feeder, first.charger_bus, ev=first.ev, step_minutes=15, dtype=torch.float32)
    env = ChargingEnv(feeder, n_chargers=CHARGERS)
    generator = torch.Generator().manual_seed(0)
    observation = env.reset(scenarios)
    energies, actions, rewards, logged = [], [], [], []
    for _ in range(STEPS):
        energies.append(env.energy.to(torch.float32))
        action = torch.rand(4, CHARGERS, generator=generator, dtype=torch.float64) * 2 - 1
        result = env.step(action)
        actions.append(action.to(torch.float32))
        rewards.append(result.reward.to(torch.float32))
        logged.append(result)
        observation = result.observation
    replay = EpisodeReplay(8, STEPS, CHARGERS, feeder.n_buses)
    replay.add_episodes(env.exogenous, torch.stack(energies, 1), torch.stack(actions, 1), torch.stack(rewards, 1))
    del observation
    return {"feeder": feeder, "physics": physics, "replay": replay, "logged": logged, "env": env}


def parameters(module):
    return [p.detach().clone() for p in module.parameters()]


def changed(before, module):
    return any(not torch.equal(b, p) for b, p in zip(before, module.parameters(), strict=True))


@pytest.mark.parametrize("algo", ["td3", "pi_td3"])
def test_critic_and_actor_parameters_change_after_their_updates(world, algo):
    generator = torch.Generator().manual_seed(1)
    if algo == "td3":
        agent = TD3(world["physics"], TD3Config(policy_delay=1), generator)
    else:
        agent = PITD3(world["physics"], PITD3Config(policy_delay=1, horizon=5), generator)
    actor, critic = parameters(agent.actor), parameters(agent.critic)
    agent.update(world["replay"])
    assert changed(critic, agent.critic) and changed(actor, agent.actor)


def test_optimizers_own_the_right_parameters(world):
    """Defect 1: the paper code's critic optimizer was built over the actor's parameters."""
    for agent in (
        TD3(world["physics"], TD3Config(), torch.Generator()),
        PITD3(world["physics"], PITD3Config(), torch.Generator()),
    ):
        for optimizer, module in ((agent.critic_optimizer, agent.critic), (agent.actor_optimizer, agent.actor)):
            owned = {id(p) for group in optimizer.param_groups for p in group["params"]}
            assert owned == {id(p) for p in module.parameters()}


def test_observation_layout_reads_each_block_at_its_offset(world):
    """Defect 2: the paper code read bus powers from the state at the wrong offset."""
    env, physics = world["env"], world["physics"]
    exo = env.exogenous.at(10)
    energy = torch.rand(4, CHARGERS, dtype=torch.float64) * 70
    obs = env.physics.observe(energy, exo)
    layout = physics.layout
    n = world["feeder"].n_buses - 1
    torch.testing.assert_close(obs[:, 2], exo.price_charge * 10)
    torch.testing.assert_close(obs[:, 3 : 3 + n], -exo.net_load_kw[:, 1:] / 1000)
    torch.testing.assert_close(obs[:, 3 + n : 3 + 2 * n], -exo.load_kvar[:, 1:] / 1000)
    torch.testing.assert_close(obs[:, 3 + 2 * n : 3 + 2 * n + CHARGERS], energy / 70)
    torch.testing.assert_close(obs[:, 3 + 2 * n + CHARGERS : 3 + 2 * n + 2 * CHARGERS], exo.steps_left / 96)
    # The layout's named blocks are the same offsets, counted here by hand from eq. (14).
    assert (layout.block("p"), layout.block("q")) == (slice(3, 3 + n), slice(3 + n, 3 + 2 * n))
    assert layout.block("soc") == slice(3 + 2 * n, 3 + 2 * n + CHARGERS)
    assert layout.block("bus") == slice(3 + 2 * n + 2 * CHARGERS, 3 + 2 * n + 3 * CHARGERS)
    assert obs.shape[1] == physics.observation_size == layout.size == 3 + 2 * n + 3 * CHARGERS


def test_k_step_model_rollout_under_logged_actions_reproduces_the_logged_trajectory(world):
    """Defect 3: the paper code lagged the exogenous inputs one step behind the predicted energy."""
    physics, replay, logged = world["physics"], world["replay"], world["logged"]
    horizon = 12
    generator = torch.Generator().manual_seed(4)
    window = replay.sample(16, horizon, generator)
    energy = window.energy[:, 0]
    for j in range(horizon):
        exo = window.exogenous[j]
        power, after = physics.apply_action(energy, window.action[:, j], exo)
        vm = physics.voltages(power, exo, pf_iterations=40).vm_pu
        reward = physics.reward(power, after, vm, exo).total
        torch.testing.assert_close(reward, window.reward[:, j], rtol=1e-4, atol=0.5)
        energy = physics.next_energy(after, window.exogenous[j + 1])
        torch.testing.assert_close(energy, window.energy[:, j + 1], rtol=1e-5, atol=1e-4)
    assert len(logged) == STEPS


def test_horizon_one_runs_and_zero_is_refused(world):
    """Defect 4: K = 1 could not run in the paper code."""
    agent = PITD3(world["physics"], PITD3Config(horizon=1, policy_delay=1), torch.Generator().manual_seed(2))
    before = parameters(agent.actor)
    agent.update(world["replay"])
    assert changed(before, agent.actor)
    with pytest.raises(ValueError, match="horizon"):
        PITD3(world["physics"], PITD3Config(horizon=0), torch.Generator())


def test_arrival_energy_is_drawn_in_kwh_not_uniform():
    """Defect 5: arrival energy compared kWh with a fraction and came out uniform 1-70 kWh, floored at 15."""
    sc = scenario.generate("34bus", n_chargers=150, seed=3)
    energy = sc.session_energy_kwh
    assert 28 < energy.mean() < 42
    assert np.mean(energy < 15) > 0.01, "arrivals below the V2G floor must exist"
    assert np.mean((energy > 10) & (energy < 60)) > 0.9, "a uniform 1-70 kWh draw would put ~30% outside"


def test_voltage_term_gives_a_nonzero_actor_gradient_when_voltages_are_violated(world):
    physics, replay = world["physics"], world["replay"]
    window = replay.sample(8, 1, torch.Generator().manual_seed(5))
    exo = window.exogenous[0]
    action = torch.zeros(8, CHARGERS, requires_grad=True)
    energy = window.energy[:, 0].clamp(min=20.0) * exo.present
    power, after = physics.apply_action(energy, action, exo)
    flow = physics.voltages(power, exo, pf_iterations=10)
    terms = physics.reward(power, after, flow.vm_pu, exo)
    assert float(terms.violation_pu.detach().sum()) > 0, "the test needs violated voltages"
    (grad,) = torch.autograd.grad(terms.voltage.sum(), action)
    connected = exo.present.bool()
    assert grad[connected].abs().max() > 0
    assert float(grad[connected].mean()) < 0, "charging deepens under-voltage, so the reward falls with charging"


def test_power_flow_inside_training_is_accurate(world):
    """Defect 6: the paper code ran 7 unchecked iterations (9e-3 p.u. error at 3x load)."""
    physics, replay = world["physics"], world["replay"]
    window = replay.sample(8, 1, torch.Generator().manual_seed(6))
    exo = window.exogenous[0]
    power = torch.full((8, CHARGERS), 22.0)
    rollout = physics.voltages(power.requires_grad_(), exo, pf_iterations=PITD3Config().power_flow_iterations)
    p, q = physics.bus_injections(power.detach(), exo)
    exact = power_flow.solve(world["feeder"], p.double(), q.double())
    assert (rollout.vm_pu.detach().double() - exact.vm_pu).abs().max() < 1e-5


def smoke_run(tmp_path, algo, name, extra=()):
    args = [
        "--algo",
        algo,
        "--out",
        str(tmp_path / name),
        "--chargers",
        str(CHARGERS),
        "--n-steps",
        str(STEPS),
        "--envs",
        "2",
        "--learning-starts",
        "96",
        "--eval-every",
        "192",
        "--validation-scenarios",
        "2",
        "--max-env-steps",
        "384",
        "--no-progress",
        "--seed",
        "3",
        *(("--horizon", "4") if algo == "pi_td3" else ()),
        *extra,
    ]
    train.main(args)
    return tmp_path / name


@pytest.mark.parametrize("algo", ["td3", "pi_td3"])
@pytest.mark.slow
def test_training_smoke_produces_a_loadable_checkpoint(tmp_path, algo):
    run = smoke_run(tmp_path, algo, algo)
    assert (run / "best.pt").exists() and (run / "last.pt").exists()
    lines = (run / "evaluations.csv").read_text().splitlines()
    assert lines[0].startswith("env_steps,") and len(lines) >= 3
    feeder = feeders.load("34bus")
    policy = load_policy(algo, feeder=feeder, n_chargers=CHARGERS, checkpoint=run / "best.pt")
    action = policy.act(torch.zeros(2, 3 + 66 + 3 * CHARGERS, dtype=torch.float64))
    assert action.shape == (2, CHARGERS) and bool((action.abs() <= 1).all())
    payload = checkpoints.load(run / "best.pt")
    assert {"config", "args", "feeder", "n_buses", "n_chargers", "training_time_s", "validation", "command"} <= set(
        payload
    )
    # The stored command reproduces the run: parsed again, it gives the stored options and config.
    args, config = train.parse(payload["command"].split()[3:])
    assert asdict(config) == payload["config"] and args.algo == algo and args.chargers == CHARGERS
    with pytest.raises(PolicyError, match="30 chargers"):
        load_policy(algo, feeder=feeder, n_chargers=40, checkpoint=run / "best.pt")
    with pytest.raises(PolicyError, match="123bus"):
        load_policy(algo, feeder=feeders.load("123bus"), n_chargers=CHARGERS, checkpoint=run / "best.pt")


@pytest.mark.slow
def test_seeded_training_is_deterministic_on_cpu(tmp_path):
    first = checkpoints.load(smoke_run(tmp_path, "pi_td3", "a") / "last.pt")
    second = checkpoints.load(smoke_run(tmp_path, "pi_td3", "b") / "last.pt")
    for key, value in first["actor"].items():
        assert torch.equal(value, second["actor"][key]), key


@pytest.mark.slow
def test_training_resumes_from_last_checkpoint(tmp_path):
    run = smoke_run(tmp_path, "td3", "resume")
    before = checkpoints.load(run / "last.pt")["env_steps"]
    smoke_run(tmp_path, "td3", "resume", extra=("--resume", str(run / "last.pt"), "--max-env-steps", "480"))
    after = checkpoints.load(run / "last.pt")
    assert after["env_steps"] > before
    assert after["agent_state"]["updates"] > 0
    # One row per evaluation point: not twice when the budget ends on a validation step, nor again on --resume.
    with (run / "evaluations.csv").open() as handle:
        steps = [int(row["env_steps"]) for row in csv.DictReader(handle)]
    assert steps == sorted(set(steps)) and steps[-1] == after["env_steps"], steps


@pytest.mark.parametrize("architecture", ["mlp", "per_charger"])
def test_both_architectures_train_and_the_per_charger_layout_reads_each_ports_bus(world, architecture):
    physics, replay = world["physics"], world["replay"]
    config = PITD3Config(architecture=architecture, horizon=3, policy_delay=1)
    agent = PITD3(physics, config, torch.Generator().manual_seed(8))
    before = parameters(agent.actor)
    agent.update(replay)
    assert changed(before, agent.actor)
    layout = ObservationLayout(world["feeder"].n_buses, CHARGERS)
    env = world["env"]
    exo = env.exogenous.at(5)
    obs = env.physics.observe(torch.zeros(4, CHARGERS, dtype=torch.float64), exo).float()
    _, ports = layout.split(obs)
    bus = physics.charger_bus
    torch.testing.assert_close(ports[:, :, 3], (-exo.net_load_kw[:, bus] / 1000).float())
    torch.testing.assert_close(ports[:, :, 4], (-exo.load_kvar[:, bus] / 1000).float())


@pytest.mark.parametrize("algo", ["sac", "ppo"])
@pytest.mark.slow
def test_stable_baselines3_smoke_training_and_loading(tmp_path, algo):
    from cpo_agent.algorithms import sb3_baselines

    out = tmp_path / algo
    result = CliRunner().invoke(
        sb3_baselines.app,
        [
            "--algo",
            algo,
            "--out",
            str(out),
            "--chargers",
            str(CHARGERS),
            "--n-steps",
            "40",
            "--max-env-steps",
            "300",
            "--budget-minutes",
            "2",
        ],
    )
    assert result.exit_code == 0, result.output
    feeder = feeders.load("34bus")
    policy = load_policy(algo, feeder=feeder, n_chargers=CHARGERS, checkpoint=out)
    action = policy.act(torch.zeros(3, 3 + 66 + 3 * CHARGERS, dtype=torch.float64))
    assert action.shape == (3, CHARGERS)
    with pytest.raises(PolicyError, match="30 chargers"):
        load_policy(algo, feeder=feeder, n_chargers=31, checkpoint=out)


@pytest.mark.slow
def test_training_reward_and_satisfaction_floor_are_recorded_and_applied(tmp_path):
    import csv

    run = smoke_run(
        tmp_path,
        "pi_td3",
        "shaped",
        extra=("--user-weight", "-150", "--departure-window", "8", "--min-satisfaction", "101"),
    )
    best = checkpoints.load(run / "best.pt")
    assert best["training_reward"]["user"] == -150 and best["training_reward"]["departure_window_steps"] == 8
    assert "--user-weight -150 --departure-window 8" in best["command"]
    # No evaluation reaches 101 %: best.pt falls back to the highest validation reward (the paper's reward).
    with (run / "evaluations.csv").open() as handle:
        rewards = [float(row["mean_reward"]) for row in csv.DictReader(handle)]
    assert best["validation"]["mean_reward"] == max(rewards) and not best["best_meets_satisfaction"]


SHIPPED_ACTIONS = Path(__file__).parent / "cases" / "shipped_actions.json"


def shipped_case(name):
    """(policy, observations, recorded actions) of one entry of `SHIPPED_ACTIONS`."""
    algo, feeder_name, chargers = name.rsplit("_", 2)
    feeder, n = feeders.load(feeder_name), int(chargers)
    policy = load_policy(algo, feeder=feeder, n_chargers=n)
    generator = torch.Generator().manual_seed(0)
    layout = ObservationLayout(feeder.n_buses, n)
    extra = getattr(policy.actor, "extra", 0)  # an actor that reads the DSO's forecast: its inputs after eq. (14)
    observation = torch.rand(2, layout.size + extra, generator=generator, dtype=torch.float64)
    observation[:, layout.block("bus")] = (
        torch.randint(1, feeder.n_buses, (2, n), generator=generator).double() / feeder.n_buses
    )
    recorded = torch.tensor(json.loads(SHIPPED_ACTIONS.read_text())[name], dtype=torch.float64).reshape(2, n)
    return policy, observation, recorded


@pytest.mark.parametrize("name", sorted(json.loads(SHIPPED_ACTIONS.read_text())))
def test_shipped_checkpoints_load_and_act_as_before_the_format_change(name):
    """Actions recorded from the shipped files before checkpoints stored bus counts instead of sizes (the 123-bus
    entries again when those policies were retrained on the new loads, issue 13; the 34-bus ones when both were
    retrained on drawn loads, issue 22). They are one CPU's float32 evaluation: this CPU's and that one's must
    each lie within `rounding.SIGMAS` deviations of the exact actions, the deviation of a float32 forward pass
    derived from its arithmetic (tests/algorithms/rounding.py). What it measured prints with ``pytest -s -k
    format_change``: the deviations' range and the largest error as a fraction of the tolerance."""
    policy, observation, recorded = shipped_case(name)
    exact, deviation = rounding.actor_deviation(policy.actor, observation)
    tolerance = rounding.SIGMAS * deviation
    this_cpu = ActorPolicy.act(policy, observation)  # the actor's float32 pass on these inputs, forecast included
    for label, actions in (("this CPU's", this_cpu), ("the recorded", recorded)):
        excess = ((actions - exact).abs() / tolerance).max().item()
        spread = f"{deviation.min():.1e} to {deviation.max():.1e}"
        print(f"{name}: deviation {spread}, {label} actions {excess:.3f} of the tolerance")
        assert excess <= 1, f"{label} actions lie {excess:.3g} tolerances from the exact ones"
    algo, feeder_name, chargers = name.rsplit("_", 2)
    assert checkpoints.load(checkpoints_path(algo, feeder_name, int(chargers)))["format_version"] == (
        checkpoints.FORMAT_VERSION
    )


@pytest.mark.parametrize("name", sorted(json.loads(SHIPPED_ACTIONS.read_text())))
def test_another_summation_order_stays_within_the_rounding_tolerance(name):
    """What another CPU does: the widest dot products (the grid context's first layer, its inputs and weight
    columns permuted alike: the same sum in another order) in float32 stay within the tolerance (the largest
    fraction of it prints with ``pytest -s -k summation_order``)."""
    policy, observation, _ = shipped_case(name)
    exact, deviation = rounding.actor_deviation(policy.actor, observation)
    members = list(policy.actor.members) if isinstance(policy.actor, MeanActor) else [policy.actor]
    for seed in range(5):
        actions = torch.stack([permuted_actions(member, observation, seed) for member in members]).mean(dim=0)
        excess = ((actions.double() - exact).abs() / (rounding.SIGMAS * deviation)).max().item()
        print(f"{name}, order {seed}: {excess:.3f} of the tolerance")
        assert excess <= 1, seed


def permuted_actions(actor, observation, seed):
    """One actor's float32 actions with its context's first layer summed in another order (seeded)."""
    actor = copy.deepcopy(actor)
    order = torch.randperm(actor.context[0].in_features, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        actor.context[0].weight.copy_(actor.context[0].weight[:, order])
        x = observation.float()
        _, ports = actor.layout.split(x)
        features = actor.context(actor.context_inputs(x)[:, order])[:, None, :] + actor.port(ports)
        return torch.tanh(actor.head(features).squeeze(2))


@pytest.mark.parametrize(
    "broken, at_least",
    [("last layer re-initialised", 1e4), ("weights stored as float16", 5), ("first layer 1 % larger", 10)],
)
def test_the_rounding_tolerance_rejects_a_changed_policy_by_orders_of_magnitude(broken, at_least):
    """The tolerance above is tight: a changed layer misses it by four orders of magnitude or more, a lossy storage
    format (float16 weights) by more than five times, and a 1 % change of one layer by more than ten."""
    policy, observation, _ = shipped_case("td3_123bus_500")
    exact, deviation = rounding.actor_deviation(policy.actor, observation)
    actor = copy.deepcopy(policy.actor)
    with torch.no_grad():
        if broken == "last layer re-initialised":
            torch.manual_seed(1)
            actor.head[-1][-1].reset_parameters()
        elif broken == "weights stored as float16":
            for parameter in actor.parameters():
                parameter.copy_(parameter.half().float())
        else:
            next(actor.parameters()).mul_(1.01)
        actions = actor(observation.float()).double()
    assert ((actions - exact).abs() / (rounding.SIGMAS * deviation)).max().item() > at_least


def checkpoints_path(algo, feeder_name, n):
    from cpo_agent.algorithms.registry import shipped_checkpoint

    return shipped_checkpoint(algo, feeder_name, n)


def test_format_1_checkpoints_are_migrated_and_checked(tmp_path):
    payload = checkpoints.load(checkpoints_path("td3", "34bus", 150))
    old = {key: value for key, value in payload.items() if key != "n_buses"}
    old.update(format_version=1, obs_size=3 + 2 * 33 + 3 * 150)
    torch.save(old, tmp_path / "v1.pt")
    migrated = checkpoints.load(tmp_path / "v1.pt")
    assert migrated["n_buses"] == 34 and "obs_size" not in migrated
    old["obs_size"] += 1
    torch.save(old, tmp_path / "bad.pt")
    with pytest.raises(checkpoints.CheckpointError, match="observation size 520"):
        checkpoints.load(tmp_path / "bad.pt")


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_checkpoint_with_weights_that_are_not_finite_is_refused_naming_them(tmp_path, value):
    """A diverged run's file would act NaN (the setpoints NaN): it is the file's error at load, not the grid's."""
    payload = checkpoints.load(checkpoints_path("td3", "34bus", 150))
    name = next(iter(payload["actor"]))
    payload["actor"][name] = payload["actor"][name].clone().fill_(value)
    checkpoints.save(tmp_path / "diverged.pt", payload)
    with pytest.raises(PolicyError, match=rf"diverged.pt: its actor has weights that are not finite .*{name}"):
        load_policy("td3", feeder=feeders.load("34bus"), n_chargers=150, checkpoint=tmp_path / "diverged.pt")


def test_progress_prints_one_quiet_line_per_interval_off_a_terminal():
    import io

    from cpo_agent.algorithms.progress import Progress

    stream = io.StringIO()
    with Progress(10, desc="job", unit="steps", interval_s=0.0, stream=stream) as bar:
        for _ in range(3):
            bar.update(1, best=-5)
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("job: 1/10 steps (10%) in") and lines[0].endswith(", best -5")
    assert len(lines) == 4 and lines[-1].endswith("done")
    quiet = io.StringIO()
    with Progress(10, desc="job", interval_s=3600, stream=quiet) as bar:
        bar.update(5)
    assert quiet.getvalue().count("\n") == 1  # only the closing line within the interval
    off = io.StringIO()
    with Progress(10, desc="job", stream=off, enabled=False) as bar:
        bar.update(5)
    assert off.getvalue() == ""


def test_training_batches_match_generate_many_and_the_load_range_draws_per_scenario():
    grid = feeders.load("34bus")
    fixed = train.TrainArgs(algo="td3", out=Path("unused"), chargers=CHARGERS, envs=3, n_steps=8, seed=4)
    batch = train.training_batch(fixed, grid, batch_index=2)
    reference = scenario.generate_many(grid, count=3, seed=4 * 1_000 + 2, n_chargers=CHARGERS, n_steps=8)
    for got, want in zip(batch, reference, strict=True):
        assert np.array_equal(got.load_kw, want.load_kw)
    ranged = replace(fixed, load_multiplier_range=(0.8, 1.3))
    drawn = train.training_batch(ranged, grid, batch_index=2)
    ratios = [float(d.load_kw.sum() / w.load_kw.sum()) for d, w in zip(drawn, reference, strict=True)]
    assert all(0.8 <= r <= 1.3 for r in ratios) and len(set(np.round(ratios, 6))) == 3
    again = train.training_batch(ranged, grid, batch_index=2)
    assert [a.load_multiplier for a in again] == [d.load_multiplier for d in drawn]
    with pytest.raises(SystemExit, match="load-multiplier-range"):
        train.main(["--algo", "td3", "--out", "unused", "--load-multiplier-range", "1.3", "0.8"])


@pytest.mark.parametrize("algo", ["td3", "pi_td3"])
def test_the_saturation_penalty_is_the_same_term_for_both_agents_and_pulls_a_saturated_actor_back(world, algo):
    """β · batch mean of Σ u² (u before the tanh) is added to each agent's actor loss, and with a saturated actor
    (where -Q's gradient through the tanh vanishes) its gradient alone moves the pre-activations toward 0."""
    config = TD3Config(saturation_penalty=0.01) if algo == "td3" else PITD3Config(saturation_penalty=0.01, horizon=3)
    agent = (TD3 if algo == "td3" else PITD3)(world["physics"], config, torch.Generator().manual_seed(3))
    layout = ObservationLayout(world["feeder"].n_buses, CHARGERS)
    probe = torch.rand(5, layout.size, generator=torch.Generator().manual_seed(4))
    action, penalty = agent.act_for_loss(probe)
    before = agent.actor.preactivation(probe)
    assert torch.allclose(action, torch.tanh(before))
    assert penalty.item() == pytest.approx(0.01 * before.square().sum(dim=1).mean().item(), rel=1e-6)
    cls = TD3 if algo == "td3" else PITD3
    unpenalised = cls(world["physics"], replace(config, saturation_penalty=0.0), torch.Generator())
    assert unpenalised.act_for_loss(probe)[1].item() == 0.0
    with torch.no_grad():  # saturate: a large bias on the output layer
        last = [m for m in agent.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
        last.bias.fill_(6.0)
    saturated = agent.actor.preactivation(probe).abs().mean().item()
    optimizer = torch.optim.SGD(agent.actor.parameters(), lr=0.05)
    for _ in range(20):
        _, penalty = agent.act_for_loss(probe)
        optimizer.zero_grad()
        penalty.backward()
        optimizer.step()
    assert agent.actor.preactivation(probe).abs().mean().item() < saturated


def test_the_shipped_policy_of_a_simbench_grid_is_the_default_there():
    """`make demo ARGS="--feeder simbench:1-LV-semiurb4--0-sw"` runs PI-TD3 trained on that grid's year: the
    registry finds its file by the grid's file name, and it acts within [-1, 1] on the grid's observations."""
    from cpo_agent.algorithms.registry import load_policy, shipped_checkpoint
    from simulator.physics.env import ChargingEnv

    name = "simbench:1-LV-semiurb4--0-sw"
    grid = feeders.load(name)
    chargers = scenario.default_chargers(name)
    assert shipped_checkpoint("pi_td3", name, chargers).name == "pi_td3_simbench-1-LV-semiurb4--0-sw_41.pt"
    policy = load_policy("pi_td3", feeder=grid, n_chargers=chargers)
    day = scenario.generate(grid, n_chargers=chargers, seed=1, n_steps=8, profiles="simbench", days="test")
    env = ChargingEnv(grid, n_chargers=chargers)
    observation = env.reset([day])
    action = policy.act(observation)
    assert action.shape == (1, chargers) and bool((action.abs() <= 1).all())
    assert checkpoints.load(shipped_checkpoint("pi_td3", name, chargers))["args"]["profiles"] == "simbench"
