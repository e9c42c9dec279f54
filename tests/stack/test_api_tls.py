"""The agent's API beyond loopback, as real processes: the launcher's --http-host 0.0.0.0 serves it over HTTPS with
the run's own certificate (trusted through <out>/certs/ca.pem) and still behind the login; plain HTTP gets no
answer; an agent told to listen there without a certificate refuses to start and says how to give it one."""

import os
import ssl
import subprocess
import sys
import urllib.error
import urllib.request

import pytest

from benchmarks.common import free_port
from stack.local import LocalStack, StackConfig

pytestmark = pytest.mark.stack


def test_beyond_loopback_the_api_is_https_with_the_runs_certificate_and_its_login(tmp_path):
    config = StackConfig(
        out=tmp_path / "stack", steps=8, chargers_via="zenoh", http_host="0.0.0.0",
        router_port=free_port(), http_port=free_port(),
    )  # fmt: skip
    with LocalStack(config) as stack:
        stack.start_all()
        assert stack.url("/status").startswith("https://127.0.0.1:")
        status = stack.get_json("/status")  # over HTTPS, verified against the run's CA, with the operator's token
        trusted = stack.api_context()
        with pytest.raises(urllib.error.HTTPError) as anonymous:
            urllib.request.urlopen(stack.url("/status"), timeout=5, context=trusted)
        with pytest.raises((urllib.error.URLError, ConnectionError)):  # plain HTTP: no answer
            urllib.request.urlopen(f"http://127.0.0.1:{config.http_port}/health", timeout=5)
        with pytest.raises(urllib.error.URLError) as untrusted:  # the system's CAs do not vouch for it
            urllib.request.urlopen(stack.url("/health"), timeout=5, context=ssl.create_default_context())
        stack.wait_simulator(timeout_s=120)
    assert status["site"] == "site1" and anonymous.value.code == 401
    assert isinstance(untrusted.value.reason, ssl.SSLCertVerificationError)


def test_an_agent_told_to_listen_beyond_loopback_without_a_certificate_refuses_to_start(tmp_path):
    environment = {
        **os.environ, "CPO_AGENT_HTTP_HOST": "0.0.0.0", "CPO_AGENT_HTTP_PORT": str(free_port()),
        "CPO_AGENT_CERTS": str(tmp_path), "CPO_AGENT_API_TOKENS": str(tmp_path / "tokens.json"),
    }  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-m", "cpo_agent.service"], env=environment, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert "beyond loopback" in done.stderr and "--identity cpo_agent_https" in done.stderr
