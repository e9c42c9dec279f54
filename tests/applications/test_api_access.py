"""The operator's API behind a login (`cpo_agent.service.auth`): every route answers a missing, forged, revoked or
expired token with 401 and a wrong role with 403; the right role gets its answer; the dashboard logs in with a
form and keeps the token in an HttpOnly cookie; a foreign Host is refused; the token file holds hashes only."""

from __future__ import annotations

import json
import stat
from datetime import UTC, datetime, timedelta

import pytest
from fastapi.testclient import TestClient

from cpo_agent.service import auth
from cpo_agent.service.auth import Access, TokenFile
from cpo_agent.service.routes import build_app
from tests.applications.test_agent_api import POLICY_INFO, agent  # noqa: F401  (the fixture)

ROUTES = {
    # path: the roles that may read it
    "/": {"operator", "dso", "viewer"},
    "/events": {"operator", "dso", "viewer"},
    "/status": {"operator", "dso", "viewer"},
    "/sites": {"operator", "dso", "viewer"},
    "/sites/site1/status": {"operator", "dso", "viewer"},
    "/setpoints/latest": {"operator", "dso"},
    "/voltages/latest": {"operator", "dso"},
    "/feed/latest": {"operator", "dso"},
    "/decisions": {"operator", "dso"},
    "/chargers": {"operator"},
    "/chargers/0": {"operator"},
    "/sessions": {"operator"},
    "/sessions.csv": {"operator"},
    "/sessions/tx0": {"operator"},
}
OPEN = ("/health", "/static/plotly.min.js")
"""Open: a liveness probe and a public chart library carry no token."""
LOOPBACK_ONLY = ("/metrics",)
"""Open to a client on loopback (a scraper on the host), any role's token from elsewhere (the test client is
"elsewhere": not an address)."""


@pytest.fixture
def guarded(agent, tmp_path):  # noqa: F811
    controller, *_ = agent
    path = tmp_path / "tokens.json"
    tokens = {role: auth.issue(path, role) for role in auth.ROLES}
    tokens["expired"] = auth.issue(path, "operator", name="old", days=-1)
    tokens["revoked"] = auth.issue(path, "operator", name="gone")
    assert auth.revoke(path, "gone")
    app = build_app(controller, POLICY_INFO, access=Access(TokenFile(path)))
    return TestClient(app), tokens, path


def status_of(client, path, token=None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    if path == "/events":  # a stream: its headers are the answer
        with client.stream("GET", path, headers=headers) as answer:
            return answer.status_code
    return client.get(path, headers=headers).status_code


def test_every_route_refuses_a_missing_forged_revoked_or_expired_token_and_a_wrong_role(guarded):
    client, tokens, _ = guarded
    for path, roles in ROUTES.items():
        for token in (None, "forged-" + tokens["operator"][7:], tokens["expired"], tokens["revoked"]):
            assert status_of(client, path, token) == 401, (path, token)
        for role in auth.ROLES:
            code = status_of(client, path, tokens[role])
            if role in roles:
                assert code not in (401, 403), (path, role, code)  # 200, or 404 where there is nothing yet
            else:
                assert code == 403, (path, role, code)
    for path in OPEN:
        assert status_of(client, path) == 200, path
    for path in LOOPBACK_ONLY:
        assert status_of(client, path) == 401 and status_of(client, path, tokens["viewer"]) == 200, path
        on_host = TestClient(client.app, client=("127.0.0.1", 50000))
        assert status_of(on_host, path) == 200, path
    assert client.get("/status", headers={"Authorization": "Basic x"}).status_code == 401
    assert client.get("/status").headers["www-authenticate"] == "Bearer"


def test_the_dashboard_logs_in_with_a_form_into_an_httponly_cookie(guarded):
    client, tokens, _ = guarded
    login = client.get("/")
    assert login.status_code == 401 and 'name="token"' in login.text and "Site site1" not in login.text
    refused = client.post("/login", data={"token": "nope"}, follow_redirects=False)
    assert refused.status_code == 401 and "not valid" in refused.text
    accepted = client.post("/login", data={"token": tokens["viewer"]}, follow_redirects=False)
    cookie = accepted.headers["set-cookie"]
    assert accepted.status_code == 303 and "HttpOnly" in cookie and "SameSite=strict" in cookie
    assert "Site site1" in client.get("/").text  # the cookie logs the browser in
    assert client.get("/status").status_code == 200 and client.get("/sessions").status_code == 403
    client.post("/logout")
    assert client.get("/status").status_code == 401


def test_a_foreign_host_is_refused_and_the_token_file_holds_hashes_owner_only(guarded):
    client, tokens, path = guarded
    answer = client.get("/health", headers={"Host": "evil.example"})
    assert answer.status_code == 400
    text = path.read_text()
    assert all(token not in text for token in tokens.values())
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    entries = json.loads(text)["tokens"]
    assert {e["role"] for e in entries.values()} == set(auth.ROLES) and len(entries) == 4  # "gone" revoked


def test_a_token_expires_at_its_time_and_the_file_is_read_again_when_it_changes(tmp_path):
    path = tmp_path / "tokens.json"
    token = auth.issue(path, "dso", name="week", days=7)
    tokens = TokenFile(path)
    assert tokens.grant(token).role == "dso"
    assert tokens.grant(token, now=datetime.now(UTC) + timedelta(days=8)) is None
    auth.revoke(path, "week")
    assert tokens.grant(token) is None
    path.write_text("{half a file")  # an editor mid-save: the last good read stands, no crash
    assert tokens.grant(token) is None
    with pytest.raises(ValueError, match="role"):
        auth.issue(path.with_name("other.json"), "admin")  # type: ignore[arg-type]


def test_the_token_cli_issues_lists_and_revokes(tmp_path, capsys):
    path = tmp_path / "tokens.json"
    runner = pytest.importorskip("typer.testing").CliRunner()
    issued = runner.invoke(auth.app, ["issue", "--file", str(path), "--role", "viewer", "--name", "wall"])
    token = issued.stdout.strip()
    assert issued.exit_code == 0 and TokenFile(path).grant(token).name == "wall"
    listed = runner.invoke(auth.app, ["list", "--file", str(path)])
    assert listed.stdout.split("\t")[:2] == ["wall", "viewer"] and token not in listed.stdout
    assert runner.invoke(auth.app, ["revoke", "--file", str(path), "wall"]).exit_code == 0
    assert runner.invoke(auth.app, ["revoke", "--file", str(path), "wall"]).exit_code == 1


def test_the_api_listens_beyond_loopback_over_tls_only_unless_insecure(tmp_path, caplog):
    """Loopback: plain HTTP (with the login). Beyond: the run's cpo_agent_https certificate, or the configured
    pair; neither is a refusal that says what to do; insecure mode serves plain HTTP there and says so."""
    from cpo_agent.service.config import AgentSettings
    from cpo_agent.service.listening import PlainBeyondLoopback, api_tls, loopback
    from services import certs

    assert [loopback(h) for h in ("127.0.0.1", "127.0.0.9", "localhost", "[::1]", "0.0.0.0", "10.1.2.3")] == [
        True, True, True, True, False, False,
    ]  # fmt: skip
    assert api_tls(AgentSettings(http_host="127.0.0.1")) is None
    with pytest.raises(PlainBeyondLoopback, match=r"beyond loopback.*services\.certs"):
        api_tls(AgentSettings(http_host="0.0.0.0"))
    folder = certs.issue(tmp_path / "certs", [certs.API_SERVER]).folder
    assert api_tls(AgentSettings(http_host="0.0.0.0", certs=folder)) == (
        folder / "cpo_agent_https.pem", folder / "cpo_agent_https.key",
    )  # fmt: skip
    mine = (tmp_path / "mine.pem", tmp_path / "mine.key")
    assert api_tls(AgentSettings(http_host="0.0.0.0", http_tls_cert=mine[0], http_tls_key=mine[1])) == mine
    with pytest.raises(PlainBeyondLoopback, match="both"):
        api_tls(AgentSettings(http_host="127.0.0.1", http_tls_cert=mine[0]))
    assert api_tls(AgentSettings(http_host="0.0.0.0", insecure=True, router="tcp/127.0.0.1:7447")) is None
    assert "INSECURE MODE: the API listens on 0.0.0.0 beyond loopback over plain HTTP" in caplog.text
