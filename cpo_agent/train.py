"""Offline training of PI-TD3 or TD3 on generated scenarios.

    python -m cpo_agent.train --algo pi_td3 --feeder 34bus --chargers 150 --budget-minutes 30 --seed 0 --out runs/pi

Collects episodes with ``--envs`` scenarios stepped together, updates after every batched env step once the
replay holds ``--learning-starts`` transitions, evaluates the deterministic actor on a fixed validation set
every ``--eval-every`` transitions, keeps ``best.pt`` (highest mean validation reward) and ``last.pt``
(resumable; the replay is not saved, so a resumed run refills it with its current policy before updating
again), and logs every evaluation to ``evaluations.csv``. Deterministic for a seed on CPU when stopped by
``--max-env-steps`` (a wall-clock budget stops wherever the clock says).
"""

from __future__ import annotations

import csv
import time
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from cpo_agent import checkpoints
from cpo_agent.checkpoints import ActorPolicy
from cpo_agent.evaluation import evaluate_policy
from cpo_agent.pi_td3 import PITD3, PITD3Config
from cpo_agent.replay import EpisodeReplay
from cpo_agent.td3 import TD3, TD3Config
from simulator import feeders, scenario
from simulator.dynamics import ChargingPhysics, RewardWeights
from simulator.env import ChargingEnv
from simulator.runtime import set_threads

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

VALIDATION_SEED = 900_001
EVAL_FIELDS = ("env_steps", "updates", "wall_s", "mean_reward", "user_satisfaction_pct", "voltage_violation_pu",
               "costs_eur")  # fmt: skip


def build_agent(algo: str, physics: ChargingPhysics, config: TD3Config, generator: torch.Generator) -> TD3:
    if algo == "pi_td3":
        assert isinstance(config, PITD3Config)
        return PITD3(physics, config, generator)
    return TD3(physics, config, generator)


def validate(agent: TD3, feeder: feeders.Feeder, scenarios: list[scenario.Scenario]) -> dict[str, float]:
    policy = ActorPolicy(agent.algo, agent.actor, {})
    rows = evaluate_policy(policy, feeder, scenarios, batch_size=len(scenarios)).scenarios
    agent.actor.train()
    return {
        "mean_reward": float(np.mean([r["total_reward"] for r in rows])),
        "user_satisfaction_pct": float(np.mean([r["user_satisfaction_pct"] for r in rows])),
        "voltage_violation_pu": float(np.mean([r["voltage_violation_pu"] for r in rows])),
        "costs_eur": float(np.mean([r["costs_eur"] for r in rows])),
    }


@app.command()
def main(
    algo: Annotated[str, typer.Option(help="pi_td3 or td3")],
    out: Annotated[Path, typer.Option(help="run folder (checkpoints, evaluations.csv)")],
    feeder: Annotated[str, typer.Option(help="34bus or 123bus")] = "34bus",
    chargers: Annotated[int, typer.Option(help="ports")] = 150,
    budget_minutes: Annotated[float, typer.Option(help="wall-clock training budget")] = 60.0,
    seed: Annotated[int, typer.Option(help="seeds networks, noise and training scenarios")] = 0,
    envs: Annotated[int, typer.Option(help="scenarios collected together")] = 8,
    horizon: Annotated[int, typer.Option(help="PI-TD3 rollout length K")] = 10,
    learning_starts: Annotated[int, typer.Option(help="transitions before the first update")] = 2400,
    updates_per_step: Annotated[int, typer.Option(help="critic updates per batched env step")] = 1,
    eval_every: Annotated[int, typer.Option(help="transitions between validations")] = 4800,
    validation_scenarios: Annotated[int, typer.Option(help="size of the fixed validation set")] = 8,
    replay_episodes: Annotated[int, typer.Option(help="episodes kept in the replay")] = 200,
    load_multiplier: Annotated[float, typer.Option(help="scales every bus load")] = 1.0,
    max_env_steps: Annotated[int | None, typer.Option(help="stop after this many transitions")] = None,
    n_steps: Annotated[int, typer.Option(help="episode length")] = scenario.DEFAULT_STEPS,
    resume: Annotated[Path | None, typer.Option(help="continue from a last.pt")] = None,
    user_weight: Annotated[float, typer.Option(help="lambda_3 of the training reward (validation keeps -10)")] = -10.0,
    departure_window: Annotated[int, typer.Option(help="epsilon of the training reward, in steps")] = 4,
    min_satisfaction: Annotated[
        float, typer.Option(help="best.pt only from validations at or above this satisfaction %, when any is")
    ] = 0.0,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
) -> None:
    if algo not in checkpoints.CONFIGS:
        raise typer.BadParameter(f"unknown algorithm {algo!r}; choose pi_td3 or td3", param_hint="--algo")
    set_threads(1)
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    grid = feeders.load(feeder)
    config: TD3Config = PITD3Config(horizon=horizon) if algo == "pi_td3" else TD3Config()
    validation_set = scenario.generate_many(
        grid, count=validation_scenarios, seed=VALIDATION_SEED, n_chargers=chargers, n_steps=n_steps,
        load_multiplier=load_multiplier,
    )  # fmt: skip
    first = validation_set[0]
    training_weights = RewardWeights(user=user_weight, departure_window_steps=departure_window)
    physics = ChargingPhysics(
        grid, first.charger_bus, ev=first.ev, step_minutes=first.step_minutes, weights=training_weights,
        dtype=torch.float32,
    )  # fmt: skip
    agent = build_agent(algo, physics, config, generator)
    replay = EpisodeReplay(replay_episodes, n_steps, chargers, grid.n_buses)
    env = ChargingEnv(grid, n_chargers=chargers, weights=training_weights)
    env_steps, episodes, trained_s, best_reward = 0, 0, 0.0, -np.inf
    best_meets_satisfaction = False
    if resume is not None:
        state = checkpoints.load(resume)
        checkpoints.check_shape(
            state, feeder=feeder, n_chargers=chargers, obs_size=physics.observation_size, path=resume
        )
        if state["algo"] != algo:
            raise typer.BadParameter(f"{resume} is a {state['algo']} run, not {algo}", param_hint="--resume")
        config = checkpoints.config_from_dict(algo, state["config"])
        agent = build_agent(algo, physics, config, generator)
        agent.load_state(state["agent_state"])
        generator.set_state(state["generator"])
        env_steps, episodes, trained_s = state["env_steps"], state["episodes"], state["training_time_s"]
        best_reward = state.get("best_reward", -np.inf)
        best_meets_satisfaction = state.get("best_meets_satisfaction", False)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "evaluations.csv"
    if resume is None or not log_path.exists():
        with log_path.open("w", newline="") as handle:
            csv.writer(handle).writerow(EVAL_FIELDS)

    def checkpoint_payload(validation: dict[str, float]) -> dict[str, Any]:
        return {
            "algo": algo,
            "config": asdict(config),
            "feeder": feeder,
            "n_chargers": chargers,
            "obs_size": physics.observation_size,
            "seed": seed,
            "load_multiplier": load_multiplier,
            "env_steps": env_steps,
            "episodes": episodes,
            "training_time_s": trained_s,
            "validation": validation,
            "best_reward": best_reward,
            "best_meets_satisfaction": best_meets_satisfaction,
            "training_reward": asdict(training_weights),
            "command": f"python -m cpo_agent.train --algo {algo} --feeder {feeder} --chargers {chargers} "
            f"--budget-minutes {budget_minutes:g} --seed {seed} --horizon {horizon} --envs {envs} "
            f"--user-weight {user_weight:g} --departure-window {departure_window} "
            f"--min-satisfaction {min_satisfaction:g} --validation-scenarios {validation_scenarios}",
            "actor": agent.actor.state_dict(),
        }

    def evaluate_and_log() -> None:
        nonlocal best_reward, best_meets_satisfaction
        validation = validate(agent, grid, validation_set)
        with log_path.open("a", newline="") as handle:
            row = {"env_steps": env_steps, "updates": agent.updates, "wall_s": round(trained_s, 1), **validation}
            csv.writer(handle).writerow([row[name] for name in EVAL_FIELDS])
        # A checkpoint that meets the satisfaction floor always beats one that does not, whatever its reward.
        meets = validation["user_satisfaction_pct"] >= min_satisfaction
        better = validation["mean_reward"] > best_reward
        if (meets and not best_meets_satisfaction) or (meets == best_meets_satisfaction and better):
            best_reward, best_meets_satisfaction = validation["mean_reward"], meets
            checkpoints.save(out / "best.pt", checkpoint_payload(validation))
        payload = checkpoint_payload(validation)
        payload.update(agent_state=agent.state(), generator=generator.get_state())
        checkpoints.save(out / "last.pt", payload)

    budget_s = budget_minutes * 60
    limit = max_env_steps if max_env_steps is not None else None
    next_eval = (env_steps // eval_every + 1) * eval_every
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[status]}"), TimeElapsedColumn()]
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task(f"{algo} {feeder}/{chargers}", total=budget_s, status="", completed=int(trained_s))
        if resume is None:
            evaluate_and_log()
        while trained_s < budget_s and (limit is None or env_steps < limit):
            started = time.perf_counter()
            batch = scenario.generate_many(
                grid, count=envs, seed=seed * 1_000 + episodes // envs, n_chargers=chargers, n_steps=n_steps,
                load_multiplier=load_multiplier,
            )  # fmt: skip
            episodes += envs
            observation = env.reset(batch)
            energies, actions, rewards = [], [], []
            for _ in range(n_steps):
                energies.append(env.energy.to(torch.float32))
                if replay.transitions < learning_starts and agent.updates == 0:  # warm-up, not after a resume
                    action = torch.rand(envs, chargers, generator=generator) * 2 - 1
                else:
                    action = agent.explore(observation.to(torch.float32))
                result = env.step(action.to(torch.float64))
                actions.append(action)
                rewards.append(result.reward.to(torch.float32))
                observation = result.observation
                env_steps += envs
                if replay.transitions >= learning_starts:
                    for _ in range(updates_per_step):
                        agent.update(replay)
            assert env.exogenous is not None
            replay.add_episodes(
                env.exogenous, torch.stack(energies, 1), torch.stack(actions, 1), torch.stack(rewards, 1)
            )
            trained_s += time.perf_counter() - started
            if env_steps >= next_eval:
                evaluate_and_log()
                next_eval += eval_every
            bar.update(task, completed=min(trained_s, budget_s), status=f"{env_steps} steps, best {best_reward:.4g}")
        evaluate_and_log()
    print(f"{algo}: {env_steps} env steps, {agent.updates} updates, {trained_s / 60:.1f} min; best validation "
          f"reward {best_reward:.6g}; checkpoints in {out}")  # fmt: skip


if __name__ == "__main__":
    app()
