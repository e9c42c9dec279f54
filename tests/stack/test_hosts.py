"""The stack across two hosts: network namespaces of their own, joined by a veth pair, that the test creates and
removes (`ip netns`, needs root). Host A runs the first router, site1's DSO feed and simulator and the agent;
host B the second router and site2's feed and simulator; the routers are a mesh over the veth link (mutual TLS,
the router certificate naming both hosts' addresses). Cutting the link partitions site2 from its agent: site2's
simulator goes to its documented fallback (no setpoints within SIM_SETPOINT_TIMEOUT_S: the chargers idle at 0 kW
for that step, counted), site1 goes on; once the link is back, site2 is steered again and both days finish with
every step applied and recorded."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services import certs
from services.records import Records, connect
from stack.local import SERVICE_COMMANDS, StackConfig

pytestmark = pytest.mark.stack
ROOT = Path(__file__).resolve().parents[2]
STEPS = 96
ADDRESS = {"a": "10.77.0.1", "b": "10.77.0.2"}
PLACEMENT = {
    "router": "a", "dso_feed@site1": "a", "cpo_agent": "a", "simulator@site1": "a",
    "router@2": "b", "dso_feed@site2": "b", "simulator@site2": "b",
}  # fmt: skip
PARTITION_S = 12.0


def ip(*args):
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def hosts():
    """Two namespaces and the veth pair between them; removed afterwards whatever happened."""
    if os.geteuid() != 0:
        pytest.skip("ip netns needs root")  # the CI machine runs as root: there this test runs
    tag = os.getpid() % 100000
    ns = {"a": f"v2g-a-{tag}", "b": f"v2g-b-{tag}"}
    veth = {"a": f"va{tag}", "b": f"vb{tag}"}
    try:
        for side in "ab":
            ip("netns", "add", ns[side])
        ip("link", "add", veth["a"], "type", "veth", "peer", "name", veth["b"])
        for side in "ab":
            ip("link", "set", veth[side], "netns", ns[side])
            ip("-n", ns[side], "addr", "add", f"{ADDRESS[side]}/24", "dev", veth[side])
            ip("-n", ns[side], "link", "set", veth[side], "up")
            ip("-n", ns[side], "link", "set", "lo", "up")
        yield ns, veth
    finally:
        for side in "ab":
            subprocess.run(["ip", "netns", "del", ns[side]], capture_output=True)


def environment(config, name):
    """The process's environment from the stack's, with the router of its own host (and the mesh's link)."""
    env = config.environment(name)
    base = name.partition("@")[0]
    if base == "router":
        env["ROUTER_LISTEN"] = "tls/0.0.0.0:7447"  # inside its namespace: its loopback and its veth only
        env["ROUTER_PEERS"] = json.dumps([f"tls/{ADDRESS['a']}:7447"] if name == "router@2" else [])
        env["ROUTER_MESH"] = "true"
    else:
        prefix = {"dso_feed": "DSO_FEED_", "cpo_agent": "CPO_AGENT_", "simulator": "SIM_"}[base]
        env[f"{prefix}ROUTER"] = "tls/127.0.0.1:7447"
    return env


def decided(config):
    try:
        rows = Records(connect(config.records_url)).decisions()
    except Exception:  # not created yet
        return {}
    out = {}
    for row in rows:
        out.setdefault(row["site"], []).append(row)
    return out


def test_a_partitioned_site_falls_back_the_other_goes_on_and_both_are_steered_after_it_heals(tmp_path, hosts):
    ns, veth = hosts
    names = [*certs.ALL_IDENTITIES, *(certs.site_identity("simulator", site) for site in ("site1", "site2"))]
    folder = certs.issue(tmp_path / "certs", names, router_names=list(ADDRESS.values())).folder
    config = StackConfig(
        out=tmp_path / "stack", sites="34bus:2", steps=STEPS, chargers_via="zenoh", routers=2, step_seconds=0.3,
        certs=folder, extra={"simulator": {"wait_for_peers_s": 60}},
    )  # fmt: skip
    for site in ("site1", "site2"):
        config.site_out(site).mkdir(parents=True)
    processes = {}

    def start(name):
        log = open(config.out / f"{name}.log", "ab")  # noqa: SIM115 - closed with the process
        command = [
            "ip",
            "netns",
            "exec",
            ns[PLACEMENT[name]],
            sys.executable,
            *SERVICE_COMMANDS[name.partition("@")[0]][1:],
        ]
        processes[name] = subprocess.Popen(
            command, env=environment(config, name), stdout=log, stderr=subprocess.STDOUT, cwd=ROOT
        )

    try:
        for name in ("router", "router@2", "dso_feed@site1", "dso_feed@site2", "cpo_agent"):
            start(name)
        deadline = time.monotonic() + 120
        while "running pi_td3" not in (config.out / "cpo_agent.log").read_text(errors="replace"):
            assert time.monotonic() < deadline and processes["cpo_agent"].poll() is None, "the agent did not start"
            time.sleep(0.2)
        start("simulator@site1")
        start("simulator@site2")
        while len(decided(config).get("site2", [])) < 16:
            assert time.monotonic() < deadline, "site2 is not steered across the mesh"
            time.sleep(0.2)
        before = {site: len(rows) for site, rows in decided(config).items()}
        ip("-n", ns["a"], "link", "set", veth["a"], "down")  # the partition
        time.sleep(PARTITION_S)
        during = {site: len(rows) for site, rows in decided(config).items()}
        ip("-n", ns["a"], "link", "set", veth["a"], "up")
        for name in ("simulator@site1", "simulator@site2"):
            assert processes[name].wait(timeout=240) == 0, f"{name} did not finish its day"
        rows = decided(config)
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.terminate()
        for process in processes.values():
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
    summaries = {s: json.loads((config.site_out(s) / "summary.json").read_text()) for s in ("site1", "site2")}
    missed = {site: summary["missed_setpoints"] for site, summary in summaries.items()}
    print(f"partition of {PARTITION_S:.0f} s: decisions before/during {before}/{during}; missed setpoints {missed}")
    assert during["site1"] - before["site1"] >= 20  # site1 went on through the partition
    assert during["site2"] - before["site2"] <= 2  # site2 could not be steered from the other side
    for site, summary in summaries.items():
        assert summary["steps"] == STEPS, site  # every step of both days was applied
        steps = [r["step"] for r in rows[site]]
        assert len(steps) == len(set(steps)) == STEPS - summary["missed_setpoints"], site
        assert rows[site][-1]["step"] == STEPS - 1 and rows[site][-1]["mode"] == "normal", site  # steered again
    assert summaries["site1"]["missed_setpoints"] <= 1
    assert summaries["site2"]["missed_setpoints"] >= 2  # the partition's steps, idle at 0 kW
