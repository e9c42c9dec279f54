"""The agent as the CPO's OpenADR 3 VEN of a DSO's Grid-Aware Charging programme (``CPO_AGENT_DSO_INTERFACE=
openadr3``), on the ``openadr3`` client library (the tests drive the VTN with another one, ``toadr3``).

It fetches an OAuth2 token (client credentials, the token URL found by ``GET /auth/server``), subscribes to the
events that target its grid connections (a webhook to the agent's ``/openadr/notifications``; a notification only
wakes the poll, so every limit applied went through the same checks) and polls every ``poll_s`` as the fall-back.
Every event is checked against the GAC 2.2 rules (`services.openadr.gac`; the library's entity models are OpenADR
3.1.0's and cannot read 3.0.1 targets, so the VEN uses its client: CRUD, subscriptions, reports); one that fails is
refused with its reasons, counted and never applied. The limit in force at a step is the
interval of the newest event that covers the step's time; the safe-mode event's limit while the VTN has not
answered for ``timeout_s`` (or no interval covers the step); 0 kW import when not even that is known.

The measured import of each decided interval goes back as OpenADR reports (``READING`` of ``USAGE`` in kW).
"""

from __future__ import annotations

import json
import logging
import secrets
import ssl
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import openadr3
from openadr3.auth import BearerAuth

from cpo_agent.algorithms.site_limit import SiteLimit
from services.openadr import gac

__all__ = ["InForce", "LimitBook", "Ven", "VenCredentials"]

log = logging.getLogger("cpo_agent.ven")


@dataclass(frozen=True)
class VenCredentials:
    """What the CPO was given to reach the DSO's VTN (the launcher writes ``<out>/openadr/ven.json``)."""

    vtn_url: str
    client_id: str
    client_secret: str
    ven_name: str
    """The CPO's EAN13."""
    connections: dict[str, str]
    """Site -> its grid connection's EAN18."""
    ca: Path | None = None
    """The CA the VTN's certificate is trusted through (None: the system's)."""

    @staticmethod
    def read(path: Path) -> VenCredentials:
        data = json.loads(path.read_text())
        return VenCredentials(
            vtn_url=data["vtn_url"], client_id=data["client_id"], client_secret=data["client_secret"],
            ven_name=data["ven_name"], connections=dict(data["connections"]),
            ca=Path(data["ca"]) if data.get("ca") else None,
        )  # fmt: skip


@dataclass(frozen=True)
class Interval:
    start: datetime
    end: datetime
    limit: SiteLimit
    event_id: str
    modified_at: datetime
    """The VTN's modificationDateTime of the event version (when the DSO published it)."""


@dataclass(frozen=True)
class InForce:
    """The limit a step decides under, and where it came from."""

    limit: SiteLimit
    source: str
    """event (a capacity-limit interval), safe_mode (the safe-mode event: the VTN lost or nothing covers the
    step) or none (not even a safe-mode event known: 0 kW import)."""
    event_id: str | None = None
    modified_at: datetime | None = None


def _stamp(text: str | None) -> datetime:
    return datetime.fromisoformat(str(text).replace("Z", "+00:00")) if text else datetime.now(UTC)


class LimitBook:
    """The checked events per grid connection: capacity-limit intervals and the safe-mode limit."""

    def __init__(self) -> None:
        self.intervals: dict[str, list[Interval]] = {}
        self.safe: dict[str, Interval] = {}

    @staticmethod
    def of(events: list[dict[str, Any]], connections: set[str]) -> LimitBook:
        book = LimitBook()
        for event in sorted(events, key=lambda e: str(e.get("modificationDateTime"))):
            imports = gac.limits_kw(event, gac.IMPORT_LIMIT)
            kinds = {d.get("payloadType") for d in event.get("payloadDescriptors") or []}
            exports = gac.limits_kw(event, gac.EXPORT_LIMIT) if gac.EXPORT_LIMIT in kinds else None
            modified = _stamp(event.get("modificationDateTime"))
            targets = {v for t in event.get("targets") or [] for v in t.get("values") or []} & connections
            for k, (start, end, import_kw) in enumerate(imports):
                limit = SiteLimit(import_kw, exports[k][2] if exports is not None else None)
                interval = Interval(start, end, limit, str(event.get("id")), modified)
                for connection in targets:
                    if event.get("eventName") == gac.SAFE_MODE:
                        book.safe[connection] = interval
                    else:  # newer versions last: the newest interval covering a time wins (`at`)
                        book.intervals.setdefault(connection, []).append(interval)
        return book

    def at(self, connection: str, moment: datetime, *, safe_mode: bool) -> InForce:
        safe = self.safe.get(connection)
        if not safe_mode:
            for interval in reversed(self.intervals.get(connection, [])):
                if interval.start <= moment < interval.end:
                    return InForce(interval.limit, "event", interval.event_id, interval.modified_at)
        if safe is not None:
            return InForce(safe.limit, "safe_mode", safe.event_id, safe.modified_at)
        return InForce(SiteLimit(0.0, 0.0), "none")


@dataclass
class VenStats:
    polls: int = 0
    poll_failures: int = 0
    notifications: int = 0
    refused_events: Counter[str] = field(default_factory=Counter)
    """Events refused (never applied), by their first reason's field."""
    safe_mode_entries: int = 0
    reports_sent: int = 0
    report_failures: int = 0


class _Client(openadr3.OpenADRClient):
    """The library's client over an httpx client that trusts the VTN's CA (the library builds its own without a
    way to name one; its requests all go through ``_http``)."""

    def __init__(self, base_url: str, token: str, verify: ssl.SSLContext | bool) -> None:
        super().__init__(base_url, token=token, client_type="ven", scopes=openadr3.api.VEN_SCOPES)
        self._http.close()
        self._http = httpx.Client(base_url=self.base_url, auth=BearerAuth(token), verify=verify, timeout=10.0,
                                  headers={"User-Agent": self.user_agent})  # fmt: skip


class Ven:
    """See the module doc. Thread-safe: the agent's decisions read `in_force` while `run` polls."""

    def __init__(
        self, credentials: VenCredentials, *, poll_s: float = 30.0, timeout_s: float = 120.0,
        callback_url: str | None = None,
    ) -> None:  # fmt: skip
        self.credentials, self.poll_s, self.timeout_s, self.callback_url = credentials, poll_s, timeout_s, callback_url
        self.callback_token = secrets.token_urlsafe(32)
        """What the VTN's notifications must carry as their bearer token (given in the subscription)."""
        self.stats = VenStats()
        self.book = LimitBook()
        self.last_contact: float | None = None
        """time.monotonic() of the VTN's last answer."""
        self.failing_since: float | None = None
        """time.monotonic() of the first failed poll since the last answer (None: the last poll was answered)."""
        self.in_safe_mode = True
        self.changes = 0
        """Counts every time what is in force may have changed (new events read, safe mode entered or left): the
        agent then re-applies the limit to the step it decided last instead of waiting for the next step."""
        self._lock, self._wake = threading.Lock(), threading.Event()
        self._client: _Client | None = None
        self._subscribed = False
        self._reports: list[tuple[str, datetime, float]] = []
        self._verify: ssl.SSLContext | bool = (
            ssl.create_default_context(cafile=str(credentials.ca)) if credentials.ca is not None else True
        )

    # -- what the decisions read ------------------------------------------------------------------------------
    def in_force(self, site: str, moment: datetime) -> InForce:
        connection = self.credentials.connections.get(site, "")
        with self._lock:
            return self.book.at(connection, moment, safe_mode=self.in_safe_mode)

    def measured(self, site: str, interval_start: datetime, import_kw: float) -> None:
        """Queue a decided interval's measured import for the next report."""
        with self._lock:
            self._reports.append((site, interval_start, import_kw))

    def notified(self) -> None:
        """A webhook notification came: poll now."""
        self.stats.notifications += 1
        self._wake.set()

    # -- talking to the VTN -----------------------------------------------------------------------------------
    def _connect(self) -> _Client:
        if self._client is None:
            base = self.credentials.vtn_url.rstrip("/")
            with httpx.Client(verify=self._verify, timeout=10.0) as http:
                server = http.get(f"{base}/auth/server")
                server.raise_for_status()
                form = {"grant_type": "client_credentials", "client_id": self.credentials.client_id,
                        "client_secret": self.credentials.client_secret}  # fmt: skip
                answer = http.post(server.json()["tokenURL"], data=form)
                answer.raise_for_status()
            self._client = _Client(base, answer.json()["access_token"], self._verify)
        return self._client

    def _events(self, client: _Client) -> list[dict[str, Any]]:
        connections = sorted(set(self.credentials.connections.values()))
        answer = client.get_events(targetType=gac.TARGET_TYPE, targetValues=connections, limit=1000)
        answer.raise_for_status()  # a 401 (an expired token) too: `poll_once` drops the client, the next gets a new one
        events: list[dict[str, Any]] = answer.json()
        kept = []
        for event in events:
            # The GAC rules are the check: openadr3 0.5.0's entity models follow OpenADR 3.1.0 (targets as plain
            # strings) and refuse 3.0.1's {type, values} targets that GAC 2.2 events carry, so only its client is used.
            problems = gac.event_problems(event)
            if problems:
                self.stats.refused_events[problems[0].split(":")[0]] += 1
                log.warning("event %s refused, not applied: %s", event.get("id"), "; ".join(problems))
                continue
            kept.append(event)
        return kept

    def _subscribe(self, client: _Client) -> None:
        if self._subscribed or self.callback_url is None:
            return
        # One subscription per program: this VEN's own of an earlier run (another token) replaced, not doubled.
        current = set()
        for existing in client.get_subscriptions().json():
            for operation in existing.get("objectOperations") or []:
                if operation.get("callbackUrl") != self.callback_url:
                    continue
                if operation.get("bearerToken") == self.callback_token:
                    current.add(existing.get("programID"))
                else:
                    client.delete_subscription(existing["id"]).raise_for_status()
        program_ids = {p.get("id") for p in client.get_programs().json()} - current
        for program_id in sorted(str(p) for p in program_ids):
            body = {"clientName": self.credentials.ven_name, "programID": program_id, "objectOperations": [
                {"objects": ["EVENT"], "operations": ["POST", "PUT", "DELETE"], "callbackUrl": self.callback_url,
                 "bearerToken": self.callback_token}]}  # fmt: skip
            client.create_subscription(body).raise_for_status()
        self._subscribed = True

    def _send_reports(self, client: _Client, program_id: str | None) -> None:
        with self._lock:
            queued, self._reports = self._reports, []
        if not queued or program_id is None:
            with self._lock:
                self._reports = queued + self._reports
            return
        resources: dict[str, dict[str, Any]] = {}
        for site, start, import_kw in queued:
            resource = resources.setdefault(site, {"resourceName": self.credentials.connections.get(site, site),
                                                   "intervals": []})  # fmt: skip
            period = {"start": start.isoformat().replace("+00:00", "Z"), "duration": "PT15M"}
            payloads = [{"type": "USAGE", "values": [round(import_kw, 3)]}]
            resource["intervals"].append({"id": len(resource["intervals"]), "intervalPeriod": period,
                                          "payloads": payloads})  # fmt: skip
        body = {"programID": program_id, "eventID": None, "clientName": self.credentials.ven_name,
                "reportName": "measured import", "payloadDescriptors": [
                    {"objectType": "REPORT_PAYLOAD_DESCRIPTOR", "payloadType": "USAGE", "readingType": "DIRECT_READ",
                     "units": "KW"}], "resources": list(resources.values())}  # fmt: skip
        try:
            client.create_report(body).raise_for_status()
            self.stats.reports_sent += 1
        except httpx.HTTPError as error:
            self.stats.report_failures += 1
            log.warning("report of %d intervals not sent (%s): kept for the next poll", len(queued), error)
            with self._lock:
                self._reports = queued + self._reports

    def poll_once(self) -> bool:
        """One round: token, subscription, the events (checked), the reports; False when the VTN did not answer."""
        self.stats.polls += 1
        try:
            client = self._connect()
            self._subscribe(client)
            events = self._events(client)
            book = LimitBook.of(events, set(self.credentials.connections.values()))
            program = next((str(e["programID"]) for e in events), None)
            self._send_reports(client, program)
        except (httpx.HTTPError, OSError, ValueError, KeyError) as error:
            self.stats.poll_failures += 1
            log.warning("the VTN did not answer (%s)", type(error).__name__)
            with self._lock:
                self.failing_since = self.failing_since or time.monotonic()
            self._client, self._subscribed = None, False
            return False
        with self._lock:
            self.book, self.last_contact, self.failing_since = book, time.monotonic(), None
            self.changes += 1
            if self.in_safe_mode:
                log.warning("the VTN answers: its limits are in force")
            self.in_safe_mode = False
        return True

    def check_contact(self, now: float) -> None:
        """Into safe mode once the VTN has failed to answer for ``timeout_s`` (from the first poll it failed)."""
        with self._lock:
            lost = self.failing_since is not None and now - self.failing_since >= self.timeout_s
            if lost and not self.in_safe_mode:
                self.in_safe_mode = True
                self.changes += 1
                self.stats.safe_mode_entries += 1
                log.warning("the VTN has not answered for %.0f s: safe mode", self.timeout_s)

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self.poll_once()
            self.check_contact(time.monotonic())
            deadline = time.monotonic() + self.poll_s
            while not stop.is_set() and time.monotonic() < deadline:
                if self._wake.wait(min(0.2, max(0.0, deadline - time.monotonic()))):
                    self._wake.clear()
                    break
                self.check_contact(time.monotonic())

    def status(self) -> dict[str, Any]:
        with self._lock:
            age = None if self.last_contact is None else round(time.monotonic() - self.last_contact, 1)
            return {
                "vtn": self.credentials.vtn_url, "ven_name": self.credentials.ven_name,
                "safe_mode": self.in_safe_mode, "last_contact_age_s": age, "polls": self.stats.polls,
                "poll_failures": self.stats.poll_failures, "notifications": self.stats.notifications,
                "refused_events": dict(self.stats.refused_events), "safe_mode_entries": self.stats.safe_mode_entries,
                "reports_sent": self.stats.reports_sent, "report_failures": self.stats.report_failures,
            }  # fmt: skip
