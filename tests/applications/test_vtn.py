"""The DSO's OpenADR 3 VTN (`dso_feed.vtn`): OAuth2 client credentials, who may read and write what, the GAC 2.2
rules on every program and event written, RFC 7807 problems, webhooks, its state surviving a restart; and driven by
toadr3, an OpenADR 3 client this project did not write, over real HTTP."""

from __future__ import annotations

import asyncio
import contextlib
import http.server
import json
import threading
import time
from datetime import UTC, datetime

import pytest
from fastapi.testclient import TestClient

from benchmarks.common import free_port
from dso_feed.vtn import clients as vtn_clients
from dso_feed.vtn.app import Vtn, build_app
from dso_feed.vtn.clients import Clients
from dso_feed.vtn.store import open_store
from services.openadr import gac

DSO, CPO, OTHER_CPO = gac.ean13("871234567890"), gac.ean13("871234567891"), gac.ean13("871234567892")
MINE, THEIRS = gac.ean18("87123456789012345"), gac.ean18("87123456789012346")


@pytest.fixture
def vtn(tmp_path):
    path = tmp_path / "clients.json"
    ids = {
        "bl": vtn_clients.add(path, "bl"), "cpo": vtn_clients.add(path, "ven", ven_name=CPO),
        "other": vtn_clients.add(path, "ven", ven_name=OTHER_CPO),
    }  # fmt: skip
    url = f"sqlite:///{tmp_path / 'vtn.sqlite'}"
    client = TestClient(build_app(Vtn(open_store(url), Clients(path))))
    tokens = {}
    for name, (client_id, secret) in ids.items():
        answer = client.post("/auth/token", data={"grant_type": "client_credentials", "client_id": client_id,
                                                  "client_secret": secret})  # fmt: skip
        assert answer.status_code == 200, answer.text
        tokens[name] = {"Authorization": f"Bearer {answer.json()['access_token']}"}
    return client, tokens, ids, url, path


def program():
    return {"programName": "gac", "programType": gac.PROGRAM_TYPE, "retailerName": DSO, "bindingEvents": True}


def limits_event(program_id, connection, kw=100.0):
    published = datetime.now(UTC)
    start, end = gac.two_local_days(published)
    n = (end - start) // gac.INTERVAL
    return gac.capacity_event(program_id, [connection], published, [kw] * n, [kw / 2] * n)


def seeded(client, tokens):
    created = client.post("/programs", json=program(), headers=tokens["bl"])
    assert created.status_code == 201, created.text
    program_id = created.json()["id"]
    for ven, connection in ((CPO, MINE), (OTHER_CPO, THEIRS)):
        body = {"venName": ven, "targets": [{"type": gac.TARGET_TYPE, "values": [connection]}]}
        assert client.post("/vens", json=body, headers=tokens["bl"]).status_code == 201
    for connection in (MINE, THEIRS):
        answer = client.post("/events", json=limits_event(program_id, connection), headers=tokens["bl"])
        assert answer.status_code == 201, answer.text
    return program_id


def test_each_client_reads_and_writes_only_what_its_role_allows(vtn):
    client, tokens, *_ = vtn
    program_id = seeded(client, tokens)
    mine = client.get("/events", headers=tokens["cpo"]).json()
    assert [e["targets"][0]["values"] for e in mine] == [[MINE]]  # not the other CPO's connection
    assert len(client.get("/events", headers=tokens["bl"]).json()) == 2
    theirs = client.get("/events", headers=tokens["other"]).json()[0]["id"]
    assert client.get(f"/events/{theirs}", headers=tokens["cpo"]).status_code == 404
    assert client.post("/events", json=limits_event(program_id, MINE), headers=tokens["cpo"]).status_code == 403
    assert client.post("/programs", json=program(), headers=tokens["cpo"]).status_code == 403
    assert [v["venName"] for v in client.get("/vens", headers=tokens["cpo"]).json()] == [CPO]
    report = {"programID": program_id, "eventID": mine[0]["id"], "reportName": "import", "resources": []}
    assert client.post("/reports", json=report | {"clientName": OTHER_CPO}, headers=tokens["cpo"]).status_code == 201
    assert [r["clientName"] for r in client.get("/reports", headers=tokens["bl"]).json()] == [CPO]  # not forgeable
    assert client.get("/reports", headers=tokens["other"]).json() == []


def test_missing_forged_and_expired_tokens_get_401_problems(vtn):
    client, _, ids, url, path = vtn
    for headers in ({}, {"Authorization": "Bearer forged"}, {"Authorization": "Basic eDp5"}):
        answer = client.get("/programs", headers=headers)
        assert answer.status_code == 401 and answer.headers["content-type"] == "application/problem+json"
        assert answer.json()["status"] == 401 and answer.headers["www-authenticate"] == "Bearer"
    wrong = client.post("/auth/token", data={"grant_type": "client_credentials", "client_id": ids["cpo"][0],
                                             "client_secret": "guess"})  # fmt: skip
    assert wrong.status_code == 401 and wrong.json()["error"] == "invalid_client"
    short = TestClient(build_app(Vtn(open_store(url), Clients(path, token_ttl_s=0.2))))
    issued = short.post("/auth/token", data={"grant_type": "client_credentials", "client_id": ids["bl"][0],
                                             "client_secret": ids["bl"][1]}).json()["access_token"]  # fmt: skip
    assert short.get("/programs", headers={"Authorization": f"Bearer {issued}"}).status_code == 200
    time.sleep(0.3)
    assert short.get("/programs", headers={"Authorization": f"Bearer {issued}"}).status_code == 401


def test_a_malformed_event_is_refused_with_every_reason_and_never_served(vtn):
    client, tokens, *_ = vtn
    program_id = seeded(client, tokens)
    bad = limits_event(program_id, MINE)
    bad["intervals"][3]["payloads"][0]["values"] = [float("-1")]
    bad["payloadDescriptors"][0]["units"] = "kW"
    bad["intervals"].pop()
    answer = client.post("/events", json=bad, headers=tokens["bl"])
    assert answer.status_code == 400 and answer.headers["content-type"] == "application/problem+json"
    problems = answer.json()["problems"]
    assert any("units" in p for p in problems) and any("intervals[3]" in p for p in problems)
    assert any("not the two local days" in p for p in problems)
    assert len(client.get("/events", headers=tokens["bl"]).json()) == 2
    nan = json.dumps(limits_event(program_id, MINE)).replace("100.0", "NaN", 1)
    refused = client.post("/events", content=nan, headers=tokens["bl"] | {"Content-Type": "application/json"})
    assert refused.status_code == 400
    assert client.post("/programs", json=program() | {"retailerName": "123"}, headers=tokens["bl"]).status_code == 400


def test_a_subscriber_is_notified_of_its_own_events_only_and_the_state_survives_a_restart(vtn):
    client, tokens, ids, url, path = vtn
    received: list[dict] = []

    class Hook(http.server.BaseHTTPRequestHandler):
        def do_POST(self):
            received.append(json.loads(self.rfile.read(int(self.headers["Content-Length"]))))
            self.send_response(200)
            self.end_headers()

        def log_message(self, *_):
            pass

    port = free_port()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    wanted = {"objects": ["EVENT"], "operations": ["POST", "PUT"], "callbackUrl": f"http://127.0.0.1:{port}/hook"}
    body = {"programID": "any", "clientName": "x", "objectOperations": [wanted]}
    assert client.post("/subscriptions", json=body, headers=tokens["cpo"]).status_code == 201
    seeded(client, tokens)
    deadline = time.monotonic() + 10
    while not received and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    server.shutdown()
    assert [n["object"]["targets"][0]["values"] for n in received] == [[MINE]]  # not the other CPO's event
    again = TestClient(build_app(Vtn(open_store(url), Clients(path))))
    token = again.post("/auth/token", data={"grant_type": "client_credentials", "client_id": ids["bl"][0],
                                            "client_secret": ids["bl"][1]}).json()["access_token"]  # fmt: skip
    assert len(again.get("/events", headers={"Authorization": f"Bearer {token}"}).json()) == 2


@contextlib.contextmanager
def served(url, path):
    """The VTN on this database and clients file over real HTTP on loopback (uvicorn in a thread): its base URL."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(build_app(Vtn(open_store(url), Clients(path))), host="127.0.0.1",
                                           port=free_port(), log_level="warning"))  # fmt: skip
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{server.config.port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_toadr3_a_client_this_project_did_not_write_reads_its_events_over_http(vtn):
    import aiohttp
    import toadr3

    client, tokens, ids, url, path = vtn
    program_id = seeded(client, tokens)

    async def as_the_cpo():
        async with aiohttp.ClientSession() as session:
            token = await toadr3.acquire_access_token(
                session, f"{base}/auth/token", "client_credentials", {"scope": "ven"},
                client_id=ids["cpo"][0], client_secret=ids["cpo"][1],
            )  # fmt: skip
            programs = await toadr3.get_programs(session, base, token)
            events = await toadr3.get_events(session, base, token, program_id=program_id)
            return programs, events

    with served(url, path) as base:
        programs, events = asyncio.run(as_the_cpo())
    assert [p.program_type for p in programs] == [gac.PROGRAM_TYPE]
    assert len(events) == 1 and events[0].targets[0].values == [MINE]
    assert events[0].payload_descriptors[0].payload_type == gac.IMPORT_LIMIT and len(events[0].intervals) >= 188


@pytest.mark.parametrize("published", [datetime(2026, 6, 10, 9, tzinfo=UTC), datetime(2026, 3, 27, 9, tzinfo=UTC),
                                       datetime(2026, 10, 24, 9, tzinfo=UTC)])  # fmt: skip
def test_the_congestion_profile_cuts_16_00_to_20_30_local_on_both_days_whatever_their_length(published):
    from dso_feed.vtn.publish import congestion_profile

    limits = congestion_profile(published, 400.0, 150.0)
    start, end = gac.two_local_days(published)
    assert len(limits) == (end - start) // gac.INTERVAL and limits.count(150.0) == 2 * 18  # 4.5 h a day
    cut_starts = [start + k * gac.INTERVAL for k, (a, b) in enumerate(zip([400.0, *limits], limits, strict=False))
                  if a != b and b == 150.0]  # fmt: skip
    assert [t.astimezone(gac.LOCAL).strftime("%H:%M") for t in cut_starts] == ["16:00", "16:00"]


def test_the_dsos_publisher_writes_program_ven_and_limits_that_the_cpo_then_reads(vtn):
    from dso_feed.vtn.publish import Publisher, congestion_profile

    client, tokens, ids, url, path = vtn
    with served(url, path) as base:
        publisher = Publisher(base, *ids["bl"])
        program = publisher.program(DSO)
        assert publisher.program(DSO)["id"] == program["id"]  # published once
        publisher.ven(CPO, [MINE])
        now = datetime.now(UTC)
        publisher.limits(program["id"], [MINE], congestion_profile(now, 400.0, 150.0), published_at=now)
    (read,) = client.get("/events", headers=tokens["cpo"]).json()
    assert {i["payloads"][0]["values"][0] for i in read["intervals"]} == {400.0, 150.0}
    assert gac.event_problems(read, published_at=now) == []
