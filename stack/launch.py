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

import re
import signal
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Annotated, Any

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
    from prometheus_client import CollectorRegistry
    from prometheus_client.core import CounterMetricFamily

    from services.lifecycle import serve_metrics

    class Restarts:
        def collect(self) -> Any:
            family = CounterMetricFamily("v2g_service_restarts", "Services the launcher restarted.", labels=["service"])
            for service in stack.config.services:
                family.add_metric([service], stack.supervision.counts().get(service, 0))
            yield family

    registry = CollectorRegistry()
    registry.register(Restarts())
    return serve_metrics(registry, host="127.0.0.1", port=port, setting="--supervisor-metrics-port")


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
"""The stack `make demo` runs: every option below that is a `StackConfig` field takes its default from here."""
HELP = field_docs(StackConfig)


def joined(values: tuple[Any, ...]) -> str:
    return ",".join(str(value) for value in values)


@app.command()
def main(
    out: Annotated[Path, typer.Option(help=HELP["out"])] = DEFAULT.out,
    feeder: Annotated[str, typer.Option(help=HELP["feeder"])] = DEFAULT.feeder,
    chargers: Annotated[int, typer.Option(help=HELP["chargers"])] = 0,  # the feeder's default, resolved by StackConfig
    seed: Annotated[int, typer.Option(help=HELP["seed"])] = DEFAULT.seed,
    scenario_index: Annotated[int | None, typer.Option(help=HELP["scenario_index"])] = DEFAULT.scenario_index,
    steps: Annotated[int, typer.Option(help=HELP["steps"])] = DEFAULT.steps,
    scenario_file: Annotated[Path | None, typer.Option(help=HELP["scenario_file"])] = DEFAULT.scenario_file,
    policy: Annotated[str, typer.Option(help=HELP["policy"])] = DEFAULT.policy,
    forecast: Annotated[str, typer.Option(help=HELP["forecast"])] = DEFAULT.forecast,
    forecast_error: Annotated[float, typer.Option(help=HELP["forecast_error"])] = DEFAULT.forecast_error,
    checkpoint: Annotated[Path | None, typer.Option(help=HELP["checkpoint"])] = DEFAULT.checkpoint,
    step_seconds: Annotated[
        float | None, typer.Option(help=HELP["step_seconds"] + " (the default: 1 with external charge points)")
    ] = None,
    realtime: Annotated[bool, typer.Option(help="15 minutes per step, until stopped")] = False,
    router_port: Annotated[int, typer.Option(help=HELP["router_port"])] = DEFAULT.router_port,
    http_port: Annotated[int, typer.Option(help=HELP["http_port"])] = DEFAULT.http_port,
    certs: Annotated[Path | None, typer.Option(help=HELP["certs"])] = DEFAULT.certs,
    insecure: Annotated[bool, typer.Option(help=HELP["insecure"])] = DEFAULT.insecure,
    feed_metrics_port: Annotated[int, typer.Option(help="DSO feed /metrics on 127.0.0.1 (0: none)")] = 9101,
    simulator_metrics_port: Annotated[int, typer.Option(help="simulator /metrics on 127.0.0.1 (0: none)")] = 9102,
    chargers_via: Annotated[ChargersVia, typer.Option(help=HELP["chargers_via"])] = DEFAULT.chargers_via,
    csms_port: Annotated[int, typer.Option(help=HELP["csms_port"])] = DEFAULT.csms_port,
    csms_metrics_port: Annotated[int, typer.Option(help="CSMS gateway /metrics on 127.0.0.1 (0: none)")] = 9103,
    external_charge_points: Annotated[str, typer.Option(help=HELP["external_charge_points"])] = joined(
        DEFAULT.external_charge_points
    ),
    fleet: Annotated[str, typer.Option(help=HELP["fleet"])] = DEFAULT.fleet,
    profiles: Annotated[str, typer.Option(help=HELP["profiles"])] = DEFAULT.profiles,
    ocpp_versions: Annotated[str, typer.Option(help=HELP["ocpp_versions"])] = joined(DEFAULT.ocpp_versions),
    restart_budget: Annotated[
        int, typer.Option(help="restarts per service and day before a crash ends the stack (0: the first one does)")
    ] = 10,
    supervisor_metrics_port: Annotated[
        int, typer.Option(help="the supervisor's /metrics (v2g_service_restarts_total) on 127.0.0.1 (0: none)")
    ] = 9104,
    database_url: Annotated[str | None, typer.Option(help=HELP["database_url"])] = DEFAULT.database_url,
    records: Annotated[bool, typer.Option(help=HELP["records"])] = DEFAULT.records,
    shield: Annotated[bool, typer.Option(help=HELP["shield"])] = DEFAULT.shield,
    sites: Annotated[str | None, typer.Option(help=HELP["sites"])] = DEFAULT.sites,
    standby_agent: Annotated[bool, typer.Option(help=HELP["standby_agent"])] = DEFAULT.standby_agent,
    routers: Annotated[int, typer.Option(help=HELP["routers"])] = DEFAULT.routers,
    external_wait_s: Annotated[
        float, typer.Option(help="how long the day waits for the external charge points to connect")
    ] = 120.0,
) -> None:
    if forecast not in ("persistence", "dso"):
        raise typer.BadParameter(f"--forecast must be persistence or dso, got {forecast!r}")
    if fleet not in ("homogeneous", "mixed"):
        raise typer.BadParameter(f"--fleet must be homogeneous or mixed, got {fleet!r}")
    if profiles not in ("auto", "generated", "simbench") and not profiles.startswith("measured:"):
        raise typer.BadParameter(f"--profiles must be auto, generated, simbench or measured:<path>, got {profiles!r}")
    external = parse_chargers(external_charge_points)
    versions = tuple(part.strip() for part in ocpp_versions.split(",") if part.strip())
    if not versions or not set(versions) <= {"1.6", "2.0.1", "2.1"}:
        raise typer.BadParameter(f"--ocpp-versions takes some of 1.6, 2.0.1, 2.1, got {ocpp_versions!r}")
    if external and chargers_via is not ChargersVia.OCPP:
        raise typer.BadParameter("--external-charge-points needs --chargers-via ocpp")
    if external and csms_metrics_port == 0:
        raise typer.BadParameter("--external-charge-points needs the CSMS's /metrics (--csms-metrics-port)")
    # Hardware in the loop needs time to answer: a second per step unless told otherwise (the day takes 96 s).
    pace = step_seconds if step_seconds is not None else (EXTERNAL_STEP_SECONDS if external else DEFAULT.step_seconds)
    try:
        config = StackConfig(
            out=out,
            feeder=feeder,
            chargers=chargers,
            seed=seed,
            scenario_index=scenario_index,
            steps=steps,
            scenario_file=scenario_file,
            policy=policy,
            forecast=forecast,
            forecast_error=forecast_error,
            checkpoint=checkpoint,
            step_seconds=REAL_TIME_STEP_SECONDS if realtime else pace,
            days=0 if realtime else DEFAULT.days,
            router_port=router_port,
            http_port=http_port,
            certs=certs,
            insecure=insecure,
            chargers_via=chargers_via,
            csms_port=csms_port,
            external_charge_points=external,
            ocpp_versions=versions,
            fleet=fleet,
            profiles=profiles,
            records=records,
            shield=shield,
            database_url=database_url,
            extra={
                "dso_feed": {"metrics_port": feed_metrics_port},
                "csms": {"metrics_port": csms_metrics_port} if chargers_via is ChargersVia.OCPP else {},
                "simulator": {"metrics_port": simulator_metrics_port}
                | ({"setpoint_timeout_s": 60} if realtime else {}),
                "cpo_agent": {"feed_timeout_s": 30} if realtime else {},
            },
            sites=sites,
            standby_agent=standby_agent,
            routers=routers,
        )
    except StackError as exc:
        raise typer.BadParameter(str(exc)) from None
    stop = threading.Event()
    interrupt_on_signal(stop)
    restarts = RestartPolicy(budget_per_day=restart_budget) if restart_budget > 0 else None
    try:
        with LocalStack(config, restart=restarts) as stack:
            serve_supervisor_metrics(stack, supervisor_metrics_port)  # a daemon thread, gone with the launcher
            if external:
                stack.start_all(before_simulator=lambda: await_external(stack, external_wait_s))
            else:
                stack.start_all()
            if insecure:
                typer.echo(f"WARNING: {INSECURE_WARNING}", err=True)
            link = "plain TCP (insecure)" if insecure else f"mutual TLS, certificates in {stack.config.certs}"
            print(f"stack up ({link}); dashboard {stack.url('/')}, status API {stack.url('/status')}, logs in {out}")
            if chargers_via is ChargersVia.OCPP:
                csms = f"{stack.config.csms_url}/<charge point id>"
                print(f"CSMS (OCPP 1.6/2.0.1/2.1) at {csms}, /metrics on :{csms_metrics_port}")
            started = time.monotonic()
            if realtime:
                while not stop.wait(1.0):  # a signal raises Interrupted out of the wait
                    stack.supervise()
                return
            summary = stack.wait_simulator(timeout_s=3600)
            wall_s = time.monotonic() - started
            status = stack.get_json("/status")
            if stack.config.many_sites:
                print(fleet_report(stack, summary, stack.get_json("/sites"), wall_s))
                return
        latency = status["latency_ms"]
        print(
            f"replayed {summary['steps']} steps in {wall_s:.1f} s ({wall_s / max(summary['steps'], 1):.3f} s per "
            f"step); steps without setpoints: {summary['missed_setpoints']}; agent decisions {status['decisions']}, "
            f"decision time mean {latency['mean_decision']:.2f} ms, p99 {latency['p99_decision']:.2f} ms; "
            f"rejected messages {status['rejected_total']}; service restarts {summary['restarts'] or 'none'}"
        )
        if stack.config.records_url is not None:
            print(records_line(stack.config.records_url))
        deciding = status["policy"]["name"] + "+shield" * shield  # the agent's own name (mpc on dso: mpc_dso)
        online = online_evaluation(stack, summary, deciding, latency["mean_decision"])
        print(compare_offline(stack, online))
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


if __name__ == "__main__":
    app()
