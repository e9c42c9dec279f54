"""Offline training of PI-TD3 or TD3 on generated scenarios.

    python -m cpo_agent.algorithms.train --algo pi_td3 --feeder 34bus --chargers 150 --budget-minutes 30 --seed 0 \
        --out runs/pi

Collects episodes with ``--envs`` scenarios stepped together, updates after every batched env step once the
replay holds ``--learning-starts`` transitions, evaluates the deterministic actor on a fixed validation set
every ``--eval-every`` transitions, keeps ``best.pt`` (highest mean validation reward) and ``last.pt``
(resumable; the replay is not saved, so a resumed run refills it with its current policy before updating
again), and logs every evaluation to ``evaluations.csv``. Deterministic for a seed on CPU when stopped by
``--max-env-steps`` (a wall-clock budget stops wherever the clock says).

The command line is `TrainArgs` (the run) plus the chosen algorithm's config (`TD3Config` or `PITD3Config`),
field by field (tyro): ``--help`` lists both with their doc lines. Every checkpoint stores both whole and the
full command that reproduces the run; ``--resume`` continues with the stored algorithm config.
"""

from __future__ import annotations

import csv
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Annotated, Any, Generic, Literal, TypeVar

import numpy as np
import torch
import tyro

from cpo_agent.algorithms import checkpoints
from cpo_agent.algorithms.checkpoints import ActorPolicy
from cpo_agent.algorithms.evaluation import evaluate_policy
from cpo_agent.algorithms.pi_td3 import PITD3, PITD3Config
from cpo_agent.algorithms.progress import Progress
from cpo_agent.algorithms.replay import EpisodeReplay
from cpo_agent.algorithms.td3 import TD3, TD3Config
from simulator.physics import feeders, scenario
from simulator.physics.dynamics import ChargingPhysics, RewardWeights
from simulator.physics.env import ChargingEnv
from simulator.physics.runtime import set_threads

VALIDATION_SEED = 900_001
EVAL_FIELDS = (
    "env_steps",
    "updates",
    "wall_s",
    "mean_reward",
    "user_satisfaction_pct",
    "voltage_violation_pu",
    "costs_eur",
)


@dataclass(frozen=True)
class TrainArgs:
    """The run: what to train on, for how long, and where to write it (the algorithm's config is apart)."""

    algo: Literal["pi_td3", "td3"]
    """Algorithm to train."""
    out: Path
    """Run folder (checkpoints, evaluations.csv)."""
    feeder: str = "34bus"
    """34bus, 123bus, simbench:<code> or pandapower:<path.json> (simulator.physics.grids)."""
    chargers: int = 0
    """Charging ports; 0: the feeder's default (150 on 34bus, 500 on 123bus)."""
    budget_minutes: float = 60.0
    """Wall-clock training budget [min] (validation time excluded)."""
    seed: int = 0
    """Seeds networks, noise and training scenarios."""
    envs: int = 8
    """Scenarios collected together."""
    learning_starts: int = 2400
    """Transitions before the first update."""
    updates_per_step: int = 1
    """Critic updates per batched env step."""
    eval_every: int = 4800
    """Transitions between validations."""
    validation_scenarios: int = 8
    """Size of the fixed validation set (seed 900001, never an evaluation seed)."""
    replay_episodes: int = 200
    """Episodes kept in the replay."""
    load_multiplier: float | None = None
    """Scales every bus load of training and validation scenarios (default: the feeder's study case, 1.0 on 34bus)."""
    load_multiplier_range: tuple[float, float] | None = None
    """Draw each training scenario's load multiplier uniformly in [LOW, HIGH] (validation keeps --load-multiplier)."""
    max_env_steps: int | None = None
    """Stop after this many transitions (deterministic runs)."""
    n_steps: int = scenario.DEFAULT_STEPS
    """Episode length in 15-minute steps."""
    fleet: str = "homogeneous"
    """EVs of training and validation scenarios: homogeneous (the paper's) or mixed (EV2Gym's V2G models)."""
    profiles: str = "generated"
    """Loads and PV: generated (the rl-adn series mapped onto the grid), simbench (a simbench: grid's own year) or
    measured:<path> (a DSO's CSV or Parquet file, simulator.physics.measured)."""
    days: str | None = None
    """Training start days (a date, first:last or a split; default: train with --profiles simbench); validation
    then uses the validation split, so selection never sees a training or test day."""
    resume: Path | None = None
    """Continue from a last.pt, with its stored algorithm config."""
    user_weight: float = -10.0
    """lambda_3 of the training reward (validation and evaluation keep the paper's -10)."""
    departure_window: int = 4
    """epsilon of the training reward, in steps (validation and evaluation keep the paper's 4)."""
    min_satisfaction: float = 0.0
    """best.pt only from validations at or above this user satisfaction [%], when any is."""
    progress: bool = True
    """Show progress: a bar on a terminal, a line every 30 s otherwise."""

    def __post_init__(self) -> None:
        if not self.chargers:  # one default per feeder, as every command has (scenario.DEFAULT_CHARGERS)
            object.__setattr__(self, "chargers", scenario.default_chargers(self.feeder))


C = TypeVar("C", bound=TD3Config)


@dataclass(frozen=True)
class TrainCommand(Generic[C]):
    """The whole command line: the run options and the algorithm config, both without a flag prefix."""

    run: Annotated[TrainArgs, tyro.conf.OmitArgPrefixes]
    config: Annotated[C, tyro.conf.OmitArgPrefixes]


def parse(argv: Sequence[str]) -> tuple[TrainArgs, TD3Config]:
    """Run options and algorithm config from a command line; ``--algo`` picks which config's flags exist."""
    algo = "pi_td3"
    for k, arg in enumerate(argv):
        if arg == "--algo" and k + 1 < len(argv):
            algo = argv[k + 1]
        elif arg.startswith("--algo="):
            algo = arg.split("=", 1)[1]
    config_class = checkpoints.CONFIGS.get(algo, PITD3Config)
    command = tyro.cli(TrainCommand[config_class], args=list(argv), prog="python -m cpo_agent.algorithms.train")  # type: ignore[valid-type]  # tyro's subscripted generic at run time
    return command.run, command.config


def command_line(args: TrainArgs, config: TD3Config) -> str:
    """The command that reproduces a run: every run option and every config field, defaults included."""
    parts = ["python -m cpo_agent.algorithms.train"]
    for item in (args, config):
        for field in fields(item):
            value = getattr(item, field.name)
            flag = "--" + field.name.replace("_", "-")
            if isinstance(value, bool):
                parts.append(flag if value else f"--no-{flag[2:]}")
            elif value is None:
                continue
            elif isinstance(value, tuple):
                parts.append(f"{flag} {' '.join(_format(v) for v in value)}")
            else:
                parts.append(f"{flag} {_format(value)}")
    return " ".join(parts)


def _format(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def build_agent(algo: str, physics: ChargingPhysics, config: TD3Config, generator: torch.Generator) -> TD3:
    """The agent of ``algo`` on the training physics."""
    if algo == "pi_td3":
        assert isinstance(config, PITD3Config)
        return PITD3(physics, config, generator)
    return TD3(physics, config, generator)


def validation_metrics(
    policy: ActorPolicy, feeder: feeders.Feeder, scenarios: list[scenario.Scenario], *, shield: bool = False
) -> dict[str, float]:
    """Mean validation reward (the paper's), satisfaction, violation and costs of a deterministic actor's policy
    over the validation set (``shield``: through the voltage shield, as the agent runs it)."""
    rows = evaluate_policy(policy, feeder, scenarios, batch_size=len(scenarios), shield=shield).scenarios
    return {
        "mean_reward": float(np.mean([r["total_reward"] for r in rows])),
        "user_satisfaction_pct": float(np.mean([r["user_satisfaction_pct"] for r in rows])),
        "voltage_violation_pu": float(np.mean([r["voltage_violation_pu"] for r in rows])),
        "costs_eur": float(np.mean([r["costs_eur"] for r in rows])),
    }


def validate(agent: TD3, feeder: feeders.Feeder, scenarios: list[scenario.Scenario]) -> dict[str, float]:
    """`validation_metrics` of the agent's deterministic actor (left in training mode after)."""
    metrics = validation_metrics(ActorPolicy(agent.algo, agent.actor, {}), feeder, scenarios)
    agent.actor.train()
    return metrics


def training_batch(args: TrainArgs, grid: feeders.Feeder, *, batch_index: int) -> list[scenario.Scenario]:
    """The ``envs`` training scenarios of one batch: seeds as `scenario.generate_many` derives them.

    With ``load_multiplier_range`` each scenario draws its own multiplier from a generator seeded by the run's seed
    and the batch, so a run stays reproducible and the torch generator (noise, minibatches) is not disturbed.
    """
    batch_seed = args.seed * 1_000 + batch_index
    if args.load_multiplier_range is None:
        multipliers = [args.load_multiplier] * args.envs
    else:
        low, high = args.load_multiplier_range
        draws = np.random.default_rng([args.seed, batch_index]).uniform(low, high, size=args.envs)
        multipliers = [float(m) for m in draws]
    return [
        scenario.generate(
            grid,
            seed=batch_seed * 100_003 + k,
            n_chargers=args.chargers,
            n_steps=args.n_steps,
            load_multiplier=multipliers[k],
            fleet=args.fleet,
            profiles=args.profiles,
            days=args.days,
        )
        for k in range(args.envs)
    ]


@dataclass
class RunState:
    """Where a run stands: what it trained so far and its best validation (saved in every checkpoint)."""

    env_steps: int = 0
    episodes: int = 0
    trained_s: float = 0.0
    best_reward: float = -np.inf
    best_meets_satisfaction: bool = False
    evaluated_at: int | None = None
    """The env steps of the last evaluation (a resumed run's last.pt was written at its env_steps: that row is in
    the CSV already)."""


@dataclass
class Run:
    """One training run: the grid, the validation set, the agent and its replay, the environment it explores."""

    args: TrainArgs
    config: TD3Config
    grid: feeders.Feeder
    validation_set: list[scenario.Scenario]
    weights: RewardWeights
    agent: TD3
    replay: EpisodeReplay
    env: ChargingEnv
    generator: torch.Generator
    state: RunState

    @property
    def log_path(self) -> Path:
        """The validation log, one row per evaluation."""
        return self.args.out / "evaluations.csv"

    def payload(self, validation: dict[str, float]) -> dict[str, Any]:
        """A checkpoint of the actor with everything that says how it was made."""
        args, state = self.args, self.state
        return {
            "algo": args.algo,
            "config": asdict(self.config),
            "args": {key: str(value) if isinstance(value, Path) else value for key, value in asdict(args).items()},
            "feeder": args.feeder,
            "n_buses": self.grid.n_buses,
            "n_chargers": args.chargers,
            "seed": args.seed,
            "load_multiplier": args.load_multiplier,
            "env_steps": state.env_steps,
            "episodes": state.episodes,
            "training_time_s": state.trained_s,
            "validation": validation,
            "best_reward": state.best_reward,
            "best_meets_satisfaction": state.best_meets_satisfaction,
            "training_reward": asdict(self.weights),
            "command": command_line(args, self.config),
            "actor": self.agent.actor.state_dict(),
        }

    def evaluate_and_log(self) -> None:
        """Validate, log a row, keep best.pt (selected on validation only) and last.pt (to resume from)."""
        state, out = self.state, self.args.out
        if state.evaluated_at == state.env_steps:  # one row per evaluation point, also when the budget ends on one
            return
        state.evaluated_at = state.env_steps
        validation = validate(self.agent, self.grid, self.validation_set)
        with self.log_path.open("a", newline="") as handle:
            row = {"env_steps": state.env_steps, "updates": self.agent.updates, "wall_s": round(state.trained_s, 1),
                   **validation}  # fmt: skip
            csv.writer(handle).writerow([row[name] for name in EVAL_FIELDS])
        # A checkpoint that meets the satisfaction floor always beats one that does not, whatever its reward.
        meets = validation["user_satisfaction_pct"] >= self.args.min_satisfaction
        better = validation["mean_reward"] > state.best_reward
        if (meets and not state.best_meets_satisfaction) or (meets == state.best_meets_satisfaction and better):
            state.best_reward, state.best_meets_satisfaction = validation["mean_reward"], meets
            checkpoints.save(out / "best.pt", self.payload(validation))
        payload = self.payload(validation)
        payload.update(agent_state=self.agent.state(), generator=self.generator.get_state())
        checkpoints.save(out / "last.pt", payload)

    def episodes(self) -> None:
        """One batch of episodes (``envs`` at once): explore (uniform actions while warming up), learn every
        step once the replay holds ``learning_starts`` transitions, then store the episodes."""
        args, env, agent, replay, state = self.args, self.env, self.agent, self.replay, self.state
        batch = training_batch(args, self.grid, batch_index=state.episodes // args.envs)
        state.episodes += args.envs
        observation = env.reset(batch)
        energies, actions, rewards = [], [], []
        for _ in range(args.n_steps):
            energies.append(env.energy.to(torch.float32))
            if replay.transitions < args.learning_starts and agent.updates == 0:  # warm-up, not after a resume
                action = torch.rand(args.envs, args.chargers, generator=self.generator) * 2 - 1
            else:
                action = agent.explore(observation.to(torch.float32))
            result = env.step(action.to(torch.float64))
            actions.append(action)
            rewards.append(result.reward.to(torch.float32))
            observation = result.observation
            state.env_steps += args.envs
            if replay.transitions >= args.learning_starts:
                for _ in range(args.updates_per_step):
                    agent.update(replay)
        assert env.exogenous is not None
        replay.add_episodes(env.exogenous, torch.stack(energies, 1), torch.stack(actions, 1), torch.stack(rewards, 1))


def start(args: TrainArgs, config: TD3Config) -> Run:
    """A run from scratch, or resumed from ``args.resume`` (its agent, generator and standing)."""
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    grid = feeders.load(args.feeder)
    validation_set = scenario.generate_many(
        grid, count=args.validation_scenarios, seed=VALIDATION_SEED, n_chargers=args.chargers, n_steps=args.n_steps,
        load_multiplier=args.load_multiplier, fleet=args.fleet, profiles=args.profiles,
        days="validation" if args.profiles == "simbench" else None,
    )  # fmt: skip
    first = validation_set[0]
    weights = RewardWeights(user=args.user_weight, departure_window_steps=args.departure_window)
    physics = ChargingPhysics(grid, first.charger_bus, ev=first.ev, step_minutes=first.step_minutes, weights=weights,
                              dtype=torch.float32)  # fmt: skip
    agent = build_agent(args.algo, physics, config, generator)
    replay = EpisodeReplay(args.replay_episodes, args.n_steps, args.chargers, grid.n_buses)
    env = ChargingEnv(grid, n_chargers=args.chargers, weights=weights)
    state = RunState()
    if args.resume is not None:
        saved = checkpoints.load(args.resume)
        checkpoints.check_shape(saved, feeder=grid, n_chargers=args.chargers, path=args.resume)
        if saved["algo"] != args.algo:
            raise ValueError(f"--resume: {args.resume} is a {saved['algo']} run, not {args.algo}")
        config = checkpoints.config_from_dict(args.algo, saved["config"])
        agent = build_agent(args.algo, physics, config, generator)
        agent.load_state(saved["agent_state"])
        generator.set_state(saved["generator"])
        state = RunState(saved["env_steps"], saved["episodes"], saved["training_time_s"],
                         saved.get("best_reward", -np.inf), saved.get("best_meets_satisfaction", False),
                         evaluated_at=saved["env_steps"])  # fmt: skip
    return Run(args, config, grid, validation_set, weights, agent, replay, env, generator, state)


def train(args: TrainArgs, config: TD3Config) -> Path:
    """Train until the budget or ``max_env_steps``; returns the run folder."""
    if args.load_multiplier is None:  # stored and replayed as the number it stood for
        args = replace(args, load_multiplier=scenario.default_load_multiplier(args.feeder))
    if args.load_multiplier_range is not None:
        low, high = args.load_multiplier_range
        if not 0 <= low <= high:
            raise ValueError(f"--load-multiplier-range needs 0 <= LOW <= HIGH, got {low} {high}")
    set_threads(1)
    print(f"{args.algo} on {args.feeder}/{args.chargers}: {scenario.profiles_note(args.feeder, args.profiles)}")
    run = start(args, config)
    state, out = run.state, args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.resume is None or not run.log_path.exists():
        with run.log_path.open("w", newline="") as handle:
            csv.writer(handle).writerow(EVAL_FIELDS)
    budget_s, limit, eval_every = args.budget_minutes * 60, args.max_env_steps, args.eval_every
    next_eval = (state.env_steps // eval_every + 1) * eval_every
    with Progress(budget_s, desc=f"{args.algo} {args.feeder}/{args.chargers}", unit="s", enabled=args.progress) as bar:
        bar.set(min(state.trained_s, budget_s))
        if args.resume is None:
            run.evaluate_and_log()
        while state.trained_s < budget_s and (limit is None or state.env_steps < limit):
            started = time.perf_counter()
            run.episodes()
            state.trained_s += time.perf_counter() - started
            if state.env_steps >= next_eval:
                run.evaluate_and_log()
                next_eval += eval_every
            bar.set(round(min(state.trained_s, budget_s)), steps=state.env_steps, best=f"{state.best_reward:.6g}")
        run.evaluate_and_log()
        # as the summary says
        bar.set(round(min(state.trained_s, budget_s)), steps=state.env_steps, best=f"{state.best_reward:.6g}")
    print(
        f"{args.algo}: {state.env_steps} env steps, {run.agent.updates} updates, {state.trained_s / 60:.1f} min; "
        f"best validation reward {state.best_reward:.6g}; checkpoints in {out}"
    )
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m cpo_agent.algorithms.train``: parse, train, and end with one line for a bad option."""
    args, config = parse(sys.argv[1:] if argv is None else argv)
    try:
        train(args, config)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
