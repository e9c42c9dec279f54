"""Interop with an OCPP implementation this project did not write: charge points on the npm package ``ocpp-rpc``
in strictMode (every call and answer either way validated against its own copy of the OCPP schemas), on the
external ports of the real stack, through a replayed day. Node and npm come from Debian's packages (`make test`
installs them when missing); ``tests/stack/interop/package-lock.json`` pins the library."""

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from stack.local import LocalStack
from tests.stack.test_stack import free_port, replay, stack_config  # noqa: F401 - replay is a fixture

pytestmark = pytest.mark.stack
INTEROP = Path(__file__).resolve().parent / "interop"
MAX_KW = {"ocpp2.1": 11.0, "ocpp2.0.1": 11.0, "ocpp1.6": 22.0}
"""What each ocpp-rpc EV announces (charge and discharge), which the CSMS must never exceed; 1.6 announces
nothing, so there the bound is the EVSE's rating."""


@pytest.fixture(scope="module")
def node():
    found = shutil.which("node")
    assert found is not None, "node is missing: sudo apt-get install -y nodejs npm (make test installs them as root)"
    if not (INTEROP / "node_modules" / "ocpp-rpc").is_dir():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=INTEROP, check=True, capture_output=True)
    return found


class RpcStation:
    """One ocpp-rpc charge point process on an external port."""

    def __init__(self, node, card_path, protocol, token, out):
        self.out = out
        self.process = subprocess.Popen(
            [node, str(INTEROP / "station.js"), "--card", str(card_path), "--protocol", protocol, "--token", token,
             "--max-kw", str(MAX_KW[protocol]), "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip

    def wait_ready(self, timeout_s=60.0):
        deadline = time.monotonic() + timeout_s
        while not Path(str(self.out) + ".ready").exists():
            assert self.process.poll() is None, self.process.stdout.read()
            assert time.monotonic() < deadline, "the ocpp-rpc station did not get ready"
            time.sleep(0.1)

    def stop(self):
        self.process.send_signal(signal.SIGTERM)
        self.process.wait(timeout=30)
        return json.loads(self.out.read_text())


@pytest.mark.parametrize("protocols", [{7: "ocpp2.1", 9: "ocpp2.0.1", 11: "ocpp1.6"}])
def test_strict_ocpp_rpc_stations_run_a_day_with_no_schema_failure_and_active_profiles_within_limits(
    tmp_path,
    replay,  # noqa: F811 - the fixture imported above
    node,
    protocols,
):
    path, day = replay
    config = stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port(),
                          external_charge_points=tuple(protocols), step_seconds=0.25)  # fmt: skip
    stations = {}
    with LocalStack(config) as stack:

        def plug_in():
            for charger, protocol in protocols.items():
                stations[charger] = RpcStation(node, config.charge_points / f"{charger}.json", protocol,
                                               f"EV{charger:06d}", tmp_path / f"rpc{charger}.json")  # fmt: skip
            for station in stations.values():
                station.wait_ready()

        stack.start_all(before_simulator=plug_in)
        summary = stack.wait_simulator(timeout_s=300)
        reports = {charger: station.stop() for charger, station in stations.items()}
    assert summary["missed_setpoints"] == 0
    for charger, report in reports.items():
        assert report["strict_failures"] == [] and report["call_errors"] == [], (charger, report)
        assert report["boot_status"] == "Accepted" and report["token_status"] == "Accepted"
        assert report["profiles"] >= day.n_steps - 3, (charger, report["profiles"])
        assert report["active"] == report["profiles"], report["inactive"][:3]  # active in the station's clock
        assert report["over_limit"] == 0 and 0 < report["max_abs_watts"] <= MAX_KW[report["protocol"]] * 1000
    csms = json.loads((tmp_path / "stack" / "csms_summary.json").read_text())
    assert all(key.split(":")[0] not in ("CP0007", "CP0009", "CP0011") for key in csms["refused_frames"]), csms
    # The announced limits reached the agent with the fleet telemetry: it decided within them, nothing to cut.
    assert not any(key.startswith(("CP0007:ev_max", "CP0009:ev_max")) for key in csms["limited"]), csms["limited"]
