"""The sites of one stack: which charging site sits on which feeder instance, with how many chargers.

A CPO fleet is many sites; each site sits on a feeder instance of its own (a 34-bus or 123-bus network, each
instance with its own bus loads), so each has its own keys: ``dso/<feeder id>/…`` of its feeder instance,
``sim/<site>/…``, ``cpo/<site>/…`` and ``alive/<site>/…`` of the site (`services.keys.Keys`).

``--sites 34bus:4,123bus:1`` reads as four 34-bus sites and one 123-bus site (`parse_sites`): sites are named
site1, site2, … in the order given; a feeder network named once in the whole fleet keeps its name as the feeder
id (so ``34bus:1`` is the single-site stack of before, site1 on ``dso/34bus``), one named more often is numbered
per instance (``34bus-1`` … ``34bus-4``). ``KIND:COUNT:CHARGERS`` gives those sites their own charger count.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from services.keys import Keys

__all__ = [
    "FEEDER_NETWORKS",
    "GRID_PREFIXES",
    "SiteFields",
    "SiteSpec",
    "SitesError",
    "feeder_id_of",
    "is_feeder_name",
    "parse_sites",
    "sites_text",
]

FEEDER_NETWORKS = ("34bus", "123bus")
"""The paper's feeder networks a site may sit on (`simulator.physics.feeders`)."""
GRID_PREFIXES = ("simbench:", "pandapower:")
"""Names of the DSO's own grids a site may sit on too (`simulator.physics.grids`; the service that loads the grid
says whether it exists)."""
MAX_SITES = 1000
"""More sites than this in one stack is refused (each one is processes and ports)."""
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
"""A key-expression chunk without wildcards, separators or verbatim markers."""


def is_feeder_name(name: str) -> bool:
    """Whether a site may sit on the network ``name``: one of `FEEDER_NETWORKS` or a grid name."""
    return name in FEEDER_NETWORKS or (name.startswith(GRID_PREFIXES) and name.partition(":")[2] != "")


def feeder_id_of(name: str) -> str:
    """The key-expression name of a network's single instance: the paper's feeders keep theirs,
    ``simbench:1-LV-semiurb4--0-sw`` becomes ``simbench-1-LV-semiurb4--0-sw`` and ``pandapower:/grids/my net.json``
    ``pandapower-my_net`` (every character a key chunk cannot hold is ``_``; at most 64)."""
    if name in FEEDER_NETWORKS:
        return name
    prefix, _, rest = name.partition(":")
    if prefix == "pandapower":
        rest = re.sub(r"\.json$", "", rest.rstrip("/").rsplit("/", 1)[-1])
    return re.sub(r"[^A-Za-z0-9_-]", "_", f"{prefix}-{rest}")[:64]


class SitesError(ValueError):
    """A sites specification that cannot be read; the message lists every problem found."""


@dataclass(frozen=True)
class SiteSpec:
    """One site of the fleet."""

    site: str
    """The site's name in key expressions (sim/<site>/…, cpo/<site>/…)."""
    feeder: str
    """The network it sits on: 34bus, 123bus, simbench:<code> or pandapower:<path.json>."""
    feeder_id: str
    """Its feeder instance in key expressions (dso/<feeder id>/…)."""
    chargers: int
    """Charging ports of the site."""

    def __post_init__(self) -> None:
        problems = [
            f"{what} {value!r} is not a key name (letters, digits, - and _)"
            for what, value in (("site", self.site), ("feeder id", self.feeder_id))
            if not _NAME.match(value)
        ]
        if not is_feeder_name(self.feeder):
            problems.append(f"feeder {self.feeder!r} is none of {', '.join(FEEDER_NETWORKS)}, simbench:<code> or "
                            "pandapower:<path.json>")  # fmt: skip
        if self.chargers <= 0:
            problems.append(f"chargers {self.chargers} must be positive")
        if problems:
            raise SitesError("; ".join(problems))

    @property
    def keys(self) -> Keys:
        """The site's key expressions."""
        return Keys(self.feeder_id, self.site)


class SiteFields(BaseModel):
    """A site as a service's settings list it (``<PREFIX>SITES`` JSON): `SiteSpec`'s fields, which each service's
    own site model extends with what it needs of that site."""

    model_config = ConfigDict(frozen=True)
    site: str
    """The site's name in key expressions."""
    feeder: str
    """Its network: 34bus, 123bus, simbench:<code> or pandapower:<path.json>."""
    feeder_id: str
    """Its feeder instance in key expressions."""
    chargers: int = Field(gt=0)
    """Its charging ports."""

    @property
    def keys(self) -> Keys:
        """The site's key expressions."""
        return Keys(self.feeder_id, self.site)


def parse_sites(spec: str, *, chargers: int | Mapping[str, int] | Callable[[str], int]) -> list[SiteSpec]:
    """The sites of ``KIND:COUNT[:CHARGERS],…`` (``chargers`` where a part names none: one count for every kind, or
    one per kind); `SitesError` lists every part that cannot be read."""
    parts = [part.strip() for part in spec.split(",") if part.strip()]
    problems, counted = [], []
    for part in parts:
        fields = part.split(":")
        # The count (and chargers) are the trailing numbers: a grid's name has a colon of its own.
        trailing = 0
        while trailing < min(2, len(fields) - 1) and fields[-1 - trailing].isdigit():
            trailing += 1
        kind, numbers = ":".join(fields[: len(fields) - trailing]), fields[len(fields) - trailing :]
        if len(numbers) not in (1, 2) or not all(n.isdigit() for n in numbers):
            problems.append(f"{part!r} is not KIND:COUNT or KIND:COUNT:CHARGERS")
            continue
        if not is_feeder_name(kind):
            problems.append(f"{part!r}: feeder {kind!r} is none of {', '.join(FEEDER_NETWORKS)}, simbench:<code> "
                            "or pandapower:<path.json>")  # fmt: skip
        if isinstance(chargers, int):
            default = chargers
        elif isinstance(chargers, Mapping):
            default = chargers.get(kind, 0)
        else:
            default = chargers(kind) if is_feeder_name(kind) else 0
        count, ports = int(numbers[0]), int(numbers[1]) if len(numbers) == 2 else default
        if count <= 0 or ports <= 0:
            problems.append(f"{part!r}: the count and the chargers must be positive")
        counted.append((kind, count, ports))
    if not parts:
        problems.append("no sites given (e.g. 34bus:4,123bus:1)")
    total = sum(count for _, count, _ in counted)
    if total > MAX_SITES:
        problems.append(f"{total} sites is more than {MAX_SITES}")
    if problems:
        raise SitesError("--sites: " + "; ".join(problems))
    instances = {kind: sum(c for k, c, _ in counted if k == kind) for kind, _, _ in counted}
    sites: list[SiteSpec] = []
    numbered = dict.fromkeys(instances, 0)
    for kind, count, ports in counted:
        for _ in range(count):
            numbered[kind] += 1
            feeder_id = feeder_id_of(kind) if instances[kind] == 1 else f"{feeder_id_of(kind)[:58]}-{numbered[kind]}"
            sites.append(SiteSpec(site=f"site{len(sites) + 1}", feeder=kind, feeder_id=feeder_id, chargers=ports))
    return sites


def sites_text(sites: Sequence[SiteSpec]) -> str:
    """One line per site, as the launcher prints them."""
    return "\n".join(f"{s.site}: {s.feeder} ({s.feeder_id}), {s.chargers} chargers" for s in sites)
