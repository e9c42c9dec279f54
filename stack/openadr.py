"""The launcher's OpenADR 3 part (``--dso-interface openadr3``): the DSO's VTN with a certificate of its own (under
a CA of its own: the DSO's, not the CPO's deployment CA) and its OAuth2 clients in ``<out>/openadr/``, and the DSO's
publication once the VTN is up: its Grid-Aware Charging program, the CPO's VEN with one grid connection per site,
each site's limits over the replayed days in simulated time (a congestion profile: ``base_kw``, cut to ``cut_kw``
16:00-20:30 local) and the program's safe-mode event.

Files (owner-only): ``vtn_clients.json`` (the VTN's, hashed secrets), ``ven.json`` (the CPO agent's credentials:
CPO_AGENT_OPENADR), ``bl.json`` (the DSO's business-logic client: what a DSO operator's script uses to publish a new
limit), ``vtn_https.pem``/``.key`` and ``ca.pem`` (what the VEN trusts), ``vtn.sqlite`` (the DSO's database).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from dso_feed.vtn import clients
from dso_feed.vtn.publish import Publisher, congestion_profile
from services import certs
from services.openadr import gac
from services.ownership import give_to, parse_owner, write_private
from simulator.physics.episode import Scenario
from simulator.physics.feeders import Feeder
from simulator.physics.forecast import dso_forecast
from simulator.physics.hosting import site_limits

__all__ = [
    "CPO", "DSO", "OpenAdrFiles", "connection_of", "grid_limits", "prepare", "publish", "publisher", "vtn_settings",
]  # fmt: skip

DSO = gac.ean13("871234567890")
"""The demo DSO's EAN13 (the program's retailerName)."""
CPO = gac.ean13("871234567891")
"""The demo CPO's EAN13 (its VEN's name)."""


def connection_of(k: int) -> str:
    """Site k's grid connection (an EAN18 of the demo DSO's range)."""
    return gac.ean18(f"871234567{k + 1:08d}")


@dataclass(frozen=True)
class OpenAdrFiles:
    folder: Path

    @property
    def clients(self) -> Path:
        return self.folder / "vtn_clients.json"

    @property
    def ven(self) -> Path:
        return self.folder / "ven.json"

    @property
    def business(self) -> Path:
        return self.folder / "bl.json"

    @property
    def database_url(self) -> str:
        return f"sqlite:///{self.folder / 'vtn.sqlite'}"

    @property
    def ca(self) -> Path:
        return certs.CertificateSet(self.folder).ca

    @property
    def certificate(self) -> Path:
        return certs.CertificateSet(self.folder).certificate(certs.VTN_SERVER)

    @property
    def key(self) -> Path:
        return certs.CertificateSet(self.folder).key(certs.VTN_SERVER)


def vtn_settings(folder: Path, *, port: int, insecure: bool) -> dict[str, Any]:
    """The VTN's settings in a stack: loopback, its files in ``folder``, the replay's simulated days instead of the
    two days after now."""
    files = OpenAdrFiles(folder)
    tls = {"tls_cert": None, "tls_key": None} if insecure else {"tls_cert": files.certificate, "tls_key": files.key}
    return {"host": "127.0.0.1", "port": port, "insecure": insecure, "clients": files.clients,
            "database_url": files.database_url, "check_two_days": False, **tls}  # fmt: skip


def prepare(folder: Path, *, sites: list[str], vtn_url: str, insecure: bool, ca_as: str | None = None) -> OpenAdrFiles:
    """A fresh ``<out>/openadr/`` for this run: the VTN's certificate (unless insecure) and clients, the VEN's and
    the business-logic client's credentials (``ca_as``: where their readers find the CA, e.g. in a container)."""
    keys = folder.with_name(folder.name + "-ca")  # the DSO's CA key, which no service mounts
    shutil.rmtree(folder, ignore_errors=True)
    shutil.rmtree(keys, ignore_errors=True)
    folder.mkdir(parents=True)
    os.chmod(folder, 0o700)
    files = OpenAdrFiles(folder)
    if not insecure:
        certs.issue(folder, [certs.VTN_SERVER], ca_dir=keys)
        certs.CertificateSet(folder).ocpp_ca.unlink()  # issue() writes both CAs; the VTN's is ca.pem alone
    ca = None if insecure else (ca_as or str(files.ca))
    bl_id, bl_secret = clients.add(files.clients, "bl")
    ven_id, ven_secret = clients.add(files.clients, "ven", ven_name=CPO)
    connections = {site: connection_of(k) for k, site in enumerate(sites)}
    write_private(files.ven, json.dumps({"vtn_url": vtn_url, "client_id": ven_id, "client_secret": ven_secret,
                                         "ven_name": CPO, "connections": connections, "ca": ca}, indent=1))  # fmt: skip
    write_private(files.business, json.dumps({"vtn_url": vtn_url, "client_id": bl_id, "client_secret": bl_secret,
                                              "dso": DSO, "cpo": CPO, "connections": connections, "ca": ca},
                                             indent=1))  # fmt: skip
    return files


def publisher(files: OpenAdrFiles) -> tuple[Publisher, dict[str, Any]]:
    """The DSO's business-logic client of this run, and its credentials file's content."""
    business = json.loads(files.business.read_text())
    ca = Path(business["ca"]) if business.get("ca") else None
    return Publisher(business["vtn_url"], business["client_id"], business["client_secret"], ca=ca), business


def grid_limits(
    feeder: Feeder, days: list[Scenario], *, max_kw: float, made_at: int = 0, seed: int = 0
) -> tuple[list[float], list[float]]:
    """A site's import and export limits over its replayed ``days`` from the DSO's own network and forecast
    (`simulator.physics.hosting`): each day's limits from the forecast made at its step ``made_at`` for the rest of
    it (day-ahead: 0), the steps before it from the forecast made at 0."""
    imports: list[float] = []
    exports: list[float] = []
    for k, day in enumerate(days):
        rows = []
        for start, end in ((0, made_at), (made_at, day.n_steps)):
            if end > start:
                made = dso_forecast(day, start, horizon=day.n_steps - start, seed=seed + k)
                rows.append((made.load_kw[: end - start] - made.pv_kw[: end - start], made.load_kvar[: end - start]))
        load_kw, load_kvar = np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])
        found = site_limits(feeder, load_kw, load_kvar, day.charger_bus, max_kw=max_kw)
        imports += [round(float(v), 1) for v in found.import_kw]
        exports += [round(float(v), 1) for v in found.export_kw]
    return imports, exports


def publish(
    files: OpenAdrFiles, *, starts: dict[str, datetime], steps: int, base_kw: dict[str, float],
    cut_kw: dict[str, float], safe_kw: dict[str, float],
    limits: dict[str, tuple[list[float], list[float]]] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The program, the VEN and per site (its replay's first step ``starts[site]``, ``steps`` 15-minute steps) an
    event of limits (``limits[site]``: import and export per interval; default a congestion profile of ``base_kw``
    cut to ``cut_kw``) and a safe-mode event; returns what was published, by site."""
    dso, business = publisher(files)
    program = dso.program(DSO)
    connections: dict[str, str] = business["connections"]
    dso.ven(CPO, list(connections.values()))
    published: dict[str, Any] = {"program": program["id"], "sites": {}}
    for site, connection in connections.items():
        start = starts[site]
        span = (start, start + steps * gac.INTERVAL)
        if limits is not None:
            import_kw, export_kw = limits[site]
        else:
            import_kw = congestion_profile(start, base_kw[site], cut_kw[site], span=span)
            export_kw = [base_kw[site]] * len(import_kw)
        event = gac.capacity_event(program["id"], [connection], start, import_kw, export_kw, start=start)
        created = dso.post_event(event)
        safe = dso.post_event(gac.safe_mode_event(program["id"], [connection], start - timedelta(days=1),
                                                  safe_kw[site], 0.0))  # fmt: skip
        published["sites"][site] = {"connection": connection, "event": created["id"], "safe_mode_event": safe["id"],
                                    "intervals": len(import_kw)}  # fmt: skip
    return published


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


@app.command()
def main(
    out: Annotated[Path, typer.Option(help="the folder to write (deploy/openadr for compose)")],
    vtn_url: Annotated[str, typer.Option(help="where the CPO reaches the VTN")] = "https://vtn:8443",
    site: Annotated[list[str] | None, typer.Option(help="a site of the CPO (one grid connection each)")] = None,
    ca_as: Annotated[str | None, typer.Option(help="the CA's path as the readers see it")] = "/openadr/ca.pem",
    owner: Annotated[str | None, typer.Option(help="UID[:GID] to own the files (the containers' user)")] = None,
) -> None:
    """The DSO's VTN files for a deployment: its certificate under a CA of its own, its clients, the CPO's
    credentials (ven.json) and the DSO's business-logic client (bl.json)."""
    try:
        to = parse_owner(owner) if owner is not None else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--owner") from None
    files = prepare(out, sites=site or ["site1"], vtn_url=vtn_url, insecure=False, ca_as=ca_as)
    if to is not None:
        give_to([out, *out.iterdir()], to)
    print(f"wrote {out}: the VTN's certificate and clients, ven.json for the CPO, bl.json for the DSO's scripts")
    print(f"CPO {CPO} ({', '.join(site or ['site1'])} at {json.loads(files.ven.read_text())['connections']})")


if __name__ == "__main__":
    app()
