"""The brain taught by the planner: PI-TD3's per-port actor fitted to the perfect-foresight oracle's decisions.

    python -m cpo_agent.algorithms.imitate --feeder 34bus --demos 64 --demo-seeds 9 10 11 --workers 2 --seed 10 \
        --epochs 30 --min-satisfaction 95 --demo-cache runs/imitate/demos --out runs/imitate/34bus-pool-s10

Why: the forecast MPC beats the RL-trained actor because it plans (it charges before the evening peak and
discharges in it), which a one-step voltage shield cannot add and TD3's critic learns slowly. The oracle plans a
whole day with perfect foresight (`cpo_agent.algorithms.oracle`); its decisions, as a function of what a charge
point operator observes at a step (eq. 14), are what the actor is fitted to. The actor then decides in a forward
pass (the same network and checkpoint format as PI-TD3's, so every command that takes ``--policy pi_td3
--checkpoint`` runs it), and the oracle's look-ahead is in its weights, not in an online solve.

1. **Demonstrations**: ``demos`` training scenarios (drawn as `cpo_agent.algorithms.train.training_batch` draws
   them for this seed: never a validation or evaluation seed), each solved by the oracle (warm-started by the
   perfect MPC, as ``--policy oracle``), then replayed in the simulator: the observation before each step and the
   oracle's normalised action of that step. Scenarios are solved in ``workers`` processes; ``demo_cache`` keeps
   them (one file per scenario seed) so that the three training seeds of a study can share their solves.
2. **Fit**: the mean squared error between the actor's action and the oracle's on every port with an EV (an empty
   port's action changes nothing), Adam, ``epochs`` passes over the demonstrations in minibatches.
   By default the actor also reads the DSO's forecast (`cpo_agent.algorithms.forecast_input`), drawn for each
   demonstrated step with the DSO feed's error model: the look-ahead the MPC has, as an input.
3. **Selection**: after every epoch the actor is scored on the validation set (seed 900 001, the paper's reward),
   alone and through the voltage shield; ``best.pt`` keeps the best shielded one (as the agent runs it; at or above
   ``min_satisfaction`` when any is), ``evaluations.csv`` logs both.

Deterministic for a seed on CPU (the demonstrations do not depend on the seed's network, only on its scenarios).
"""

from __future__ import annotations

import csv
import functools
import hashlib
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import tyro

from cpo_agent.algorithms import checkpoints
from cpo_agent.algorithms.checkpoints import ActorPolicy, ForecastActorPolicy
from cpo_agent.algorithms.forecast_input import HORIZON, Reading
from cpo_agent.algorithms.networks import ForecastPerChargerActor, TanhActor, build_networks
from cpo_agent.algorithms.pi_td3 import PITD3Config
from cpo_agent.algorithms.relabel import relabelled_day
from cpo_agent.algorithms.train import VALIDATION_SEED, TrainArgs, training_batch, validation_metrics
from simulator.physics import feeders, scenario
from simulator.physics.branches import grid_sensitivities
from simulator.physics.env import ChargingEnv
from simulator.physics.forecast import dso_forecast
from simulator.physics.layout import ObservationLayout
from simulator.physics.runtime import set_threads

__all__ = ["ImitateArgs", "demonstration", "fit", "main"]

VALIDATION_FIELDS = ("mean_reward", "user_satisfaction_pct", "voltage_violation_pu", "costs_eur")
"""What each validation logs (`train.validation_metrics`: means over the validation set), alone and shielded."""


@dataclass(frozen=True)
class ImitateArgs:
    """The run: the teacher's demonstrations, the fit and where to write it."""

    out: Path
    """Run folder (best.pt, last.pt, evaluations.csv)."""
    feeder: str = "34bus"
    """34bus, 123bus, simbench:<code> or pandapower:<path.json> (simulator.physics.grids)."""
    chargers: int = 0
    """Charging ports; 0: the feeder's default (150 on 34bus, 500 on 123bus)."""
    seed: int = 0
    """Seeds the network, the minibatches and which training scenarios are demonstrated."""
    demos: int = 64
    """Training scenarios the oracle solves (per demonstrating seed)."""
    demo_seeds: tuple[int, ...] = ()
    """Demonstrate the training scenarios of these seeds, ``demos`` each, pooled (default: ``seed``'s alone); the
    seed still draws the network and the minibatches."""
    workers: int = 1
    """Processes solving the oracle (one torch thread each)."""
    demo_cache: Path | None = None
    """Folder keeping each solved scenario (``<feeder>_<chargers>_<scenario seed>_<load>.npz``) for reuse."""
    load_multiplier: float | None = None
    """The validation set's load multiplier (default: the feeder's study case)."""
    load_multiplier_range: tuple[float, float] | None = (0.8, 1.3)
    """Each demonstrated scenario draws its load multiplier uniformly in [LOW, HIGH] (as training does)."""
    n_steps: int = scenario.DEFAULT_STEPS
    """Episode length in 15-minute steps (demonstrations and validation)."""
    epochs: int = 20
    """Passes over the demonstrations."""
    batch_size: int = 128
    """Observations per minibatch (each with every port)."""
    learning_rate: float = 1e-3
    validation_scenarios: int = 16
    """Size of the fixed validation set (seed 900001, never an evaluation seed)."""
    min_satisfaction: float = 0.0
    """best.pt only from validations at or above this user satisfaction [%], when any is."""
    forecast: bool = True
    """The actor also reads the DSO's forecast (`cpo_agent.algorithms.forecast_input`): demonstrations and
    validation hand it the forecast drawn with the DSO feed's error model."""
    forecast_steps: int = HORIZON
    """How far ahead the actor reads the forecast per bus [steps]: four windows in four hours, then one per two."""
    forecast_total_steps: int = 0
    """Beyond that to this many steps, two-hour windows of the feeder's total (`forecast_input.Reading`; 0: none)."""
    voltage_weight: float = 0.0
    """Weight of the voltage term of the fit (`VoltageTerm`: the action error as the voltage change it makes,
    p.u.², summed over buses); 0: the action error alone."""
    dagger_from: Path | None = None
    """A student checkpoint (an earlier run's best.pt) to run through the shield over the demonstrated days; the
    perfect-forecast MPC's action at each of its states is added to the demonstrations (`relabel`, DAgger)."""
    dagger_days: int = 0
    """Relabel the student on the first this many demonstrated days only (0: all)."""
    select_on: Literal["shield", "alone"] = "shield"
    """Which validation picks best.pt: the actor through the voltage shield (as the agent runs it) or alone."""
    hidden: tuple[int, ...] = (128, 128)
    port_width: int = 32

    def __post_init__(self) -> None:
        if not self.chargers:
            object.__setattr__(self, "chargers", scenario.default_chargers(self.feeder))


def _scenarios(args: ImitateArgs, grid: feeders.Feeder) -> list[scenario.Scenario]:
    """The demonstrated scenarios: each demonstrating seed's training batches, 8 to a batch, as training draws
    them (`cpo_agent.algorithms.train.training_batch`), ``demos`` of each."""
    days: list[scenario.Scenario] = []
    for seed in args.demo_seeds or (args.seed,):
        train_args = TrainArgs(
            algo="pi_td3", out=args.out, feeder=args.feeder, chargers=args.chargers, seed=seed, n_steps=args.n_steps,
            load_multiplier=args.load_multiplier, load_multiplier_range=args.load_multiplier_range,
        )  # fmt: skip
        own: list[scenario.Scenario] = []
        batch = 0
        while len(own) < args.demos:
            own += training_batch(train_args, grid, batch_index=batch)
            batch += 1
        days += own[: args.demos]
    return days


def demonstration(feeder_name: str, day: scenario.Scenario) -> tuple[np.ndarray, np.ndarray, float]:
    """(observations [T, obs size], the oracle's normalised actions [T, n_chargers], its replayed reward) of one
    scenario: the oracle's schedule replayed step by step, each observation the one its action answered."""
    from cpo_agent.algorithms.mpc import perfect_schedule
    from cpo_agent.algorithms.oracle import OracleConfig, solve_scenario

    set_threads(1)
    grid = feeders.load(feeder_name)
    schedule = solve_scenario(grid, day, OracleConfig(objective="reward"), initial_kw=perfect_schedule(grid, day))
    dense = day.dense_sessions()
    power = schedule.power_kw
    limits = np.where(power >= 0, dense["max_charge_kw"], dense["max_discharge_kw"])
    actions = np.clip(np.divide(power, limits, out=np.zeros_like(power), where=limits > 0), -1.0, 1.0)
    env = ChargingEnv(grid, n_chargers=day.n_chargers)
    observation = env.reset([day])
    observations, total = [], 0.0
    for t in range(day.n_steps):
        observations.append(observation[0].numpy().astype(np.float32))
        result = env.step(torch.as_tensor(actions[t][None]))
        observation, total = result.observation, total + float(result.reward[0])
    return np.stack(observations), actions.astype(np.float32), total


def _cache_path(args: ImitateArgs, day: scenario.Scenario, key: str = "") -> Path | None:
    if args.demo_cache is None:
        return None
    name = (  # the scenario's feeder is the grid's name: no feeder loaded per day
        f"{key}{day.feeder}_{args.chargers}_{day.seed}_{day.load_multiplier:.6f}_{day.n_steps}.npz"
    )
    return args.demo_cache / name.replace(":", "-")


Job = Callable[[str, scenario.Scenario], tuple[np.ndarray, np.ndarray, float]]
"""One day's (observations, actions, reward): the oracle's `demonstration`, or the student's relabelled day."""


def _each_day(
    args: ImitateArgs, days: list[scenario.Scenario], job: Job, *, kind: str, key: str = ""
) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """``job`` for every day: from the cache where it is, else in ``workers`` processes (or here with one), cached."""
    results: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
    missing = []
    for k, day in enumerate(days):
        path = _cache_path(args, day, key)
        if path is not None and path.exists():
            with np.load(path) as stored:
                results[k] = (stored["observations"], stored["actions"], float(stored["reward"]))
        else:
            missing.append(k)
    started = time.perf_counter()
    for done, (k, result) in enumerate(_run(args, days, missing, job), start=1):
        results[k] = result
        path = _cache_path(args, days[k], key)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(path, observations=result[0], actions=result[1], reward=result[2])
        print(f"{kind} {done}/{len(missing)} done ({time.perf_counter() - started:.0f} s)", flush=True)
    return [results[k] for k in range(len(days))]


def _run(
    args: ImitateArgs, days: list[scenario.Scenario], which: list[int], job: Job
) -> Iterator[tuple[int, tuple[np.ndarray, np.ndarray, float]]]:
    if args.workers <= 1:
        for k in which:
            yield k, job(args.feeder, days[k])
        return
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = {k: pool.submit(job, args.feeder, days[k]) for k in which}
        for k, future in futures.items():
            yield k, future.result()


def demonstrations(args: ImitateArgs, grid: feeders.Feeder) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Every demonstrated step stacked: (observations, actions, the oracle's reward per scenario); with
    ``forecast`` each observation is followed by its step's `forecast_input.forecast_features`; with
    ``dagger_from``, the student's relabelled days follow (`cpo_agent.algorithms.relabel`)."""
    days = _scenarios(args, grid)
    ordered = _each_day(args, days, demonstration, kind="oracle")
    seen = [o for o, _, _ in ordered]
    if args.forecast:  # the forecast is of the day's loads and prices alone: no solve depends on it
        seen = [_with_forecast(o, day, grid, _reading(args)) for o, day in zip(seen, days, strict=True)]
    taught = [a for _, a, _ in ordered]
    if args.dagger_from is not None:
        student = hashlib.sha1(args.dagger_from.read_bytes()).hexdigest()[:12]
        job = functools.partial(relabelled_day, student=args.dagger_from)
        chosen = days[: args.dagger_days or len(days)]
        relabelled = _each_day(args, chosen, job, kind="relabelled", key=f"relabel-{student}_")
        print(f"the student's shielded mean reward on these days {np.mean([r for _, _, r in relabelled]):.1f}")
        seen += [o for o, _, _ in relabelled]
        taught += [a for _, a, _ in relabelled]
    return np.concatenate(seen), np.concatenate(taught), [r for _, _, r in ordered]


def _with_forecast(
    observations: np.ndarray, day: scenario.Scenario, grid: feeders.Feeder, reading: Reading
) -> np.ndarray:
    """Each step's observation followed by the features of the forecast the DSO made at that step."""
    layout = ObservationLayout(grid.n_buses, day.n_chargers)
    made = [dso_forecast(day, t, horizon=reading.horizon, seed=day.seed or 0) for t in range(day.n_steps)]
    features = reading.features(torch.as_tensor(observations), made, layout, grid.s_base_kva).numpy().astype(np.float32)
    return np.concatenate([observations, features], axis=1)


@dataclass(frozen=True)
class VoltageTerm:
    """The imitation error also measured as the voltage change it makes (p.u.): ΔV = J (Δa · limit) summed per bus,
    J = d|V|/dp of the power flow at the demonstrated step's operating point (`grid_sensitivities`). An error at
    a weak bus, or the same error at every port of a bus, costs more than one the grid does not feel."""

    jacobians: torch.Tensor
    """[steps, n_buses, n_buses], one per demonstrated step, p.u. per kW of load."""
    port_kw: torch.Tensor
    """[n_chargers, n_buses]: a full action's kW (the charging limit) at each port's bus."""
    weight: float


def voltage_jacobians(grid: feeders.Feeder, day: scenario.Scenario, actions: np.ndarray) -> np.ndarray:
    """d|V|/dp [T, n_buses, n_buses] at each step of a day with the demonstrated actions' EV power."""
    dense = day.dense_sessions()
    power = np.where(actions >= 0, actions * dense["max_charge_kw"], actions * dense["max_discharge_kw"])
    incidence = np.zeros((day.n_chargers, grid.n_buses))
    incidence[np.arange(day.n_chargers), day.charger_bus] = 1.0
    _, jacobian, _ = grid_sensitivities(grid, day.load_kw - day.pv_kw + power @ incidence, day.load_kvar)
    return jacobian.astype(np.float32)


def masked_mse(actor: TanhActor, layout: ObservationLayout, obs: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared action error over the ports with an EV (steps left > 0); an empty port's action is moot."""
    present = (obs[:, layout.block("steps_left")] > 0).to(obs.dtype)
    error = (actor(obs) - target) ** 2 * present
    return error.sum() / present.sum().clamp(min=1.0)


def fit(
    actor: TanhActor, layout: ObservationLayout, observations: np.ndarray, actions: np.ndarray, *,
    batch_size: int, learning_rate: float, generator: torch.Generator, epochs: int = 0,
    voltage: VoltageTerm | None = None,
) -> tuple[torch.optim.Optimizer, Any]:  # fmt: skip
    """One epoch's closure: (the optimiser, a function that runs one pass and returns its mean loss). With
    ``epochs``, the learning rate falls along a cosine to a tenth over that many passes (the last epochs settle
    instead of jumping between solutions: the validation reward varied by a third between epochs without).
    ``voltage``: plus its weight times the mean squared voltage change of the error (`VoltageTerm`)."""
    obs, target = torch.as_tensor(observations), torch.as_tensor(actions)
    optimiser = torch.optim.Adam(actor.parameters(), lr=learning_rate)
    schedule = (torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=epochs, eta_min=learning_rate / 10)
                if epochs else None)  # fmt: skip

    def epoch() -> float:
        order = torch.randperm(len(obs), generator=generator)
        losses = []
        actor.train()
        for start in range(0, len(order), batch_size):
            index = order[start : start + batch_size]
            loss = masked_mse(actor, layout, obs[index], target[index])
            if voltage is not None:
                present = (obs[index][:, layout.block("steps_left")] > 0).to(obs.dtype)
                error_kw = ((actor(obs[index]) - target[index]) * present) @ voltage.port_kw
                change_pu = torch.einsum("bij,bj->bi", voltage.jacobians[index], error_kw)
                loss = loss + voltage.weight * (change_pu**2).sum(dim=1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
        if schedule is not None:
            schedule.step()
        actor.eval()
        return float(np.mean(losses))

    return optimiser, epoch


def _validate(
    actor: TanhActor, grid: feeders.Feeder, days: list[scenario.Scenario], *, reading: Reading | None, shield: bool
) -> dict[str, float]:
    """`train.validation_metrics` of the actor (handed the DSO's forecast, read as ``reading``, where it reads one)."""
    if reading is not None:
        assert isinstance(actor, ForecastPerChargerActor)
        policy = ForecastActorPolicy("pi_td3", actor, {}, grid.s_base_kva, reading)
        return validation_metrics(policy, grid, days, shield=shield)
    return validation_metrics(ActorPolicy("pi_td3", actor, {}), grid, days, shield=shield)


def command_line(args: ImitateArgs) -> str:
    """The command that reproduces a run, every option spelled out."""
    parts = ["python -m cpo_agent.algorithms.imitate"]
    for field in fields(args):
        value = getattr(args, field.name)
        flag = "--" + field.name.replace("_", "-")
        if value is None:
            continue
        parts.append(f"{flag} {' '.join(f'{v:g}' if isinstance(v, float) else str(v) for v in value)}"
                     if isinstance(value, tuple) else f"{flag} {value:g}" if isinstance(value, float)
                     else f"{flag} {value}")  # fmt: skip
    return " ".join(parts)


def _reading(args: ImitateArgs) -> Reading:
    """What of the forecast the actor reads."""
    return Reading.reaching(args.forecast_steps, args.forecast_total_steps)


def _actor(args: ImitateArgs, layout: ObservationLayout) -> tuple[TanhActor, PITD3Config]:
    """A fresh per-port actor (reading the forecast after eq. (14) with ``forecast``) and the config it is saved
    with."""
    config = PITD3Config(architecture="per_charger", hidden=args.hidden, port_width=args.port_width)
    if args.forecast:
        extra = _reading(args).count(layout)
        return ForecastPerChargerActor(layout, args.hidden, args.port_width, extra), config
    actor, _ = build_networks("per_charger", layout, args.hidden, args.port_width)
    return actor, config


def run(args: ImitateArgs) -> Path:
    """Demonstrate, fit, validate every epoch; the path of best.pt."""
    set_threads(1)
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    grid = feeders.load(args.feeder)
    observations, actions, teacher_rewards = demonstrations(args, grid)
    print(f"{len(observations)} demonstrated steps; the oracle's mean reward {np.mean(teacher_rewards):.1f}")
    validation_set = scenario.generate_many(
        grid, count=args.validation_scenarios, seed=VALIDATION_SEED, n_chargers=args.chargers,
        n_steps=args.n_steps, load_multiplier=args.load_multiplier,
    )  # fmt: skip
    layout = ObservationLayout(grid.n_buses, args.chargers)
    actor, config = _actor(args, layout)
    reading = _reading(args) if args.forecast else None
    if args.voltage_weight and args.dagger_from is not None:
        raise ValueError("--voltage-weight needs the oracle's operating points: not with --dagger-from")
    voltage = _voltage_term(args, grid, actions) if args.voltage_weight else None
    _, epoch = fit(actor, layout, observations, actions, batch_size=args.batch_size, epochs=args.epochs,
                   learning_rate=args.learning_rate, generator=generator, voltage=voltage)  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "evaluations.csv"
    with log.open("w", newline="") as handle:
        csv.writer(handle).writerow(["epoch", "loss", "wall_s", *(f"{m}{suffix}" for suffix in ("", "_shield")
                                                                  for m in VALIDATION_FIELDS)])  # fmt: skip
    best: tuple[bool, float] = (False, -np.inf)
    started = time.perf_counter()
    for index in range(args.epochs + 1):
        loss = epoch() if index else float("nan")  # epoch 0: the starting actor, for the log
        alone, shielded = (_validate(actor, grid, validation_set, reading=reading, shield=shield)
                           for shield in (False, True))  # fmt: skip
        wall_s = time.perf_counter() - started
        with log.open("a", newline="") as handle:
            csv.writer(handle).writerow([index, loss, round(wall_s, 1), *alone.values(), *shielded.values()])
        print(f"epoch {index}: loss {loss:.4f}, validation {alone['mean_reward']:.1f} at "
              f"{alone['user_satisfaction_pct']:.1f} %, shielded {shielded['mean_reward']:.1f} at "
              f"{shielded['user_satisfaction_pct']:.1f} %", flush=True)  # fmt: skip
        validation = shielded if args.select_on == "shield" else alone
        payload = _payload(args, config, grid, actor, {**alone, **{f"{k}_shield": v for k, v in shielded.items()}},
                           epoch=index, wall_s=wall_s, teacher_reward=float(np.mean(teacher_rewards)))  # fmt: skip
        meets = validation["user_satisfaction_pct"] >= args.min_satisfaction
        if (meets, validation["mean_reward"]) > best:
            best = (meets, validation["mean_reward"])
            checkpoints.save(args.out / "best.pt", payload)
        checkpoints.save(args.out / "last.pt", payload)
    return args.out / "best.pt"


def _voltage_term(args: ImitateArgs, grid: feeders.Feeder, actions: np.ndarray) -> VoltageTerm:
    """The sensitivities at every demonstrated step (the days again from their seeds: no solve is needed)."""
    days = _scenarios(args, grid)
    steps = np.cumsum([0] + [day.n_steps for day in days])
    jacobians = [
        voltage_jacobians(grid, day, actions[a:b]) for day, a, b in zip(days, steps[:-1], steps[1:], strict=True)
    ]
    port_kw = np.zeros((args.chargers, grid.n_buses), dtype=np.float32)
    port_kw[np.arange(args.chargers), days[0].charger_bus] = days[0].ev.max_charge_kw
    return VoltageTerm(torch.as_tensor(np.concatenate(jacobians)), torch.as_tensor(port_kw), args.voltage_weight)


def _payload(
    args: ImitateArgs, config: PITD3Config, grid: feeders.Feeder, actor: TanhActor, validation: dict[str, float],
    *, epoch: int, wall_s: float, teacher_reward: float,
) -> dict[str, Any]:  # fmt: skip
    """A checkpoint `checkpoints.load_actor_policy` reads as PI-TD3's actor, with how it was made."""
    layout, reading = ObservationLayout(grid.n_buses, args.chargers), _reading(args)
    return {
        "algo": "pi_td3",
        "config": asdict(config),
        "trained_by": "imitate",
        "args": {key: str(value) if isinstance(value, Path) else value for key, value in asdict(args).items()},
        "feeder": args.feeder,
        "n_buses": grid.n_buses,
        "n_chargers": args.chargers,
        "seed": args.seed,
        "load_multiplier": args.load_multiplier,
        "epoch": epoch,
        "training_time_s": wall_s,
        "validation": validation,
        "teacher_mean_reward": teacher_reward,
        "forecast_features": reading.count(layout) if args.forecast else 0,
        **(reading.to_payload() if args.forecast else {}),
        "command": command_line(args),
        "actor": actor.state_dict(),
    }


def main(argv: list[str] | None = None) -> None:
    """The command line: `ImitateArgs`, field by field (``--help`` lists them)."""
    run(tyro.cli(ImitateArgs, args=argv, prog="python -m cpo_agent.algorithms.imitate"))


if __name__ == "__main__":
    main()
