"""Who may do what on the router: the access-control rules of zenoh, generated from the key expressions.

Each service connects with its own certificate; its common name is its identity (`services.certs`). With
``default_permission: deny`` an identity may only put under its own prefix (the DSO feed under ``dso/<feeder>``,
the simulator under ``sim/<site>``, the agent on ``cpo/<site>/setpoints``, the CSMS gateway under
``cpo/<site>/csms``), subscribe to and query exactly what it
consumes, answer queries on what it serves, and hold its own liveliness token ``alive/<site>/<identity>``.
`python -m services.acl --feeder 34bus --site site1` prints the matrix the README shows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal

import typer

from services.certs import PER_SITE, ROUTER, ROUTER_LINK, site_identity
from services.keys import Keys, alive_at_every_site
from services.sites import feeder_id_of

__all__ = ["Grant", "access_control", "grants", "matrix_markdown"]

Action = Literal["publish", "subscribe", "query", "serve", "liveliness_token", "liveliness_query"]

# The zenoh messages (and their direction at the router) that each action needs: ingress is what the router
# accepts from the identity, egress what it forwards to it. A declared publisher only sends once the router
# has told it of a matching subscriber (measured with eclipse-zenoh 1.10: without the egress declaration, no
# put leaves the publishing client).
_MESSAGES: dict[Action, list[tuple[str, str]]] = {
    "publish": [("put", "ingress"), ("declare_subscriber", "egress")],
    "subscribe": [("declare_subscriber", "ingress"), ("put", "egress")],
    "query": [("query", "ingress"), ("reply", "egress")],
    "serve": [("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress")],
    "liveliness_token": [("liveliness_token", "ingress")],
    "liveliness_query": [("liveliness_query", "ingress"), ("liveliness_token", "egress"), ("reply", "egress")],
}


@dataclass(frozen=True)
class Grant:
    """One identity may do one action on one key expression."""

    identity: str
    action: Action
    key_expr: str


def grants(keys: Keys, *, per_site: bool = False) -> list[Grant]:
    """Every permission of the stack for one feeder and site; nothing else is allowed. ``per_site``: the site's
    simulator is ``simulator@<site>`` (a stack of many sites), so that it can speak for its own site only."""
    table: dict[str, list[tuple[Action, str]]] = {
        "dso_feed": [
            ("publish", keys.topology),
            ("publish", keys.feed_step),
            ("publish", keys.forecast),
            ("serve", keys.topology),
            ("subscribe", keys.clock),
            ("liveliness_token", keys.alive("dso_feed")),
            ("liveliness_query", keys.alive("dso_feed")),
            ("liveliness_query", keys.alive("cpo_agent")),
        ],
        "simulator": [
            ("publish", keys.clock),
            ("publish", keys.fleet),
            ("publish", keys.voltages),
            ("subscribe", keys.setpoints),
            ("subscribe", keys.csms_metered),
            ("liveliness_token", keys.alive("simulator")),
            ("liveliness_query", keys.alive("simulator")),
            ("liveliness_query", keys.alive("dso_feed")),
            ("liveliness_query", keys.alive("cpo_agent")),
            ("liveliness_query", keys.alive("csms")),
        ],
        "cpo_agent": [
            ("publish", keys.setpoints),
            ("subscribe", keys.setpoints),  # a standby records what a killed decider published, not recorded
            ("subscribe", keys.topology),
            ("subscribe", keys.feed_step),
            ("subscribe", keys.forecast),
            ("subscribe", keys.fleet),
            ("subscribe", keys.csms_fleet),
            ("subscribe", keys.voltages),
            ("query", keys.topology),
            ("liveliness_token", keys.alive("cpo_agent")),
            ("liveliness_query", keys.alive("cpo_agent")),
            ("liveliness_query", keys.alive("simulator")),
            ("liveliness_query", keys.alive("csms")),
        ],
        "csms": [
            ("publish", keys.csms_fleet),
            ("publish", keys.csms_metered),
            ("subscribe", keys.clock),
            ("subscribe", keys.setpoints),
            ("liveliness_token", keys.alive("csms")),
            ("liveliness_query", keys.alive("csms")),
        ],
    }
    own = {service: site_identity(service, keys.site) for service in PER_SITE} if per_site else {}
    return [Grant(own.get(identity, identity), action, key) for identity, rows in table.items() for action, key in rows]


MESH_KEY_SPACE = ("dso/**", "sim/**", "cpo/**", "alive/**")
"""What a router relays to and from a peered router: the stack's key space, nothing else (no admin space)."""
MESH_SUBJECTS = (ROUTER, ROUTER_LINK)
"""A peered router's link, by the certificate it shows: router_link when it connected to this one, router (its
serving certificate) when this one connected to it."""


FLEET_WATCHED = ("simulator", "csms", "cpo_agent")
"""The liveliness tokens an agent of many sites watches by one wildcard query each (``alive/*/<service>``): who is
alive only, nothing to publish."""


def access_control(*sites: Keys, mesh: bool = False) -> dict[str, Any]:
    """The router's ``access_control`` configuration for the keys of one site or more: deny by default, one rule
    per grant, subjects by certificate common name (an identity may act on every site's keys it serves). With
    ``mesh``, a peered router's link may relay every message on the stack's key space: each router checks its own
    clients, so what a peer relays was allowed at the edge where it entered."""
    every = [grant for keys in sites for grant in grants(keys, per_site=len(sites) > 1)]
    if len(sites) > 1:  # an agent of many sites watches each kind of token with one query for all of them
        every += [Grant("cpo_agent", "liveliness_query", alive_at_every_site(service)) for service in FLEET_WATCHED]
    every = list(dict.fromkeys(every))  # two sites on one feeder instance share its dso/ grants
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    identities = sorted({grant.identity for grant in every})
    for identity in identities:
        ids = []
        for k, grant in enumerate(g for g in every if g.identity == identity):
            by_flow: dict[str, list[str]] = {}
            for message, flow in _MESSAGES[grant.action]:
                by_flow.setdefault(flow, []).append(message)
            for flow, messages in by_flow.items():
                rule_id = f"{identity}-{k}-{grant.action}-{flow}"
                rule = {"permission": "allow", "flows": [flow], "messages": messages, "key_exprs": [grant.key_expr]}
                rules.append({"id": rule_id, **rule})
                ids.append(rule_id)
        policies.append({"rules": ids, "subjects": [identity]})
    subjects: list[dict[str, Any]] = [{"id": identity, "cert_common_names": [identity]} for identity in identities]
    if mesh:
        relayed = sorted(
            {m for flows in _MESSAGES.values() for m, _ in flows} | {"delete", "declare_liveliness_subscriber"}
        )
        rules.append({"id": "mesh-relay", "permission": "allow", "flows": ["ingress", "egress"], "messages": relayed,
                      "key_exprs": list(MESH_KEY_SPACE)})  # fmt: skip
        subjects.append({"id": "mesh", "cert_common_names": list(MESH_SUBJECTS)})
        policies.append({"rules": ["mesh-relay"], "subjects": ["mesh"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def matrix_markdown(keys: Keys) -> str:
    """The grants as a Markdown table: identity x key expression -> actions."""
    cells: dict[tuple[str, str], list[str]] = {}
    for grant in grants(keys):
        cells.setdefault((grant.key_expr, grant.identity), []).append(grant.action.replace("_", " "))
    identities = sorted({grant.identity for grant in grants(keys)})
    key_exprs = list(dict.fromkeys(grant.key_expr for grant in grants(keys)))
    lines = ["| key expression | " + " | ".join(identities) + " |", "|---" * (len(identities) + 1) + "|"]
    for key in key_exprs:
        row = [", ".join(cells.get((key, identity), [])) or "—" for identity in identities]
        lines.append(f"| `{key}` | " + " | ".join(row) + " |")
    return "\n".join(lines)


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


@app.command()
def main(
    feeder: Annotated[str, typer.Option(help="feeder of the DSO keys")] = "34bus",
    site: Annotated[str, typer.Option(help="charging site of the simulator and agent keys")] = "site1",
) -> None:
    """Print the permission matrix (Markdown)."""
    typer.echo(matrix_markdown(Keys(feeder_id_of(feeder), site)))


if __name__ == "__main__":
    app()
