"""The main job: start a zenoh router and the services (DSO feed, agent, CSMS gateway, simulator) locally, replay
one simulated day accelerated with the shipped PI-TD3 policy, then print the day's metrics next to CAFAP's and
No Charging's on the same day (evaluated offline) and write plots.

    python -m stack.launch                       # one day, as fast as the stack runs, chargers on OCPP
    python -m stack.launch --chargers-via zenoh  # the direct path: setpoints straight to the simulator
    python -m stack.launch --realtime            # 15 minutes per step, day after day, until Ctrl-C
    python -m stack.launch --external-charge-points 3,7 --step-seconds 2   # ports 3 and 7 left to real
                                                    # charge points: credentials in <out>/charge_points/<id>.json

While it runs: the live dashboard at http://127.0.0.1:8000/, the status API at /status (OpenAPI docs at /docs),
Prometheus metrics at /metrics (the agent), :9101/metrics (DSO feed), :9102/metrics (simulator) and
:9103/metrics (CSMS gateway); charge points connect to wss://127.0.0.1:9000/ocpp/<charge point id>.
"""

from __future__ import annotations

import inspect
import re
import signal
import threading
import time
import urllib.error
import urllib.request
from dataclasses import MISSING, dataclass, fields
from typing import Annotated, Any, get_type_hints

import numpy as np
import typer

from services.clock import REAL_TIME_STEP_SECONDS
from services.keys import ChargersVia
from services.records import Records, connect
from services.settings import INSECURE_WARNING
from stack.local import LocalStack, RestartPolicy, StackConfig, StackError, field_docs

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
EXTERNAL_STEP_SECONDS = 1.0
"""Default wall seconds per step when real charge points take part (``--external-charge-points``)."""


def parse_chargers(text: str) -> tuple[int, ...]:
    """``3,7`` -> (3, 7); a clear error for anything else."""
    if not text.strip():
        return ()
    try:
        return tuple(sorted({int(part) for part in text.split(",") if part.strip()}))
    except ValueError:
        raise typer.BadParameter(f"expected charger ids like 3,7, got {text!r}") from None


def wait_for_charge_points(metrics_url: str, charge_point_ids: list[str], *, timeout_s: float) -> list[str]:
    """Wait until the CSMS reports these charge points connected (its /metrics); returns those still missing."""
    deadline = time.monotonic() + timeout_s
    missing = list(charge_point_ids)
    while missing and time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(metrics_url, timeout=2) as response:
                text = response.read().decode()
            connected = set(
                re.findall(r'v2g_ocpp_charge_point_connected\{[^}]*charge_point="([^"]+)"[^}]*\} 1\.0', text)
            )
            missing = [cp for cp in charge_point_ids if cp not in connected]
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.5)
    return missing


def serve_supervisor_metrics(stack: LocalStack, port: int) -> Any:
    """``v2g_service_restarts_total{service}`` at http://127.0.0.1:PORT/metrics while the stack runs (0: none)."""
    if port == 0:
        return None
    from services.lifecycle import serve_metrics

    return serve_metrics(supervisor_registry(stack), host="127.0.0.1", port=port, setting="--supervisor-metrics-port")


def supervisor_registry(stack: LocalStack) -> Any:
    """The launcher's own metrics: the restarts of each service of ``stack``."""
    from prometheus_client import CollectorRegistry
    from prometheus_client.core import CounterMetricFamily

    class Restarts:
        def collect(self) -> Any:
            family = CounterMetricFamily("v2g_service_restarts", "Services the launcher restarted.", labels=["service"])
            for service in stack.config.services:
                family.add_metric([service], stack.supervision.counts().get(service, 0))
            yield family

    registry = CollectorRegistry()
    registry.register(Restarts())
    return registry


def online_evaluation(stack: LocalStack, summary: dict[str, Any], policy: str, decision_ms: float) -> Any:
    """The replayed day as a table row; its step time is the agent's mean decision time, as the offline rows'
    is the policy's (the day's wall time per step is printed above the table)."""
    from cpo_agent.algorithms.evaluation import Evaluation

    vm = np.load(stack.config.out / "vm_pu.npy")
    rows = [{**day, "step_time_s": decision_ms / 1000.0} for day in summary["days"]]
    via = "OCPP" if stack.config.chargers_via is ChargersVia.OCPP else "zenoh"
    return Evaluation(f"{policy} (online, {via})", rows, vm[:, None, :])


def compare_offline(stack: LocalStack, online: Any) -> str:
    from cpo_agent.algorithms.evaluation import evaluate_policy, markdown_table
    from cpo_agent.algorithms.plots import voltage_plots
    from cpo_agent.algorithms.registry import load_policy
    from simulator.physics.runtime import set_threads
    from simulator.physics.scenario_source import ScenarioSource
    from simulator.service.site_day import without_ports

    set_threads(1)
    source = ScenarioSource(**stack.config.stack_settings().replay_case())
    # The peers see the day the stack replayed: no scenario EV at the ports left to external charge points.
    day = without_ports(source.day(0), stack.config.external_charge_points)
    peers = [
        evaluate_policy(
            load_policy(name, feeder=source.feeder, n_chargers=day.n_chargers),
            source.feeder,
            [day],
            batch_size=1,
            record_voltages=True,
        )
        for name in ("cafap", "no_charging")
    ]
    plots = voltage_plots([online, *peers], stack.config.out, feeder=source.feeder.name)
    return markdown_table([online, *peers]) + "\n\nplots: " + ", ".join(str(p) for p in plots)


def records_line(url: str) -> str:
    """What the system of record holds after the day, and where."""
    engine = connect(url)
    try:
        records = Records(engine)
        sessions, decisions = records.sessions(), records.decisions()
    except Exception as error:  # the day is over either way: say what went wrong, do not hide the table
        return f"records: not readable at {engine.url} ({type(error).__name__})"
    finally:
        engine.dispose()
    ended = sum(s["status"] == "ended" for s in sessions)
    charged = sum(s["energy_charged_kwh"] for s in sessions)
    return (
        f"records: {len(sessions)} sessions ({ended} ended, {charged:.1f} kWh charged), {len(decisions)} decisions "
        f"in {engine.url.render_as_string(hide_password=True)}"
    )


class Interrupted(BaseException):
    """Ctrl-C or SIGTERM reached the launcher: whatever it waits for (the services' start, the external charge
    points, a paced day) ends at once, and leaving the stack's ``with`` block stops the services. A BaseException,
    as KeyboardInterrupt is, so that no ``except Exception`` on the way swallows it."""


def interrupt_on_signal(stop: threading.Event) -> None:
    """The first SIGINT or SIGTERM sets ``stop`` and raises `Interrupted` in the main thread, wherever it waits;
    later ones only set ``stop``, so that they do not cut the services' shutdown short."""

    def handler(signum: int, _frame: Any) -> None:
        first = not stop.is_set()
        stop.set()
        if first:
            raise Interrupted(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def await_external(stack: LocalStack, timeout_s: float) -> None:
    """Say where each external port's credentials are, then wait for those charge points to connect."""
    from cpo_agent.csms.config import CsmsSettings
    from services.charge_points import charge_point_id

    ids = [charge_point_id(c) for c in stack.config.external_charge_points]
    for charger, cp_id in zip(stack.config.external_charge_points, ids, strict=True):
        print(f"port {charger} waits for charge point {cp_id}: {stack.config.charge_points / f'{charger}.json'}")
    csms = stack.config.settings("csms")
    assert isinstance(csms, CsmsSettings)
    port = csms.metrics_port
    missing = wait_for_charge_points(f"http://127.0.0.1:{port}/metrics", ids, timeout_s=timeout_s)
    if missing:
        print(f"not connected after {timeout_s:.0f} s: {', '.join(missing)}; the day starts without them")


def fleet_report(stack: LocalStack, summary: dict[str, Any], fleet: list[dict[str, Any]], wall_s: float) -> str:
    """What a stack of many sites did: one line per site (its day's reward and what the agent decided there)."""
    lines = [f"replayed {len(fleet)} sites in {wall_s:.1f} s; service restarts {summary['restarts'] or 'none'}"]
    header = "| site | feeder | chargers | steps | missed setpoints | decisions | p99 decision [ms] | reward | "
    lines += [header + "satisfaction [%] | V.V. [p.u.] |", "|---" * 10 + "|"]
    for line in fleet:
        site = line["site"]
        day = summary["sites"][site]
        status = stack.get_json(f"/sites/{site}/status")
        rows = day["days"]
        reward = sum(r["total_reward"] for r in rows)
        satisfaction = sum(r["user_satisfaction_pct"] for r in rows) / max(len(rows), 1)
        violation = sum(r["voltage_violation_pu"] for r in rows)
        lines.append(
            f"| {site} | {line['feeder']} | {line['chargers']} | {day['steps']} | {day['missed_setpoints']} | "
            f"{status['decisions']} | {status['latency_ms']['p99_decision']:.1f} | {reward:.0f} | {satisfaction:.1f} "
            f"| {violation:.3f} |"
        )
    return "\n".join(lines)


DEFAULT = StackConfig()
"""The stack `make demo` runs."""


@dataclass(frozen=True)
class LaunchOptions:
    """What the launcher does around the stack: its pace until stopped, the /metrics ports of the services it
    starts, how it supervises them and waits for real charge points (the options that are not the stack's own
    configuration, `StackConfig`)."""

    realtime: bool = False
    """15 minutes per step, until stopped."""
    feed_metrics_port: int = 9101
    """DSO feed /metrics on 127.0.0.1 (0: none)."""
    simulator_metrics_port: int = 9102
    """Simulator /metrics on 127.0.0.1 (0: none)."""
    csms_metrics_port: int = 9103
    """CSMS gateway /metrics on 127.0.0.1 (0: none)."""
    restart_budget: int = 10
    """Restarts per service and day before a crash ends the stack (0: the first one does)."""
    supervisor_metrics_port: int = 9104
    """The supervisor's /metrics (v2g_service_restarts_total) on 127.0.0.1 (0: none)."""
    external_wait_s: float = 120.0
    """How long the day waits for the external charge points to connect."""


NOT_OPTIONS = frozenset({"extra", "days", "chargers_given"})
"""`StackConfig` fields the launcher sets itself: the per-service extras from its own options, one day (or
--realtime: until stopped), what --chargers said."""
LISTS = ("external_charge_points", "ocpp_versions")
"""Tuple fields, given as one comma-separated value (``3,7``; ``1.6,2.1``)."""
STEP_SECONDS_HELP = " (the default: 1 with external charge points)"


def option_parameters() -> list[inspect.Parameter]:
    """The launcher's options: every field of `StackConfig` (but `NOT_OPTIONS`) and of `LaunchOptions`, each with
    its type, default and the docstring under the field as its help (the way `cpo_agent.algorithms.train`
    builds its command line from its dataclasses)."""
    parameters = []
    for cls in (StackConfig, LaunchOptions):
        hints, docs = get_type_hints(cls), field_docs(cls)
        for item in fields(cls):
            if item.name in NOT_OPTIONS:
                continue
            kind: Any = hints[item.name]
            factory: Any = item.default_factory
            default = item.default if item.default is not MISSING else factory()
            help_text = docs[item.name]
            if item.name in LISTS:
                kind, default = str, joined(default)
            elif item.name == "step_seconds":  # None: the stack's default, or 1 s with external charge points
                kind, default, help_text = float | None, None, help_text + STEP_SECONDS_HELP
            option = typer.Option(help=help_text)
            parameters.append(inspect.Parameter(item.name, inspect.Parameter.KEYWORD_ONLY, default=default,
                                                annotation=Annotated[kind, option]))  # fmt: skip
    return parameters


def joined(values: tuple[Any, ...]) -> str:
    return ",".join(str(value) for value in values)


def parse_versions(text: str) -> tuple[str, ...]:
    """``1.6,2.1`` -> ("1.6", "2.1") (`StackConfig` checks which)."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def config_of(options: dict[str, Any]) -> tuple[StackConfig, LaunchOptions]:
    """The stack's configuration and the launcher's own options from the command line's values."""
    own = LaunchOptions(**{item.name: options[item.name] for item in fields(LaunchOptions)})
    given = {item.name: options[item.name] for item in fields(StackConfig) if item.name in options}
    external = given["external_charge_points"] = parse_chargers(given["external_charge_points"])
    given["ocpp_versions"] = parse_versions(given["ocpp_versions"])
    if external and own.csms_metrics_port == 0:
        raise typer.BadParameter("--external-charge-points needs the CSMS's /metrics (--csms-metrics-port)")
    # Hardware in the loop needs time to answer: a second per step unless told otherwise (the day takes 96 s).
    pace = given["step_seconds"]
    pace = pace if pace is not None else (EXTERNAL_STEP_SECONDS if external else DEFAULT.step_seconds)
    ocpp = ChargersVia(given["chargers_via"]) is ChargersVia.OCPP
    given |= {
        "step_seconds": REAL_TIME_STEP_SECONDS if own.realtime else pace,
        "days": 0 if own.realtime else DEFAULT.days,
        "extra": {
            "dso_feed": {"metrics_port": own.feed_metrics_port},
            "csms": {"metrics_port": own.csms_metrics_port} if ocpp else {},
            "simulator": {"metrics_port": own.simulator_metrics_port}
            | ({"setpoint_timeout_s": 60} if own.realtime else {}),
            "cpo_agent": {"feed_timeout_s": 30} if own.realtime else {},
        },
    }
    try:
        return StackConfig(**given), own
    except StackError as exc:
        raise typer.BadParameter(str(exc)) from None


def main(**options: Any) -> None:
    """Start the stack, replay the day (or run until stopped), print what it did."""
    config, own = config_of(options)
    stop = threading.Event()
    interrupt_on_signal(stop)
    try:
        report = run(config, own, stop)
        if report is not None:
            print(report)
    except Interrupted as stopped:
        # The with block has stopped every service (each within its own exit deadline) on the way out.
        print(f"stopped by {stopped}")
        raise typer.Exit(130 if str(stopped) == "SIGINT" else 143) from None
    except StackError as exc:
        typer.echo(f"error: {exc}", err=True)
        option = re.search(r"\(launcher: (--[a-z-]+)\)", str(exc))
        if option:  # the same option through make
            typer.echo(f'with make: make demo ARGS="{option[1]} <another port>"', err=True)
        raise typer.Exit(1) from None


main.__signature__ = inspect.Signature(option_parameters(), return_annotation=None)  # type: ignore[attr-defined]
main.__annotations__ = {p.name: p.annotation for p in inspect.signature(main).parameters.values()}
app.command()(main)


def run(config: StackConfig, own: LaunchOptions, stop: threading.Event) -> str | None:
    """The stack up, its day replayed (or run until ``stop``); what to print at the end (None: nothing more)."""
    restarts = RestartPolicy(budget_per_day=own.restart_budget) if own.restart_budget > 0 else None
    with LocalStack(config, restart=restarts) as stack:
        serve_supervisor_metrics(stack, own.supervisor_metrics_port)  # a daemon thread, gone with the launcher
        if config.external_charge_points:
            stack.start_all(before_simulator=lambda: await_external(stack, own.external_wait_s))
        else:
            stack.start_all()
        if config.insecure:
            typer.echo(f"WARNING: {INSECURE_WARNING}", err=True)
        link = "plain TCP (insecure)" if config.insecure else f"mutual TLS, certificates in {stack.config.certs}"
        print(f"stack up ({link}); dashboard {stack.url('/')}, status API {stack.url('/status')}, logs in {config.out}")
        print(
            f"API tokens (one per role: operator, dso, viewer; send Authorization: Bearer <token>) in "
            f"{config.api_tokens}/<role>.token"
        )
        if config.chargers_via is ChargersVia.OCPP:
            csms = f"{stack.config.csms_url}/<charge point id>"
            print(f"CSMS (OCPP 1.6/2.0.1/2.1) at {csms}, /metrics on :{own.csms_metrics_port}")
        started = time.monotonic()
        if own.realtime:
            while not stop.wait(1.0):  # a signal raises Interrupted out of the wait
                stack.supervise()
            return None
        summary = stack.wait_simulator(timeout_s=3600)
        wall_s = time.monotonic() - started
        status = stack.get_json("/status")
        if stack.config.many_sites:
            return fleet_report(stack, summary, stack.get_json("/sites"), wall_s)
    return day_report(stack, summary, status, wall_s)


def day_report(stack: LocalStack, summary: dict[str, Any], status: dict[str, Any], wall_s: float) -> str:
    """The day's line, the records' line, and the online row beside CAFAP's and No Charging's."""
    latency = status["latency_ms"]
    lines = [
        f"replayed {summary['steps']} steps in {wall_s:.1f} s ({wall_s / max(summary['steps'], 1):.3f} s per "
        f"step); steps without setpoints: {summary['missed_setpoints']}; agent decisions {status['decisions']}, "
        f"decision time mean {latency['mean_decision']:.2f} ms, p99 {latency['p99_decision']:.2f} ms; "
        f"rejected messages {status['rejected_total']}; service restarts {summary['restarts'] or 'none'}"
    ]
    if stack.config.records_url is not None:
        lines.append(records_line(stack.config.records_url))
    print("\n".join(lines))  # before the offline evaluation, which takes a while
    floored = "+floor" if (status.get("shield") or {}).get("floor_margin_steps") is not None else ""
    deciding = status["policy"]["name"] + (floored + "+shield") * stack.config.shield  # the agent's own (mpc_dso)
    if stack.config.openadr:  # the DSO's limits (limits only: each EV flat to its target, no policy, no shield)
        label = f"{stack.config.vtn_limits} limits, OpenADR 3"
        deciding = f"limits_only ({label})" if stack.config.dso_interface == "openadr3" else f"{deciding} ({label})"
        dso = status.get("dso") or {}
        lines.append(f"DSO limits: {dso.get('capped_steps')} steps cut to them, {dso.get('exceeded_steps')} measured "
                     f"over, {dso.get('safe_mode_steps')} in safe mode; /dso/compliance has every step")  # fmt: skip
        print(lines[-1])
    online = online_evaluation(stack, summary, deciding, latency["mean_decision"])
    return compare_offline(stack, online)


if __name__ == "__main__":
    app()
