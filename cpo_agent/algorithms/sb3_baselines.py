"""SAC and PPO from stable-baselines3 on the gymnasium wrapper, with the state and reward of TD3 and PI-TD3.

    python -m cpo_agent.algorithms.sb3_baselines --algo sac --feeder 34bus --chargers 150 --budget-minutes 10 --seed 0 \
        --out runs/sac

Rewards are scaled by the same factor as TD3's (`TD3Config.reward_scale`); networks are SB3's defaults with
2 x 128 hidden units to match. The run stops at the wall-clock budget (or ``--max-env-steps``) and writes
``model.zip`` with ``meta.json`` (feeder, charger count, seed, budget, training time, the command).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
import typer
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from cpo_agent.algorithms.progress import Progress
from cpo_agent.algorithms.td3 import TD3Config
from simulator.physics.gym_env import ChargingGymEnv
from simulator.physics.runtime import set_threads
from simulator.physics.scenario import default_chargers

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ppo": PPO}


class ScaledReward(gym.RewardWrapper):
    """Multiplies rewards by the same scale TD3 and PI-TD3 learn with."""

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        self.scale = scale

    def reward(self, reward: SupportsFloat) -> float:
        """The scaled reward."""
        return float(reward) * self.scale


class WallClockBudget(BaseCallback):
    """Stops SB3 training once the wall-clock budget is spent, and shows how far it got
    (`cpo_agent.algorithms.progress`:
    a bar on a terminal, a line every 30 s in a pipe or log), as `cpo_agent.algorithms.train` does."""

    def __init__(self, budget_s: float, *, desc: str, show_progress: bool = True) -> None:
        super().__init__()
        self.budget_s = budget_s
        self.started = time.perf_counter()
        self.bar = Progress(budget_s, desc=desc, unit="s", enabled=show_progress)

    def _on_step(self) -> bool:
        elapsed = time.perf_counter() - self.started
        if elapsed - self.bar.done >= 1.0:  # the bar moves by whole seconds, not once per env step
            self.bar.set(round(min(elapsed, self.budget_s)), steps=self.num_timesteps)
        return elapsed < self.budget_s

    def _on_training_end(self) -> None:
        self.bar.set(round(min(time.perf_counter() - self.started, self.budget_s)), steps=self.num_timesteps)
        self.bar.close()


class SB3Policy:
    """A trained SB3 model behind the `Policy` interface (deterministic actions)."""

    def __init__(self, name: str, model: BaseAlgorithm, metadata: dict[str, Any]) -> None:
        self.name, self.model, self.metadata = name, model, metadata

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Deterministic actions of the SB3 model, clipped to [-1, 1]."""
        action, _ = self.model.predict(observation.numpy().astype(np.float32), deterministic=True)
        return torch.as_tensor(np.clip(action, -1, 1), dtype=observation.dtype)


def load_sb3_policy(folder: Path, *, name: str, feeder: str, n_chargers: int) -> SB3Policy:
    """A trained SB3 model folder (model.zip, meta.json) for a feeder and fleet size."""
    meta = json.loads((folder / "meta.json").read_text())
    if (meta["feeder"], meta["n_chargers"]) != (feeder, n_chargers):
        raise ValueError(
            f"{folder} was trained for {meta['feeder']!r} with {meta['n_chargers']} chargers; this environment is "
            f"{feeder!r} with {n_chargers} chargers"
        )
    model = ALGORITHMS[meta["algo"]].load(folder / "model.zip", device="cpu")
    return SB3Policy(name, model, meta)


@app.command()
def main(
    algo: Annotated[str, typer.Option(help="sac or ppo")],
    out: Annotated[Path, typer.Option(help="run folder")],
    feeder: Annotated[str, typer.Option(help="34bus, 123bus, simbench:<code> or pandapower:<path.json>")] = "34bus",
    chargers: Annotated[int | None, typer.Option(help="ports (default 150 on 34bus, 500 on 123bus)")] = None,
    budget_minutes: Annotated[float, typer.Option(help="wall-clock training budget")] = 60.0,
    seed: Annotated[int, typer.Option(help="seed")] = 0,
    max_env_steps: Annotated[int, typer.Option(help="upper bound on environment steps")] = 10_000_000,
    n_steps: Annotated[int, typer.Option(help="episode length")] = 300,
    profiles: Annotated[
        str, typer.Option(help="generated, simbench (a simbench: grid's own year) or measured:<path>")
    ] = "generated",
    days: Annotated[
        str | None, typer.Option(help="training start days (default: train with --profiles simbench)")
    ] = None,
    show_progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show training progress")] = True,
) -> None:
    """Train SAC or PPO (stable-baselines3) on the gymnasium wrapper within a wall-clock budget."""
    if algo not in ALGORITHMS:
        raise typer.BadParameter(f"unknown algorithm {algo!r}; choose sac or ppo", param_hint="--algo")
    set_threads(1)
    chargers = chargers or default_chargers(feeder)
    gym_env = ChargingGymEnv(feeder, n_chargers=chargers, n_steps=n_steps, profiles=profiles, days=days)
    env = ScaledReward(gym_env, TD3Config().reward_scale)
    env.reset(seed=seed)
    policy_kwargs = {"net_arch": [128, 128]}
    options: dict[str, Any] = {"learning_starts": 1000, "batch_size": 64} if algo == "sac" else {"n_steps": 600}
    model = ALGORITHMS[algo]("MlpPolicy", env, seed=seed, policy_kwargs=policy_kwargs, device="cpu", **options)
    started = time.perf_counter()
    budget = WallClockBudget(budget_minutes * 60, desc=f"{algo} {feeder}/{chargers}", show_progress=show_progress)
    model.learn(total_timesteps=max_env_steps, callback=budget)
    trained_s = time.perf_counter() - started
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "model.zip")
    meta = {
        "algo": algo,
        "feeder": feeder,
        "n_chargers": chargers,
        "seed": seed,
        "budget_minutes": budget_minutes,
        "env_steps": int(model.num_timesteps),
        "training_time_s": trained_s,
        "command": f"python -m cpo_agent.algorithms.sb3_baselines --algo {algo} --feeder {feeder} "
        f"--chargers {chargers} "
        f"--budget-minutes {budget_minutes:g} --seed {seed} --max-env-steps {max_env_steps} --n-steps {n_steps} "
        f"--profiles {profiles}" + (f" --days {days}" if days else "") + f" --out {out}",
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"{algo}: {model.num_timesteps} env steps in {trained_s / 60:.1f} min; saved {out}")


if __name__ == "__main__":
    app()
