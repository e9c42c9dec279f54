"""Evaluate policies on held-out scenarios and print a Table-II-style table.

Run as ``python -m cpo_agent.algorithms.evaluate --policy cafap --policy no_charging --feeder 34bus --scenarios 50
--seed 1
--json out/eval.json`` (options: ``--chargers 150 --load-multiplier 1.0 --scenario-file PATH --plots DIR``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from cpo_agent.algorithms.departure_floor import DepartureFloor
from cpo_agent.algorithms.evaluation import Evaluation, evaluate_policy, markdown_table
from cpo_agent.algorithms.lookahead import DEFAULT_LOOKAHEAD, MAX_LOOKAHEAD
from cpo_agent.algorithms.plots import voltage_plots
from cpo_agent.algorithms.policies import Policy as PolicyType
from cpo_agent.algorithms.policies import is_planner
from cpo_agent.algorithms.registry import POLICY_NAMES, PolicyError, load_policy
from simulator.physics import feeders, scenario
from simulator.physics.layout import ObservationLayout
from simulator.physics.runtime import set_threads

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


Policy = Annotated[list[str], typer.Option(help=f"one of {', '.join(POLICY_NAMES)}; repeat for several")]
Feeder = Annotated[
    str, typer.Option(help="34bus, 123bus, simbench:<code> (simbench:1-LV-semiurb4--0-sw, …) or pandapower:<path.json>")
]
Scenarios = Annotated[int, typer.Option(help="number of scenarios drawn from --seed")]
Seed = Annotated[int, typer.Option(help="seed of the evaluation scenarios")]
Chargers = Annotated[int | None, typer.Option(help="ports (default 150 on 34bus, 500 on 123bus)")]
LoadMultiplier = Annotated[
    float | None, typer.Option(help="scales every bus load (default: the feeder's case, 1.0 on 34bus)")
]
ScenarioFile = Annotated[Path | None, typer.Option(help="frozen scenarios (.npz) instead of --seed")]
Checkpoints = Annotated[list[Path] | None, typer.Option(help="agent checkpoint(s), one per --policy")]
JsonPath = Annotated[Path | None, typer.Option("--json", help="write per-scenario metrics here")]
Plots = Annotated[Path | None, typer.Option(help="write voltage figures into this folder")]
BatchSize = Annotated[int, typer.Option(help="scenarios stepped together")]
Forecast = Annotated[
    str,
    typer.Option(
        help="mpc: persistence (what an operator can run), dso (the DSO's forecast of loads, PV and prices "
        "with its error model, simulator.physics.forecast) or perfect (the oracle MPC)"
    ),
]
MpcHorizon = Annotated[int, typer.Option(help="mpc: steps of the rolling window")]
Fleet = Annotated[
    str,
    typer.Option(help="homogeneous (the paper's 70 kWh, 22 kW EVs) or mixed (EV2Gym's V2G models by registrations)"),
]
Arrivals = Annotated[
    str,
    typer.Option(
        help="default (this project's session model) or elaadnl (the paper's: EV2Gym's spawner on ElaadNL "
        "public-charging statistics, simulator.physics.elaad)"
    ),
]
Prices = Annotated[
    str, typer.Option(help="rl-adn (the rl-adn package's series) or nl-day-ahead (Dutch day-ahead, as the paper)")
]
PriceYear = Annotated[
    int | None, typer.Option(help="nl-day-ahead: the same dates in this year (EV2Gym's configurations use 2022)")
]
Profiles = Annotated[
    str,
    typer.Option(
        help="generated (the rl-adn series mapped onto the grid), simbench (a simbench: grid's own year) or "
        "measured:<path> (a DSO's CSV or Parquet file, simulator.physics.measured)"
    ),
]
Days = Annotated[
    str | None,
    typer.Option(
        help="start days: a date, first:last, or train / validation / test (default: test with --profiles "
        "simbench, the whole series otherwise)"
    ),
]
Shield = Annotated[
    bool,
    typer.Option(
        help="also run every step-by-step policy through the voltage shield (rows <policy>+shield); a policy "
        "named NAME+shield is shielded alone"
    ),
]
ShieldLookahead = Annotated[
    float,
    typer.Option(
        help="the shield's look-ahead on the DSO's forecast a policy reads (cpo_agent.algorithms.lookahead): the "
        "weight of what the energy it moves is worth later; 0: each step alone",
        min=0.0,
        max=MAX_LOOKAHEAD,
    ),
]
ShieldForecastSteps = Annotated[
    int,
    typer.Option(
        help="an experiment: the shield of a forecast-reading policy handed this many steps of forecast, the policy "
        "its own steps of it (0: both the policy's own, as the agent does)",
        min=0,
        max=96,
    ),
]
ShieldForecast = Annotated[
    bool,
    typer.Option(
        help="hand the shield the DSO's forecast for a policy that reads none too (an experiment: the agent's shield "
        "looks ahead only on the forecast its policy waits for)"
    ),
]
DepartureFloorOption = Annotated[
    str | None,
    typer.Option(
        "--departure-floor",
        help="an experiment (cpo_agent.algorithms.departure_floor): every step-by-step policy's actions raised so "
        "that each EV can still reach its desired energy at full power; all: every EV, feasible: only those that "
        "still can (rows <policy>+floor)",
    ),
]
DepartureFloorMargin = Annotated[
    float, typer.Option(help="the departure floor starts this many steps earlier", min=0.0, max=96.0)
]
DepartureFloorInBand = Annotated[
    bool,
    typer.Option(
        help="the departure floor only on the rows whose floored setpoints keep this step's band by the exact power "
        "flow, the policy's own action elsewhere"
    ),
]


@app.command()
def main(
    policy: Policy,
    feeder: Feeder = "34bus",
    scenarios: Scenarios = 50,
    seed: Seed = 1,
    chargers: Chargers = None,
    load_multiplier: LoadMultiplier = None,
    scenario_file: ScenarioFile = None,
    checkpoint: Checkpoints = None,
    json_path: JsonPath = None,
    plots: Plots = None,
    batch_size: BatchSize = 50,
    forecast: Forecast = "persistence",
    mpc_horizon: MpcHorizon = 16,
    fleet: Fleet = "homogeneous",
    arrivals: Arrivals = "default",
    prices: Prices = "rl-adn",
    price_year: PriceYear = None,
    profiles: Profiles = "generated",
    days: Days = None,
    shield: Shield = False,
    shield_lookahead: ShieldLookahead = DEFAULT_LOOKAHEAD,
    shield_forecast: ShieldForecast = False,
    shield_forecast_steps: ShieldForecastSteps = 0,
    departure_floor: DepartureFloorOption = None,
    departure_floor_margin: DepartureFloorMargin = 0.0,
    departure_floor_in_band: DepartureFloorInBand = False,
) -> None:
    """Evaluate policies on held-out scenarios and print a Table-II-style table."""
    set_threads(1)
    try:
        grid = feeders.load(feeder)
    except feeders.FeederError as exc:
        raise typer.BadParameter(str(exc), param_hint="--feeder") from exc
    drawn = {"fleet": fleet, "arrivals": arrivals, "prices": prices, "price_year": price_year, "profiles": profiles,
             "days": days or ("test" if profiles == "simbench" else None)}  # fmt: skip
    evaluation_set, n_chargers, load_multiplier = scenarios_of(
        grid, scenario_file, count=scenarios, seed=seed, chargers=chargers, load_multiplier=load_multiplier, **drawn
    )
    evaluations = evaluate_all(
        policy, checkpoint, grid, evaluation_set, n_chargers, plots=plots is not None, forecast=forecast,
        horizon=mpc_horizon, batch_size=batch_size, shield=shield, lookahead=shield_lookahead,
        shield_forecast=shield_forecast, shield_forecast_steps=shield_forecast_steps,
        departure_floor=departure_floor, departure_floor_margin=departure_floor_margin,
        departure_floor_in_band=departure_floor_in_band,
    )  # fmt: skip
    source = f"file {scenario_file}" if scenario_file else f"seed {seed}"
    print(
        f"{feeder}, {n_chargers} chargers, {len(evaluation_set)} scenarios ({source}), load x{load_multiplier:g}; "
        f"{scenario.profiles_note(feeder, profiles)}\n"
    )
    print(markdown_table(evaluations))
    if json_path is not None:
        write_json(json_path, evaluations, feeder=feeder, seed=None if scenario_file else seed, chargers=n_chargers,
                   load_multiplier=load_multiplier, scenario_file=scenario_file)  # fmt: skip
    if plots is not None:
        for path in voltage_plots(evaluations, plots, feeder=feeder):
            print(f"wrote {path}")


def scenarios_of(
    grid: feeders.Feeder, scenario_file: Path | None, *, count: int, seed: int, chargers: int | None,
    load_multiplier: float | None, **drawn: Any,
) -> tuple[list[scenario.Scenario], int, float]:  # fmt: skip
    """The evaluation set (a frozen file, or ``count`` scenarios of ``seed``), its chargers and load level."""
    if scenario_file is not None:
        try:
            evaluation_set = scenario.load_scenarios(scenario_file)
        except scenario.ScenarioError as exc:
            raise typer.BadParameter(str(exc), param_hint="--scenario-file") from exc
        if not evaluation_set:
            raise typer.BadParameter("the scenario file holds no scenarios", param_hint="--scenario-file")
        return evaluation_set, evaluation_set[0].n_chargers, evaluation_set[0].load_multiplier
    if count < 1:
        raise typer.BadParameter("must be >= 1", param_hint="--scenarios")
    n_chargers = chargers or scenario.default_chargers(grid.name)
    level = load_multiplier if load_multiplier is not None else scenario.default_load_multiplier(grid.name)
    try:
        drawn_set = scenario.generate_many(
            grid, count=count, seed=seed, n_chargers=n_chargers, load_multiplier=level, **drawn
        )
    except (ValueError, scenario.ScenarioError) as exc:
        raise typer.BadParameter(str(exc)) from exc
    return drawn_set, n_chargers, level


def evaluate_all(
    policy: list[str], checkpoint: list[Path] | None, grid: feeders.Feeder, evaluation_set: list[scenario.Scenario],
    n_chargers: int, *, plots: bool, forecast: str, horizon: int, batch_size: int, shield: bool,
    lookahead: float = DEFAULT_LOOKAHEAD, shield_forecast: bool = False, shield_forecast_steps: int = 0,
    departure_floor: str | None = None, departure_floor_margin: float = 0.0, departure_floor_in_band: bool = False,
) -> list[Evaluation]:  # fmt: skip
    """Every requested policy on the set (with its +shield row where asked)."""
    checkpoints = list(checkpoint or [])
    if checkpoints and len(checkpoints) != len(policy):
        raise typer.BadParameter("give one --checkpoint per --policy, or none", param_hint="--checkpoint")
    evaluations = []
    for k, requested in enumerate(policy):
        name, shielded_only = requested.removesuffix("+shield"), requested.endswith("+shield")
        try:
            agent = load_policy(name, feeder=grid, n_chargers=n_chargers,
                                checkpoint=checkpoints[k] if checkpoints else None, forecast=forecast,
                                horizon=horizon)  # fmt: skip
        except PolicyError as exc:
            raise typer.BadParameter(str(exc), param_hint="--policy") from exc
        planner = is_planner(agent)
        if shielded_only and planner:
            raise typer.BadParameter(f"{name} plans whole scenarios; the shield is for step-by-step policies")
        if departure_floor is not None and not planner:
            feasible_only = {"all": False, "feasible": True}.get(departure_floor)
            agent = with_departure_floor(agent, grid, evaluation_set, feasible_only=feasible_only,
                                         margin_steps=departure_floor_margin,
                                         in_band=departure_floor_in_band)  # fmt: skip
        runs = [True] if shielded_only else ([False, True] if shield and not planner else [False])
        for shielded in runs:
            evaluations.append(evaluate_policy(
                agent, grid, evaluation_set, batch_size=batch_size, record_voltages=plots, show_progress=True,
                shield=shielded, shield_lookahead=lookahead, shield_forecast=shield_forecast,
                shield_forecast_steps=shield_forecast_steps,
            ))  # fmt: skip
    return evaluations


def with_departure_floor(
    agent: PolicyType, grid: feeders.Feeder, evaluation_set: list[scenario.Scenario], *, feasible_only: bool | None,
    margin_steps: float, in_band: bool = False,
) -> DepartureFloor:  # fmt: skip
    """``agent`` behind the departure floor of the set's EVs (the paper's homogeneous fleet only: the floor reads
    each EV's energy from its SoC, which needs the fleet's one capacity)."""
    if feasible_only is None:
        raise typer.BadParameter("all or feasible", param_hint="--departure-floor")
    first = evaluation_set[0]
    if not all(s.homogeneous for s in evaluation_set):
        raise typer.BadParameter("needs the homogeneous fleet", param_hint="--departure-floor")
    layout = ObservationLayout(grid.n_buses, first.n_chargers)
    return DepartureFloor(agent, layout, first.ev, step_minutes=first.step_minutes, margin_steps=margin_steps,
                          feasible_only=feasible_only, in_band=in_band)  # fmt: skip


def write_json(path: Path, evaluations: list[Evaluation], *, feeder: str, seed: int | None, chargers: int,
               load_multiplier: float, scenario_file: Path | None) -> None:  # fmt: skip
    """Per-scenario metrics of every row, with what made the set."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "feeder": feeder,
        "seed": seed,
        "chargers": chargers,
        "load_multiplier": load_multiplier,
        "scenario_file": str(scenario_file) if scenario_file else None,
        "policies": {
            e.policy: {"scenarios": e.scenarios} | ({"shield": e.shield} if e.shield else {}) for e in evaluations
        },
    }
    path.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"\nwrote {path}")


if __name__ == "__main__":
    app()
