"""The launcher ends within 10 s of Ctrl-C or SIGTERM whatever it is doing: pacing a day, or waiting for external
charge points (issue 33, item 7)."""

import signal
import subprocess
import sys
import threading
import time

import pytest

from benchmarks.common import free_port
from simulator.physics import feeders, scenario

pytestmark = pytest.mark.stack

ENDS_WITHIN_S = 10.0


def launcher(tmp_path, *extra):
    day = scenario.generate(feeders.load("34bus"), seed=17, n_chargers=150, n_steps=40, start="2020-08-03 05:00")
    path = tmp_path / "day.npz"
    scenario.save_scenarios(path, [day])
    ports = [free_port() for _ in range(3)]
    command = [
        sys.executable, "-m", "stack.launch", "--out", str(tmp_path / "demo"), "--scenario-file", str(path),
        "--router-port", str(ports[0]), "--http-port", str(ports[1]), "--csms-port", str(ports[2]),
        "--csms-metrics-port", str(free_port()), "--feed-metrics-port", "0", "--simulator-metrics-port", "0",
        "--supervisor-metrics-port", "0", "--policy", "cafap", *extra,
    ]  # fmt: skip
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for_line(process, text, timeout_s=180.0):
    """Read the launcher's output until a line holds ``text``; returns everything read."""
    seen: list[str] = []
    found = threading.Event()

    def read():
        assert process.stdout is not None
        for line in process.stdout:
            seen.append(line)
            if text in line:
                found.set()
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert found.wait(timeout_s), "".join(seen)[-3000:]
    return seen


def assert_stops(process, signum):
    sent = time.monotonic()
    process.send_signal(signum)
    try:
        output, _ = process.communicate(timeout=30)
    finally:
        process.kill()
    took = time.monotonic() - sent
    print(f"{signal.Signals(signum).name}: the launcher ended {took:.1f} s after the signal")
    assert took < ENDS_WITHIN_S, output[-2000:]
    assert process.returncode == 128 + signum and f"stopped by {signal.Signals(signum).name}" in output


def test_ctrl_c_during_a_paced_day_ends_the_launcher(tmp_path):
    process = launcher(tmp_path, "--step-seconds", "2")
    wait_for_line(process, "stack up")
    time.sleep(3)  # into the day
    assert_stops(process, signal.SIGINT)


def test_sigterm_while_waiting_for_external_charge_points_ends_the_launcher(tmp_path):
    process = launcher(tmp_path, "--external-charge-points", "3", "--external-wait-s", "120")
    wait_for_line(process, "waits for charge point")
    assert_stops(process, signal.SIGTERM)
