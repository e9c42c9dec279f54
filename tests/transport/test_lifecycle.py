"""A service exits within a bounded time of SIGTERM whatever holds it: `services.lifecycle`'s exit deadline, on a
real process with the shared entry point (`run_service`)."""

import logging
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from services.lifecycle import EXIT_FORCED

DEADLINE_S = 1.0
SERVICE = """
import sys, threading, time
from pydantic_settings import BaseSettings
from services import lifecycle

lifecycle.SHUTDOWN_DEADLINE_S = {deadline}
BEHAVIOUR = {behaviour!r}

class Settings(BaseSettings):
    pass

def run(settings, stop):
    print("ready", flush=True)
    if BEHAVIOUR == "closes":
        stop.wait()
    elif BEHAVIOUR == "never-returns":  # a close that hangs (a peer that vanished mid-handshake)
        stop.wait()
        threading.Event().wait()
    elif BEHAVIOUR == "thread-holds-exit":  # run returns, a non-daemon thread keeps the interpreter alive
        threading.Thread(target=threading.Event().wait).start()
        stop.wait()

lifecycle.run_service(Settings, "probe", run)
"""


def start(tmp_path, behaviour):
    script = tmp_path / "service.py"
    script.write_text(textwrap.dedent(SERVICE.format(deadline=DEADLINE_S, behaviour=behaviour)))
    process = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert process.stdout.readline().strip() == "ready"
    return process


@pytest.mark.parametrize(
    "behaviour, status",
    [("closes", 0), ("never-returns", EXIT_FORCED), ("thread-holds-exit", EXIT_FORCED)],
)
def test_a_service_exits_within_its_deadline_of_sigterm_whatever_holds_it(tmp_path, behaviour, status):
    process = start(tmp_path, behaviour)
    started = time.monotonic()
    process.send_signal(signal.SIGTERM)
    # The deadline, then one scheduling slice of a loaded machine for the watchdog thread to run.
    _, stderr = process.communicate(timeout=DEADLINE_S + 5)
    assert process.returncode == status, stderr
    assert time.monotonic() - started < DEADLINE_S + 5
    if status == EXIT_FORCED:
        assert f"did not close within {DEADLINE_S:.0f} s of the stop signal" in stderr
    else:
        assert time.monotonic() - started < DEADLINE_S, "a service that closes is not held to its deadline"


def test_a_second_signal_keeps_the_first_deadline(tmp_path):
    process = start(tmp_path, "never-returns")
    process.send_signal(signal.SIGINT)
    time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=DEADLINE_S + 5)
    assert process.returncode == EXIT_FORCED and stderr.count("shutting down") == 1


@pytest.mark.parametrize(
    "outside, shown",
    [
        ("evil\n12:00:00 csms INFO forged", "evil\\n12:00:00 csms INFO forged"),
        ("a\rb", "a\\rb"),
        ("\x1b[2Jclear", "\\x1b[2Jclear"),
        ("line\u2028separator", "line\\u2028separator"),
        ("tab\tstays é", "tab\tstays é"),
    ],
)
def test_text_from_outside_cannot_forge_a_log_line(outside, shown):
    """A charge point's vendorName with a newline (issue 33): one line, the characters escaped."""
    from services.lifecycle import EscapeControl

    record = logging.LogRecord("csms", logging.INFO, __file__, 1, "boot from vendor %s", (outside,), None)
    assert EscapeControl().filter(record)
    assert record.getMessage() == f"boot from vendor {shown}"
