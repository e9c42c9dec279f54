"""The local stack as real processes: a zenoh router and the services (the CSMS gateway on the OCPP path), each
started with the same command as its container in ``deploy/docker-compose.yml`` (`SERVICE_COMMANDS`), configured
by environment.

What runs and how each service is configured is `stack.config.StackConfig` (re-exported here).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

from cpo_agent.service.listening import loopback
from services import certs, charge_points, lifecycle
from services.keys import ChargersVia
from services.ownership import write_private
from services.records import connect, ensure_schema
from services.zenoh_session import TlsFiles, ZenohSession

from . import dso, openadr
from .config import (
    DEMO_SCENARIO_INDEX,
    SERVICE_SETTINGS,
    START_ORDER,
    StackConfig,
    StackError,
    service_of,
    settings_environment,
)
from .fields import field_docs

SERVICE_COMMANDS: dict[str, list[str]] = {
    "router": ["python", "-m", "services.router"],
    "dso_feed": ["python", "-m", "dso_feed"],
    "cpo_agent": ["python", "-m", "cpo_agent.service"],
    "simulator": ["python", "-m", "simulator.service"],
    "csms": ["python", "-m", "cpo_agent.csms"],
    "vtn": ["python", "-m", "dso_feed.vtn"],
}
RESULT_FILES = (
    "*.log", "summary.json", "csms_summary.json", "power_kw.npy", "vm_pu.npy", "voltage_*.png", "records.sqlite*",
    "simulator_state*",
)  # fmt: skip
"""What a stack run writes into its folder (removed when the next one starts there)."""


@dataclass(frozen=True)
class RestartPolicy:
    """How `LocalStack.supervise` restarts a service that died."""

    first_backoff_s: float = 0.5
    """Wait before the first restart; doubled for each further one, up to ``max_backoff_s``."""
    max_backoff_s: float = 10.0
    budget_per_day: int = 10
    """Restarts of one service within 24 h of wall time; one more ends the stack (`StackError`)."""
    healthy_after_s: float = 60.0
    """A service up this long counts as recovered: its next restart waits ``first_backoff_s`` again."""


@dataclass
class Supervision:
    """What the supervisor did: restarts per service (with their times), the pending ones."""

    restarts: dict[str, list[float]] = field(default_factory=dict)
    """Wall times (time.time()) of each service's restarts."""
    backoff_s: dict[str, float] = field(default_factory=dict)
    due: dict[str, tuple[float, int | None]] = field(default_factory=dict)
    """Service -> (time.monotonic() of its restart, the exit code it died with)."""
    started_at: dict[str, float] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        return {service: len(times) for service, times in self.restarts.items()}


class LocalStack:
    """Start, stop, kill and restart the services; always stops everything on exit. With ``supervise`` on (the
    launcher's default), a service that dies is restarted (`RestartPolicy`) instead of ending the day."""

    def __init__(self, config: StackConfig, *, restart: RestartPolicy | None = None) -> None:
        self.config = config
        self.restart_policy = restart
        """None: a service that dies ends the stack (`check_running` raises), as the tests expect by default."""
        self.supervision = Supervision()
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self.exit_status: dict[str, int] = {}
        """How each service stopped by `stop` exited (0; `services.lifecycle.EXIT_FORCED` past its deadline)."""
        self._logs: dict[str, IO[bytes]] = {}
        self._sessions: list[ZenohSession] = []
        self.prepared = False
        self.api_tokens: dict[str, str] = {}
        """The run's API token of each role (`cpo_agent.service.auth`), once prepared."""
        self.published: dict[str, Any] = {}
        self._republished_at = 0
        """What the DSO published on its VTN (--dso-interface openadr3): program, and per site its events."""

    def prepare(self) -> None:
        """The run's folder, once, before the first service starts (`__enter__`, or `start`): stale results
        removed, a fresh certificate set unless the config names one (the config then names it), the OCPP
        credentials of every port. Making a `LocalStack` touches no disk."""
        if self.prepared:
            return
        self.prepared = True
        config = self.config
        config.out.mkdir(parents=True, exist_ok=True)
        for stale in RESULT_FILES:  # a rerun into the same folder starts from clean result files
            for path in config.out.glob(stale):
                path.unlink()
        shutil.rmtree(config.out / "sites", ignore_errors=True)
        shutil.rmtree(config.out / "cpo_agent_spool", ignore_errors=True)  # the steps of an older run, not this one's
        self.api_tokens = issue_api_tokens(config.api_tokens)
        if config.many_sites:
            for spec in config.site_specs:
                config.site_out(spec.site).mkdir(parents=True)
        if config.certs is None and not config.insecure:
            fresh = config.out / "certs"
            shutil.rmtree(fresh, ignore_errors=True)  # a fresh CA and set per run: nothing of an older run is trusted
            names = [*certs.ALL_IDENTITIES]
            if config.many_sites:  # each site's simulator its own identity (the ACL keeps it to its site)
                names += [certs.site_identity("simulator", spec.site) for spec in config.site_specs]
            config = self.config = replace(config, certs=certs.issue(fresh, names).folder)
        if config.openadr:
            sites = [spec.site for spec in config.site_specs]
            openadr.prepare(config.openadr_folder, sites=sites, vtn_url=config.vtn_url, insecure=config.insecure)
        if config.chargers_via is not ChargersVia.OCPP:
            return
        ca_file = None if config.insecure or config.certs is None else certs.CertificateSet(config.certs).ocpp_ca
        if config.many_sites:  # ids unique across the sites the one CSMS serves
            for spec in config.site_specs:
                charge_points.issue(
                    config.site_charge_points(spec.site), range(spec.chargers), url=config.csms_url,
                    ca_file=ca_file, prefix=f"{spec.site.upper()}-",
                )  # fmt: skip
        else:
            charge_points.issue(config.charge_points, range(config.chargers), external=config.external_charge_points,
                                url=config.csms_url, ca_file=ca_file)  # fmt: skip

    def republish(self, step: int) -> bool:
        """With --vtn-republish-steps: the DSO's limits from its forecast made at ``step`` (`stack.openadr`)."""
        if step <= self._republished_at or not dso.republish(self.config, self.published, step):
            return False
        self._republished_at = step
        return True

    def __enter__(self) -> LocalStack:
        self.prepare()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start(self, service: str) -> None:
        self.prepare()
        self.supervision.started_at.setdefault(service, time.monotonic())
        command = [sys.executable, *SERVICE_COMMANDS[service_of(service)][1:]]
        environment = self.config.environment(service)
        # Logs are the operator's, readable by the owner only (0600), like the keys and credentials beside them.
        log = self._logs.get(service) or os.fdopen(
            os.open(self.config.out / f"{service}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600), "ab"
        )
        self._logs[service] = log
        self.processes[service] = subprocess.Popen(
            command,
            env=environment,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=Path(__file__).resolve().parent.parent,
        )

    def start_all(self, *, health_timeout_s: float = 120.0, before_simulator: Callable[[], None] | None = None) -> None:
        routers = self.config.processes_of("router")
        for router in routers:
            self.start(router)
        time.sleep(0.5)
        for router in routers:
            self.check_running(router)  # e.g. its port is taken: say so now, not after the health timeout
        self.start_all_after_router(health_timeout_s=health_timeout_s, before_simulator=before_simulator)

    def start_all_after_router(
        self, *, health_timeout_s: float = 120.0, before_simulator: Callable[[], None] | None = None
    ) -> None:
        """Start the services (the router is up), the simulator once the agent answers /health (and after
        ``before_simulator``, e.g. waiting for external charge points). The records database is migrated first,
        once (services that start together would otherwise race to create its tables)."""
        url = self.config.records_url
        if url is not None:
            engine = connect(url)
            try:
                ensure_schema(engine)
            except Exception as error:  # the services degrade loudly and queue their facts until it is back
                print(f"WARNING: records database {engine.url} not ready: {error}", file=sys.stderr)
            finally:
                engine.dispose()
        waiting = before_simulator
        for service in self.config.services:
            if service_of(service) == "router":
                continue
            if service_of(service) == "simulator" and waiting is not None:
                waiting()  # once, before the first simulator: a many-site stack's are simulator@site1, @site2, ...
                waiting = None
            self.start(service)
            if service == "cpo_agent":
                self.wait_healthy(timeout_s=health_timeout_s)
            if service == "csms":
                self.wait_listening("csms", self.config.csms_port, timeout_s=health_timeout_s)
            if service == "vtn":
                self.wait_listening("vtn", self.config.vtn_port, timeout_s=health_timeout_s)
                if not self.published:  # the DSO's program and limits, once per run (a restarted VTN keeps them)
                    self.published = dso.publish_limits(self.config)

    def stop(
        self, service: str, *, sig: int = signal.SIGTERM, timeout_s: float = 2 * lifecycle.SHUTDOWN_DEADLINE_S
    ) -> float:
        """Signal a service and wait for it; returns how long it took to exit (kills it past the timeout: twice the
        services' own exit deadline). Its exit status is kept in ``exit_status``."""
        process = self.processes.pop(service, None)
        if process is None or process.poll() is not None:
            return 0.0
        started = time.monotonic()
        process.send_signal(sig)
        try:
            self.exit_status[service] = process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            name = signal.Signals(sig).name
            raise StackError(f"{service} did not exit within {timeout_s:.0f} s of {name}") from None
        return time.monotonic() - started

    def kill(self, service: str) -> None:
        process = self.processes.pop(service)
        process.kill()
        process.wait()

    def enter_session(self, identity: str | None = "simulator") -> ZenohSession:
        """A client session of the caller's own on this stack's router as ``identity`` (its certificate; None:
        none), closed with the stack. Start the router first: opening waits for it."""
        tls = None
        if not self.config.insecure and identity is not None:
            assert self.config.certs is not None
            tls = TlsFiles.of(self.config.certs, identity)
        session = ZenohSession(self.config.router_endpoint, tls=tls).__enter__()
        self._sessions.append(session)
        return session

    def stop_all(self) -> dict[str, float]:
        for session in self._sessions:
            session.close()
        self._sessions.clear()
        times: dict[str, float] = {}
        errors = []
        for service in reversed(self.config.services):
            try:
                times[service] = self.stop(service)
            except StackError as exc:
                errors.append(str(exc))
        for log in self._logs.values():
            log.close()
        self._logs.clear()
        if errors:
            raise StackError("; ".join(errors))
        return times

    @property
    def api_tls(self) -> bool:
        """Whether the agent's API is served over HTTPS (it listens beyond loopback with certificates)."""
        return not (self.config.insecure or loopback(self.config.http_host))

    def url(self, path: str, *, port: int | None = None) -> str:
        """The agent's API at ``path``, reached over loopback (``port``: another agent's, the standby's)."""
        scheme = "https" if self.api_tls else "http"
        return f"{scheme}://127.0.0.1:{port or self.config.http_port}{path}"

    def api_context(self) -> ssl.SSLContext | None:
        """What a client of the API trusts: the run's CA when it is served over HTTPS."""
        if not self.api_tls:
            return None
        assert self.config.certs is not None
        return ssl.create_default_context(cafile=str(certs.CertificateSet(self.config.certs).ca))

    def get_json(self, path: str, *, timeout_s: float = 2.0, role: str = "operator", port: int | None = None) -> Any:
        """GET the agent's API as ``role`` (its token of this run); ``port``: another agent's (the standby's)."""
        request = urllib.request.Request(
            self.url(path, port=port), headers={"Authorization": f"Bearer {self.api_tokens[role]}"}
        )
        with urllib.request.urlopen(request, timeout=timeout_s, context=self.api_context()) as response:
            return json.loads(response.read())

    def wait_healthy(self, *, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for service in list(self.processes):
                self.check_running(service)
            try:
                if self.get_json("/health").get("status") in ("ok", "degraded"):  # degraded: no chargers yet
                    return
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(0.2)
        raise StackError(f"the agent's /health did not answer within {timeout_s:.0f} s; see {self.config.out}")

    def wait_listening(self, service: str, port: int, *, timeout_s: float) -> None:
        """Wait until ``service`` accepts connections on ``port`` (e.g. the CSMS's OCPP websocket server)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.check_running(service)
            with socket.socket() as probe:
                probe.settimeout(0.5)
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    return
            time.sleep(0.2)
        raise StackError(f"{service} is not listening on port {port} after {timeout_s:.0f} s; see {self.config.out}")

    def check_running(self, service: str) -> None:
        process = self.processes.get(service)
        if process is not None and process.poll() not in (None, 0):
            log = (self.config.out / f"{service}.log").read_text(errors="replace").strip().splitlines()
            raise StackError(f"{service} exited with code {process.returncode}: {log[-1] if log else 'no output'}")

    def supervise(self) -> None:
        """One round of supervision: restart every service that died, once its back-off has passed (each
        restart printed and counted); without a `RestartPolicy`, `check_running` instead. `StackError` once a
        service has used up its budget for the day. The simulator ending with code 0 has finished its days."""
        if self.restart_policy is None:
            for service in list(self.processes):
                self.check_running(service)
            return
        policy, state, now = self.restart_policy, self.supervision, time.monotonic()
        for service, process in list(self.processes.items()):
            code = process.poll()
            if code is None or (service_of(service) == "simulator" and code == 0) or service in state.due:
                continue
            up_s = now - state.started_at.get(service, now)
            backoff = policy.first_backoff_s if up_s >= policy.healthy_after_s else state.backoff_s.get(
                service, policy.first_backoff_s
            )  # fmt: skip
            day = [t for t in state.restarts.get(service, []) if time.time() - t < 86_400]
            if len(day) >= policy.budget_per_day:
                raise StackError(
                    f"{service} died (exit code {code}) after {len(day)} restarts within 24 h: its restart budget "
                    f"({policy.budget_per_day}) is used up; see {self.config.out / (service + '.log')}"
                )
            state.due[service] = (now + backoff, code)
            state.backoff_s[service] = min(backoff * 2, policy.max_backoff_s)
        for service, (at, code) in list(state.due.items()):
            if now < at:
                continue
            del state.due[service]
            state.restarts.setdefault(service, []).append(time.time())
            state.started_at[service] = time.monotonic()
            self.start(service)
            used, budget = len(state.restarts[service]), policy.budget_per_day
            print(f"supervisor: {service} died (exit code {code}); restarted ({used} of {budget} today)", flush=True)

    def wait_simulator(self, *, timeout_s: float) -> dict[str, Any]:
        """Wait for the simulator(s) to finish their days (supervising the services meanwhile); returns the
        summary (of many sites: ``{"sites": {site: summary}}``)."""
        deadline = time.monotonic() + timeout_s
        simulators = self.config.processes_of("simulator")
        while True:
            if all(name in self.processes and self.processes[name].poll() == 0 for name in simulators):
                break
            self.supervise()
            if self.config.openadr and self.config.vtn_republish_steps:
                self.republish(self.simulated_step())
            if time.monotonic() > deadline:
                raise StackError(f"the simulator did not finish within {timeout_s:.0f} s")
            time.sleep(0.2)
        for name in simulators:
            self.processes.pop(name)
        return self.summary() | {"restarts": self.supervision.counts()}

    def simulated_step(self) -> int:
        """The step the agent decided last (-1 before the first, or while its API does not answer)."""
        try:
            return int(self.get_json("/status").get("step", -1))
        except (urllib.error.URLError, ConnectionError, TimeoutError, ValueError):
            return -1

    def summary(self) -> dict[str, Any]:
        if self.config.many_sites:
            sites = [spec.site for spec in self.config.site_specs]
            return {"sites": {s: json.loads((self.config.site_out(s) / "summary.json").read_text()) for s in sites}}
        summary: dict[str, Any] = json.loads((self.config.out / "summary.json").read_text())
        return summary


def issue_api_tokens(folder: Path) -> dict[str, str]:
    """A fresh token per role for this run: ``folder/tokens.json`` (hashed) and ``folder/<role>.token``
    (owner-only: what a script sends as ``Authorization: Bearer``)."""
    from cpo_agent.service import auth

    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    os.chmod(folder, 0o700)
    tokens: dict[str, str] = {}
    for role in auth.ROLES:
        tokens[role] = auth.issue(folder / "tokens.json", role, name=f"{role} (launcher)")
        write_private(folder / f"{role}.token", tokens[role] + "\n")
    return tokens


__all__ = [
    "DEMO_SCENARIO_INDEX",
    "RESULT_FILES",
    "SERVICE_COMMANDS",
    "SERVICE_SETTINGS",
    "START_ORDER",
    "LocalStack",
    "RestartPolicy",
    "StackConfig",
    "StackError",
    "Supervision",
    "field_docs",
    "issue_api_tokens",
    "service_of",
    "settings_environment",
]
