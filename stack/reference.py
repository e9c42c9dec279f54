"""The docs site's reference pages, generated from the code so that they cannot drift from it (`make docs`):

    python -m stack.reference --out docs/reference

- ``commands.md``: every command's ``--help`` (the project's modules that run as ``python -m``);
- ``settings.md``: every service's environment variables, defaults and doc lines (its settings class);
- ``metrics.md``: every Prometheus metric, its type, labels and help (collected from each service's registry);
- ``api.md``: the agent's REST API (FastAPI's OpenAPI, with the roles each route admits);
- ``keys.md``: the zenoh key space of one site and who may do what on each key (the router's ACL);
- ``database.md``: the records' tables and columns (the SQLAlchemy metadata the migrations build).
"""

from __future__ import annotations

import contextlib
import io
import os
import runpy
import subprocess
import sys
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic_settings import BaseSettings

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("stack", "services", "simulator", "dso_feed", "cpo_agent", "benchmarks")
SERVICES = {"dso_feed", "simulator.service", "cpo_agent.service", "cpo_agent.csms", "services.router"}
"""Commands whose help reads their settings' attribute docstrings from the source: each in its own process."""
app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def commands() -> list[str]:
    """Every module of the product that runs as ``python -m`` (a ``__main__`` guard, or a package's ``__main__``)."""
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            text = path.read_text()
            if path.name == "__main__.py":
                found.append(module.removesuffix(".__main__"))
            elif 'if __name__ == "__main__":' in text and path.name != "__init__.py":
                found.append(module)
    return sorted(set(found))


def help_text(module: str) -> str:
    """``python -m module --help`` as it prints (a service in a process of its own, the others in this one)."""
    if module in SERVICES:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("DSO_FEED_", "SIM_", "CPO_AGENT_", "CSMS_"))}
        done = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, env=env,
                              timeout=300, cwd=ROOT)  # fmt: skip
        return done.stdout
    out = io.StringIO()
    argv = sys.argv
    sys.argv = [module, "--help"]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit:
        pass
    finally:
        sys.argv = argv
    return out.getvalue()


def commands_page(modules: Iterable[str]) -> str:
    lines = ["# Commands", "", "Every command's `--help`, as it prints (`python -m stack.reference`).", ""]
    modules = list(modules)
    with ThreadPoolExecutor(max_workers=2) as pool:
        services = dict(zip(sorted(SERVICES), pool.map(help_text, sorted(SERVICES)), strict=True))
    for module in modules:
        text = services[module] if module in services else help_text(module)
        lines += [f"## `python -m {module}`", "", "```text", text.rstrip() or "(no help)", "```", ""]
    return "\n".join(lines)


def cell(text: object) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def settings_page() -> str:
    from stack.config import SERVICE_SETTINGS

    lines = ["# Settings", "", "Every service reads its settings from environment variables (`services.settings`);",
             "the launcher sets them from its options (`stack.config.StackConfig`).", ""]  # fmt: skip
    every: dict[str, type[BaseSettings]] = dict(SERVICE_SETTINGS)  # the DSO's OpenADR 3 VTN among them (vtn)
    for service, settings_class in every.items():
        prefix = settings_class.model_config.get("env_prefix", "")
        lines += [f"## {service}", "", f"`{settings_class.__module__}.{settings_class.__name__}`", "",
                  "| variable | default | what it sets |", "|---|---|---|"]  # fmt: skip
        for name, info in settings_class.model_fields.items():
            default = "required" if info.is_required() else f"`{info.get_default(call_default_factory=True)!r}`"
            lines.append(f"| `{prefix}{name.upper()}` | {cell(default)} | {cell(info.description or '')} |")
        lines.append("")
    return "\n".join(lines)


def registries() -> dict[str, Any]:
    """Each service's metrics registry, built as the service builds it (over a minimal site where it needs one)."""
    import numpy as np

    from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
    from cpo_agent.csms.gateway import Gateway, SimulatedClock
    from cpo_agent.csms.metrics import SiteMetrics
    from cpo_agent.csms.metrics import registry_for as csms_registry
    from cpo_agent.service.controller import Controller, Limits
    from cpo_agent.service.metrics import registry_for as agent_registry
    from dso_feed.main import feed_registry
    from services.keys import Keys
    from services.records import RecordWriter, connect
    from services.records.metrics import RecordsCollector
    from simulator.physics import feeders
    from simulator.physics.fleet import EVParameters
    from simulator.service.metrics import Tally
    from simulator.service.metrics import registry_for as simulator_registry
    from stack.launch import supervisor_registry
    from stack.local import LocalStack, StackConfig

    keys = Keys("34bus", "site1")
    controller = Controller(keys=keys, feeder=feeders.load("34bus"), n_chargers=1, policy=ChargeAsFastAsPossible(1),
                            limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=2))  # fmt: skip
    gateway = Gateway({}, site="site1", charger_bus=np.zeros(0, dtype=int), ev=EVParameters(),
                      clock=SimulatedClock(None, step_seconds=0))  # fmt: skip
    writer = RecordWriter(connect("sqlite://"), service="reference")
    csms = csms_registry([SiteMetrics("site1", gateway, [], {})], writer)
    agent = agent_registry(controller)
    agent.register(RecordsCollector(writer))
    found = {
        "cpo_agent": agent, "csms": csms, "dso_feed": feed_registry()[0], "simulator": simulator_registry(Tally(keys)),
        "launcher": supervisor_registry(LocalStack(StackConfig())),
    }  # fmt: skip
    writer.close()
    return found


def metrics_page() -> str:
    lines = ["# Metrics", "", "Every Prometheus metric each service serves at its `/metrics` (collected from the",
             "service's own registry; counters end in `_total` on the wire).", ""]  # fmt: skip
    for service, registry in registries().items():
        lines += [f"## {service}", "", "| metric | type | labels | help |", "|---|---|---|---|"]
        for family in registry.collect():
            declared = getattr(family, "_labelnames", ())  # a family without samples yet still names its labels
            labels = sorted({*declared, *(k for s in family.samples for k in s.labels)} - {"le", "quantile"})
            lines.append(f"| `{family.name}` | {family.type} | {cell(', '.join(labels)) or '—'} | "
                         f"{cell(family.documentation)} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def reference_app() -> Any:
    """The agent's app over one site (only its routes are read)."""
    from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
    from cpo_agent.service.auth import Access
    from cpo_agent.service.controller import Controller, Limits
    from cpo_agent.service.routes import build_app
    from services.keys import Keys
    from simulator.physics import feeders

    controller = Controller(
        keys=Keys("34bus", "site1"),
        feeder=feeders.load("34bus"),
        n_chargers=1,
        policy=ChargeAsFastAsPossible(1),
        limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=2),
    )
    return build_app(controller, {"name": "cafap", "checkpoint": "shipped"}, access=Access.open())  # fmt: skip


def api_routes() -> list[dict[str, Any]]:
    """The agent's routes: method, path, summary and the roles that may call it (from the route's guard)."""
    from fastapi.routing import APIRoute

    from cpo_agent.service import auth

    roles = {id(auth.OPERATOR): "operator", id(auth.DSO): "operator, dso", id(auth.VIEWER): "operator, dso, viewer",
             id(auth.SCRAPER): "open on loopback; any role beyond"}  # fmt: skip
    app = reference_app()
    schema = app.openapi()
    found = []
    # Each included router's own routes (FastAPI keeps them behind a wrapper of the router that was included).
    routes = [r for item in app.routes for r in getattr(getattr(item, "original_router", None), "routes", [item])]
    for route in routes:
        if not isinstance(route, APIRoute):
            continue
        guard = next((roles[id(d)] for d in route.dependencies if id(d) in roles), "open")
        for method in sorted(route.methods or ()):
            operation = schema["paths"].get(route.path, {}).get(method.lower(), {})
            summary = operation.get("description") or operation.get("summary") or route.summary or route.name
            found.append({"method": method, "path": route.path, "roles": guard, "summary": summary})
    return found


def api_page() -> str:
    lines = ["# REST API", "", "The agent's HTTP API (`cpo_agent/service/routers/`); the OpenAPI document is served",
             "at `/openapi.json` and browsable at `/docs`.", "", "| method | path | roles | what it answers |",
             "|---|---|---|---|"]  # fmt: skip
    for route in api_routes():
        lines.append(f"| {route['method']} | `{route['path']}` | {route['roles']} | {cell(route['summary'])} |")
    return "\n".join(lines) + "\n"


def keys_page() -> str:
    from services.acl import matrix_markdown
    from services.keys import Keys

    return "\n".join([
        "# Key space", "", "The zenoh key expressions of one site (34-bus feeder, `site1`) and what each identity may",
        "do on them: the router's access control (`services/acl.py`, default deny), as `python -m services.acl",
        "--feeder 34bus --site site1` prints it.", "", matrix_markdown(Keys("34bus-1", "site1")), "",
    ])  # fmt: skip


def database_page() -> str:
    from services.records import metadata

    lines = ["# Database", "", "The system of record's tables (`services/records/schema.py`), as the Alembic",
             "migrations build them on SQLite and PostgreSQL.", ""]  # fmt: skip
    for table in metadata.sorted_tables:
        lines += [f"## `{table.name}`", "", "| column | type | key | null |", "|---|---|---|---|"]
        for column in table.columns:
            key = "primary" if column.primary_key else ("index" if column.index else "")
            lines.append(f"| `{column.name}` | {column.type} | {key} | {'yes' if column.nullable else 'no'} |")
        lines.append("")
    return "\n".join(lines)


def write(out: Path) -> list[Path]:
    """Every reference page into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    pages = {
        "settings.md": settings_page(), "metrics.md": metrics_page(), "api.md": api_page(), "keys.md": keys_page(),
        "database.md": database_page(), "commands.md": commands_page(commands()),
    }  # fmt: skip
    for name, text in pages.items():
        (out / name).write_text(text)
    return [out / name for name in pages]


@app.command()
def main(out: Annotated[Path, typer.Option(help="folder for the generated pages")] = Path("docs/reference")) -> None:
    """Write the docs site's reference pages from the code."""
    for path in write(out):
        typer.echo(f"wrote {path}")


if __name__ == "__main__":
    app()
