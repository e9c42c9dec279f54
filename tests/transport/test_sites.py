"""The sites of a fleet (`services.sites`): the --sites specification, read data-driven, and the keys and access
control it gives every site."""

import pytest

from services import acl
from services.router import RouterSettings
from services.sites import SitesError, SiteSpec, parse_sites

READ = [
    ("34bus:1", [("site1", "34bus", "34bus", 150)]),
    ("34bus:2", [("site1", "34bus", "34bus-1", 150), ("site2", "34bus", "34bus-2", 150)]),
    (
        "34bus:2,123bus:1:500",
        [("site1", "34bus", "34bus-1", 150), ("site2", "34bus", "34bus-2", 150), ("site3", "123bus", "123bus", 500)],
    ),
    (" 123bus:1 , 34bus:1:20 ", [("site1", "123bus", "123bus", 150), ("site2", "34bus", "34bus", 20)]),
    ("34bus:1,34bus:1", [("site1", "34bus", "34bus-1", 150), ("site2", "34bus", "34bus-2", 150)]),
]


@pytest.mark.parametrize(("spec", "expected"), READ)
def test_a_sites_specification_reads_as_its_sites(spec, expected):
    sites = parse_sites(spec, chargers=150)
    assert [(s.site, s.feeder, s.feeder_id, s.chargers) for s in sites] == expected
    assert len({s.keys.feed_step for s in sites}) == len(sites)  # every site its own feeder instance


BAD = [
    ("", ["no sites given"]),
    ("34bus", ["'34bus' is not KIND:COUNT"]),
    ("69bus:2", ["feeder '69bus' is none of 34bus, 123bus"]),
    ("34bus:0", ["must be positive"]),
    ("34bus:x,99bus:1,34bus:2:0", ["'34bus:x' is not KIND:COUNT", "'99bus:1': feeder", "'34bus:2:0': the count"]),
    ("34bus:1001", ["1001 sites is more than 1000"]),
]


@pytest.mark.parametrize(("spec", "messages"), BAD)
def test_a_bad_specification_names_every_problem(spec, messages):
    with pytest.raises(SitesError) as error:
        parse_sites(spec, chargers=150)
    for message in messages:
        assert message in str(error.value)


def test_a_site_refuses_names_that_are_not_key_chunks():
    with pytest.raises(SitesError, match=r"site 'a/b' is not a key name.*feeder id 'x\*' is not a key name"):
        SiteSpec(site="a/b", feeder="34bus", feeder_id="x*", chargers=1)


def test_the_router_grants_every_site_its_own_keys_and_nothing_between_them():
    sites = parse_sites("34bus:2", chargers=10)
    settings = RouterSettings(insecure=True, listen="tcp/127.0.0.1:7447", sites=[(s.feeder_id, s.site) for s in sites])
    rules = acl.access_control(*settings.site_keys())["rules"]
    keys = {key for rule in rules for key in rule["key_exprs"]}
    for site in sites:
        assert {site.keys.feed_step, site.keys.fleet, site.keys.setpoints, site.keys.alive("cpo_agent")} <= keys
    # The only wildcards: the agent's one liveliness query per kind of token for all sites, which reads who is
    # alive and lets nothing be published, served or held.
    wild = [rule for rule in rules if any("*" in key for key in rule["key_exprs"])]
    assert {key for rule in wild for key in rule["key_exprs"]} == {f"alive/*/{s}" for s in acl.FLEET_WATCHED}
    assert all(rule["id"].startswith("cpo_agent-") and "liveliness_query" in rule["id"] for rule in wild)
    assert {m for rule in wild for m in rule["messages"]} == {"liveliness_query", "liveliness_token", "reply"}
    assert len({rule["id"] for rule in rules}) == len(rules)
    one = acl.access_control(*RouterSettings(insecure=True, listen="tcp/127.0.0.1:7447").site_keys())["rules"]
    assert len(rules) - len(wild) == 2 * len(one)


def test_a_part_without_chargers_takes_its_own_feeders_default_when_given_one_per_kind():
    sites = parse_sites("34bus:2,123bus:1,34bus:1:40", chargers={"34bus": 150, "123bus": 500})
    assert [(s.feeder, s.chargers) for s in sites] == [("34bus", 150), ("34bus", 150), ("123bus", 500), ("34bus", 40)]
