"""The agent's status API in-process (FastAPI's TestClient): every route, its response model, and OpenAPI
documenting each field."""

import time

import pytest
from fastapi.testclient import TestClient

from cpo_agent.policies import ChargeAsFastAsPossible
from cpo_agent.service.controller import Controller, Limits
from cpo_agent.service.routes import build_app
from dso_feed.feed import feed_message
from services import codec
from services.keys import Keys
from services.zenoh_session import Received
from simulator.env import ChargingEnv
from simulator.scenario_source import ScenarioSource
from simulator.service.site_day import SiteDay

CHARGERS = 12
EPOCH = "test-epoch"
KEYS = Keys("34bus", "site1")
POLICY_INFO = {"name": "cafap", "checkpoint": "shipped"}


@pytest.fixture
def agent():
    source = ScenarioSource("34bus", chargers=CHARGERS, seed=3, steps=40)
    controller = Controller(
        keys=KEYS,
        feeder=source.feeder,
        n_chargers=CHARGERS,
        policy=ChargeAsFastAsPossible(CHARGERS),
        limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=2),
    )
    day = SiteDay(
        ChargingEnv(source.feeder, n_chargers=CHARGERS), source.day(0), site="site1", first_step=0, epoch=EPOCH
    )
    return controller, source, day, TestClient(build_app(controller, POLICY_INFO))


def test_health(agent):
    *_, client = agent
    assert client.get("/health").json() == {"status": "ok"}


def test_latest_setpoints_is_404_with_a_reason_then_the_decision(agent):
    controller, source, day, client = agent
    missing = client.get("/setpoints/latest")
    assert missing.status_code == 404 and "no setpoints decided yet" in missing.json()["detail"]
    controller.receive(Received(KEYS.feed_step, codec.encode(feed_message(source, 0, EPOCH)), time.monotonic()))
    controller.receive(Received(KEYS.fleet, codec.encode(day.telemetry()), time.monotonic()))
    decided = controller.decide()
    latest = client.get("/setpoints/latest").json()
    assert latest["step"] == 0 and latest["mode"] == "normal" and latest["power_kw"] == decided.power_kw


def test_status_counts_decisions_and_rejections(agent):
    controller, source, day, client = agent
    before = client.get("/status").json()
    assert (
        before["mode"] == "waiting"
        and before["step"] == -1
        and before["policy"]
        == POLICY_INFO
        | {key: None for key in ("algo", "command", "seed", "training_time_s", "env_steps", "validation", "config")}
    )
    controller.receive(Received(KEYS.fleet, b"\x00garbage", time.monotonic()))
    controller.receive(Received(KEYS.feed_step, codec.encode(feed_message(source, 0, EPOCH)), time.monotonic()))
    controller.receive(Received(KEYS.fleet, codec.encode(day.telemetry()), time.monotonic()))
    controller.decide()
    status = client.get("/status").json()
    assert status["step"] == 0 and status["decisions"] == {"normal": 1} and status["rejected_total"] == 1
    assert status["rejected"][KEYS.fleet] == {"malformed": 1}
    assert set(status["input_age_s"]) == {"feed", "fleet"} and status["site"] == "site1"


def test_openapi_documents_every_status_and_setpoints_field(agent):
    *_, client = agent
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    for model in ("Status", "Latency", "Violations", "PolicyInfo", "Setpoints"):
        for name, field in schemas[model]["properties"].items():
            if name not in ("policy", "latency_ms", "violations"):  # nested models, documented themselves
                assert field.get("description"), f"{model}.{name} has no description"
    assert "[ms]" in schemas["Latency"]["properties"]["p99_decision"]["description"]
    assert "[kW]" in schemas["Setpoints"]["properties"]["power_kw"]["description"]
