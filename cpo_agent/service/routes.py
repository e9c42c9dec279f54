"""The agent's HTTP API, read-only: the live dashboard (/), server-sent events (/events), Prometheus metrics
(/metrics), /health, /status, /setpoints/latest, /chargers, /chargers/{id}, /voltages/latest, /feed/latest, and
the operator's records: /sessions, /sessions/{transaction_id}, /sessions.csv (charge detail records), /decisions;
the DSO's OpenADR 3 limits: /dso/limits, /dso/compliance and the VTN's webhook /openadr/notifications.
OpenAPI docs at /docs with Swagger UI's assets served from the installed fastapi-offline package (no CDN).

The routes are `cpo_agent.service.routers` (one router per resource group) over the dependencies of
`cpo_agent.service.deps`; this module builds the app."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline
from starlette.middleware.trustedhost import TrustedHostMiddleware

from services.records import Records, RecordWriter
from services.records.metrics import RecordsCollector

from .auth import Access
from .controller import Controller
from .deps import Api
from .metrics import registry_for
from .models import PolicyInfo
from .routers import dashboard, dso, live, status
from .routers import records as records_router
from .routers.dashboard import PLOTLY_JS
from .routers.records import CDR_COLUMNS, cdr_rows
from .sites import SiteFleet

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]", "testserver")
"""The Host names the API answers by default (``testserver``: FastAPI's TestClient)."""


def build_app(
    sites: SiteFleet | Controller,
    policy_info: dict[str, Any],
    *,
    access: Access,
    records: Records | None = None,
    writer: RecordWriter | None = None,
    allowed_hosts: Sequence[str] = LOOPBACK_HOSTS,
) -> FastAPI:
    """The agent's HTTP app over the sites it decides (and the records, when on), behind ``access``
    (`cpo_agent.service.auth`: bearer tokens and roles). Every per-site route takes ``?site=`` (default: the
    first configured site; 404 for a site not decided here). A request whose Host is not one of
    ``allowed_hosts`` gets 400 (a page of another site cannot reach this API through DNS rebinding)."""
    fleet = sites if isinstance(sites, SiteFleet) else SiteFleet([sites])
    app = FastAPIOffline(title="CPO agent", description="PI-TD3 setpoints for V2G charging sites", version="1")
    metrics = registry_for(fleet)
    if writer is not None:
        metrics.register(RecordsCollector(writer))
    app.state.api = Api(fleet=fleet, policy=PolicyInfo(**policy_info), metrics=metrics, records=records, writer=writer)
    app.state.access = access
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(allowed_hosts))
    for group in (dashboard, status, live, records_router, dso):
        app.include_router(group.router)
    return app


__all__ = ["CDR_COLUMNS", "PLOTLY_JS", "build_app", "cdr_rows"]
