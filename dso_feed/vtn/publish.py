"""The DSO's business-logic client: publish a GAC program, register a CPO's VEN with its grid connections, and
publish capacity limits for the two local days after now, from a deterministic congestion profile (tests and
demos: the field's deepest cuts fall 16:00-20:30 local).

    python -m dso_feed.vtn.publish --vtn https://127.0.0.1:8443 --client-id bl-... --client-secret ... \\
        --ca ca.pem --dso 8712345678906 --cpo 8712345678913 --connection 871234567890123452 \\
        --base-kw 400 --cut-kw 150
"""

from __future__ import annotations

import json
import ssl
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Sequence
from datetime import UTC, datetime, time
from pathlib import Path
from typing import Annotated, Any

import typer

from services.openadr import gac

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
CUT = (time(16, 0), time(20, 30))
"""Where a congestion profile cuts the limit, local time (the Dutch DSOs' reference logic cuts deepest then)."""


def congestion_profile(
    published_at: datetime,
    base_kw: float,
    cut_kw: float,
    *,
    cut: tuple[time, time] = CUT,
    span: tuple[datetime, datetime] | None = None,
) -> list[float]:
    """A limit per 15-minute interval of the two local days after ``published_at`` (or of ``span``, a replay's
    days in simulated time): ``base_kw``, and ``cut_kw`` in each day's ``cut`` window (local time; so on a DST day
    the window stays where the clock says)."""
    start, end = span or gac.two_local_days(published_at)
    limits = []
    at = start
    while at < end:
        local = at.astimezone(gac.LOCAL).time()
        limits.append(cut_kw if cut[0] <= local < cut[1] else base_kw)
        at += gac.INTERVAL
    return limits


class Publisher:
    """Calls of the business-logic client to the VTN (a token fetched once, refreshed on a 401)."""

    def __init__(self, vtn: str, client_id: str, client_secret: str, *, ca: Path | None = None) -> None:
        self.vtn, self.client_id, self.client_secret = vtn.rstrip("/"), client_id, client_secret
        self.context = ssl.create_default_context(cafile=str(ca)) if ca is not None else None
        self._token: str | None = None

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        try:
            return self._once(method, path, body)
        except urllib.error.HTTPError as error:
            if error.code != 401:
                raise
            self._token = None  # expired, or a restarted VTN that forgot it: a new one, once
            return self._once(method, path, body)

    def _once(self, method: str, path: str, body: dict[str, Any] | None) -> Any:
        if self._token is None:
            form = urllib.parse.urlencode({"grant_type": "client_credentials", "client_id": self.client_id,
                                           "client_secret": self.client_secret}).encode()  # fmt: skip
            request = urllib.request.Request(f"{self.vtn}/auth/token", data=form, method="POST")
            with urllib.request.urlopen(request, timeout=10, context=self.context) as answer:
                self._token = json.loads(answer.read())["access_token"]
        data = json.dumps(body).encode() if body is not None else None
        headers = {"Authorization": f"Bearer {self._token}", "Content-Type": "application/json"}
        request = urllib.request.Request(f"{self.vtn}{path}", data=data, method=method, headers=headers)
        with urllib.request.urlopen(request, timeout=30, context=self.context) as answer:
            return json.loads(answer.read())

    def program(self, dso: str, name: str = "gac") -> dict[str, Any]:
        """The DSO's GAC program (the existing one of this name, or a new one)."""
        existing = [p for p in self._call("GET", "/programs") if p.get("programName") == name]
        if existing:
            return dict(existing[0])
        body = {"programName": name, "programType": gac.PROGRAM_TYPE, "retailerName": dso, "bindingEvents": True}
        return dict(self._call("POST", "/programs", body))

    def ven(self, cpo: str, connections: Sequence[str]) -> dict[str, Any]:
        body = {"venName": cpo, "targets": [{"type": gac.TARGET_TYPE, "values": list(connections)}]}
        return dict(self._call("POST", "/vens", body))

    def get_event(self, event_id: str) -> dict[str, Any]:
        return dict(self._call("GET", f"/events/{event_id}"))

    def reports(self) -> list[dict[str, Any]]:
        """The VENs' reports (their measured import)."""
        return list(self._call("GET", "/reports?limit=1000"))

    def post_event(self, event: dict[str, Any]) -> dict[str, Any]:
        """An event as given (the VTN checks it)."""
        return dict(self._call("POST", "/events", event))

    def put_event(self, event_id: str, event: dict[str, Any]) -> dict[str, Any]:
        """A new version of an event (its subscribers are notified)."""
        return dict(self._call("PUT", f"/events/{event_id}", event))

    def new_limits(
        self, event_id: str, import_kw: Sequence[float] | float, export_kw: Sequence[float] | None = None
    ) -> dict[str, Any]:
        """A new version of a limits event: its intervals' import limits (one value: all of them) and, if given,
        export limits, the rest of it as it is; its subscribers are notified."""
        event = {k: v for k, v in self.get_event(event_id).items() if k not in ("id", "objectType")}
        count = len(event["intervals"])
        imports = [float(import_kw)] * count if isinstance(import_kw, int | float) else list(import_kw)
        for k, interval in enumerate(event["intervals"][: len(imports)]):
            for payload in interval["payloads"]:
                if payload["type"] == gac.IMPORT_LIMIT:
                    payload["values"] = [imports[k]]
                elif payload["type"] == gac.EXPORT_LIMIT and export_kw is not None and k < len(export_kw):
                    payload["values"] = [float(export_kw[k])]
        return self.put_event(event_id, event)

    def limits(
        self,
        program_id: str,
        connections: Sequence[str],
        import_kw: Sequence[float],
        export_kw: Sequence[float] | None = None,
        *,
        published_at: datetime | None = None,
    ) -> dict[str, Any]:
        """Two days of limits from ``published_at`` (default now) for ``connections``."""
        event = gac.capacity_event(program_id, connections, published_at or datetime.now(UTC), import_kw, export_kw)
        return dict(self._call("POST", "/events", event))


@app.command()
def main(
    vtn: Annotated[str, typer.Option(help="the VTN's base URL")],
    client_id: Annotated[str, typer.Option(help="the business-logic client's id")],
    client_secret: Annotated[str, typer.Option(help="its secret")],
    dso: Annotated[str, typer.Option(help="the DSO's EAN13 (the program's retailerName)")],
    cpo: Annotated[str, typer.Option(help="the CPO's EAN13 (its VEN's name)")],
    connection: Annotated[list[str], typer.Option(help="an EAN18 grid connection of the CPO's site (repeatable)")],
    base_kw: Annotated[float, typer.Option(help="the limit outside the congestion window [kW]")] = 400.0,
    cut_kw: Annotated[float, typer.Option(help="the limit 16:00-20:30 local [kW]")] = 150.0,
    ca: Annotated[Path | None, typer.Option(help="the CA the VTN's certificate is trusted through")] = None,
) -> None:
    """Publish the program, the CPO's VEN and two days of congestion-profile limits."""
    publisher = Publisher(vtn, client_id, client_secret, ca=ca)
    program = publisher.program(dso)
    publisher.ven(cpo, connection)
    now = datetime.now(UTC)
    event = publisher.limits(program["id"], connection, congestion_profile(now, base_kw, cut_kw), published_at=now)
    start, end = gac.two_local_days(now)
    print(f"event {event['id']}: {len(event['intervals'])} intervals from {start.isoformat()} to {end.isoformat()}")


if __name__ == "__main__":
    app()

__all__ = ["CUT", "Publisher", "congestion_profile"]
