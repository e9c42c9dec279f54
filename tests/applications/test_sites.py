"""One agent deciding many sites (`cpo_agent.service.sites`): the sites that share a policy share one forward
pass, and every site's decision is the one it would get alone; the status API and the metrics per site."""

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from cpo_agent.service.auth import Access
from cpo_agent.service.config import AgentSettings
from cpo_agent.service.main import build_fleet
from cpo_agent.service.routes import build_app
from dso_feed.feed import feed_message, forecast_message
from services import codec
from services.sites import parse_sites
from services.zenoh_session import Received
from simulator.physics.env import ChargingEnv
from simulator.physics.forecast import DEFAULT_FORECAST_ERROR
from simulator.physics.scenario_source import ScenarioSource
from simulator.service.site_day import SiteDay

SPEC = "34bus:2,123bus:1:500"
"""Two 34-bus sites of 150 chargers (one policy, one batch) and a 123-bus one of 500 (a policy of its own)."""
STEPS = 6


def settings(spec):
    sites = parse_sites(spec, chargers=150)
    return AgentSettings(insecure=True, router="tcp/127.0.0.1:7447", sites=sites)


def worlds(sites):
    """Each site's own day (scenario k of seed 5 for site k)."""
    out = {}
    for k, site in enumerate(sites):
        source = ScenarioSource(site.feeder, chargers=site.chargers, seed=5, steps=40)
        env = ChargingEnv(source.feeder, n_chargers=site.chargers)
        out[site.site] = (source, SiteDay(env, source.day(k), site=site.site, first_step=0, epoch=f"e{k}"))
    return out


def deliver(to, keys, source, day, step):
    """A step's feed, the DSO's forecast made then (as the feed publishes it by default; the shipped 34-bus brain
    reads it) and the fleet telemetry, handed to ``to`` (a fleet of sites, or one controller) as zenoh would."""
    feed = feed_message(source, step, day.epoch)
    forecast = forecast_message(source, step, day.epoch, horizon_steps=16, error=DEFAULT_FORECAST_ERROR, seed=0)
    to.receive(Received(keys.feed_step, codec.encode(feed), time.monotonic()))
    to.receive(Received(keys.forecast, codec.encode(forecast), time.monotonic()))
    to.receive(Received(keys.fleet, codec.encode(day.telemetry()), time.monotonic()))


@pytest.fixture(scope="module")
def decided():
    """The same days decided by one fleet agent and by one agent per site."""
    sites = parse_sites(SPEC, chargers=150)
    fleet, _ = build_fleet(settings(SPEC))
    alone = {s.site: build_fleet(settings(f"{s.feeder}:1:{s.chargers}"))[0].first for s in sites}
    together, apart = worlds(sites), worlds(sites)
    batched, single = [], []
    for step in range(STEPS):
        for site, controller in fleet.controllers.items():
            deliver(fleet, controller.keys, *together[site], step)
        ready = fleet.ready(time.monotonic())
        assert [c.keys.site for c in ready] == ["site1", "site2", "site3"]
        out = fleet.decide(ready)
        batched.append(out)
        for setpoints in out:
            together[setpoints.site][1].apply(setpoints)
        row = []
        for site, controller in alone.items():
            # the lone agent's keys are site1's; its day is the fleet site's own
            source, day = apart[site]
            deliver(controller, controller.keys, source, day, step)
            setpoints = controller.decide()
            row.append(setpoints)
            day.apply(setpoints.model_copy(update={"site": site}))
        single.append(row)
    return fleet, batched, single


def test_every_site_gets_the_decision_it_would_get_alone(decided):
    _, batched, single = decided
    for step in range(STEPS):
        for together, alone in zip(batched[step], single[step], strict=True):
            assert together.step == alone.step == step and together.mode == alone.mode == "normal"
            # The batched forward pass sums in another order (float64 rounding, ~1e-16), and the shield's LP may
            # place its answer anywhere within HiGHS's tolerance: the same decision to a watt, not to the bit.
            np.testing.assert_allclose(together.power_kw, alone.power_kw, atol=1e-3)
    assert np.abs(batched[-1][0].power_kw).sum() > 0  # something was steered
    assert batched[-1][0].power_kw != batched[-1][1].power_kw  # two days, two decisions


def test_sites_that_share_a_policy_share_its_forward_pass(decided):
    fleet, *_ = decided
    site1, site2, site3 = fleet.controllers.values()
    assert site1.policy is site2.policy and site3.policy is not site1.policy
    assert fleet.batch_rows == {2: STEPS, 1: STEPS}  # one pass of two sites and one of one, each step


def test_the_status_api_and_the_metrics_are_per_site(decided):
    fleet, *_ = decided
    client = TestClient(build_app(fleet, {"name": "pi_td3", "checkpoint": "shipped"}, access=Access.open()))
    listed = client.get("/sites").json()
    assert [(s["site"], s["chargers"], s["step"]) for s in listed] == [
        ("site1", 150, STEPS - 1), ("site2", 150, STEPS - 1), ("site3", 500, STEPS - 1)
    ]  # fmt: skip
    assert client.get("/status").json()["site"] == "site1"
    assert client.get("/status", params={"site": "site3"}).json()["site"] == "site3"
    assert client.get("/sites/site2/status").json()["decisions"] == {"normal": STEPS}
    assert len(client.get("/chargers", params={"site": "site3"}).json()) == 500
    missing = client.get("/sites/site9/status")
    assert missing.status_code == 404 and "site1, site2, site3" in missing.json()["detail"]
    families = {f.name: f for f in text_string_to_metric_families(client.get("/metrics").text)}
    for name in ("v2g_decisions", "v2g_decision_seconds", "v2g_evs_connected", "v2g_shield_activations"):
        labelled = {s.labels.get("site") for s in families[name].samples}
        assert labelled == {"site1", "site2", "site3"}, name
    page = client.get("/", params={"site": "site2"}).text
    assert 'id="site-picker"' in page and '<option value="site2" selected>' in page
