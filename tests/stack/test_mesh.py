"""A mesh of two zenoh routers (`--routers 2`), each with the access control, peered over mutual TLS with the
router_link certificate: the services split between them, traffic crosses the mesh, a router that dies sends its
services to the other, and once it returns the mesh heals."""

import time

import pytest

from benchmarks.common import free_port
from services.zenoh_session import TlsFiles, ZenohSession
from stack.local import LocalStack, StackConfig

pytestmark = pytest.mark.stack
STEPS = 64
MISSED_AT_MOST = 6
"""Steps of 0.25 s that may go without setpoints while the agent's session moves to the other router (the
simulator waits 2 s for a step's setpoints; measured: see the note on #23)."""


def test_a_router_dies_its_services_move_to_the_other_and_the_mesh_heals(tmp_path):
    base = free_port(2)  # the mesh's routers listen on base and base + 1
    config = StackConfig(
        out=tmp_path / "stack", steps=STEPS, chargers_via="zenoh", routers=2, step_seconds=0.25,
        router_port=base, http_port=free_port(),
    )  # fmt: skip
    assert config.services == ("router", "router@2", "dso_feed", "cpo_agent", "simulator")
    # The feed and the simulator on the first router, the agent on the second: every step crosses the mesh.
    assert config.routers_of("cpo_agent").split(",")[0].endswith(f":{base + 1}")
    assert config.routers_of("simulator").split(",")[0].endswith(f":{base}")
    with LocalStack(config) as stack:
        stack.start_all()
        deadline = time.monotonic() + 60
        while stack.get_json("/status")["step"] < 16 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert stack.get_json("/status")["mode"] == "normal"  # decided across the mesh
        # Each router keeps its own clients to their grants: a feed step put as the simulator on the second
        # router reaches no one on the first (the relay carries only what an edge allowed in).
        forged = b"forged feed step"
        with (
            ZenohSession(config.router_endpoints[0], tls=TlsFiles.of(stack.config.certs, "cpo_agent")) as probe,
            ZenohSession(config.router_endpoints[1], tls=TlsFiles.of(stack.config.certs, "simulator")) as forger,
        ):
            probe.subscribe("dso/34bus/step", capacity=256)
            time.sleep(0.5)
            for _ in range(3):
                forger.publish("dso/34bus/step", forged)
            time.sleep(1.0)
            seen = []
            while (sample := probe.next(timeout_s=0.1)) is not None:
                seen.append(sample.payload)
        assert seen and forged not in seen  # the real feed's steps arrive, the forged ones do not
        stack.kill("router@2")
        while stack.get_json("/status")["step"] < 40 and time.monotonic() < deadline + 60:
            time.sleep(0.1)
        stack.start("router@2")  # it returns: a client of it reaches the agent, now on the first router
        healed = None
        with ZenohSession(config.router_endpoints[1], tls=TlsFiles.of(stack.config.certs, "simulator")) as probe:
            for _ in range(40):
                if probe.alive("alive/site1/cpo_agent", timeout_s=0.5):
                    healed = True
                    break
                time.sleep(0.25)
        summary = stack.wait_simulator(timeout_s=120)
        status = stack.get_json("/status")
    assert healed, "a client of the returned router does not see the agent across the mesh"
    assert summary["steps"] == STEPS and summary["rejected"] == {}
    assert summary["missed_setpoints"] <= MISSED_AT_MOST
    assert status["decisions"].get("normal", 0) >= STEPS - MISSED_AT_MOST
