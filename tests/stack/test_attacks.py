"""The trust issue's attacks on a real stack (router, DSO feed, agent, CSMS, simulator as processes): the same OCPP
day once with an honest station on port 7 and once with an attacker there, who holds valid credentials of its own
and, after each honest report, names the other stations' transactions (their ids given to it: the worst case)
with an energy register of 5e10 Wh, ends one of them, and starts a transaction with a lone-surrogate idToken.
Every honest station's records are the same in both days, every attack is refused and counted as its station's,
and the system of record stays healthy."""

import time

import orjson
import pytest

from tests.stack.test_stack import ExternalChargePoint, day_with_external_port_7, replay  # noqa: F401 (fixture)

pytestmark = pytest.mark.stack


class TakeoverChargePoint(ExternalChargePoint):
    """Charge point 7, honest in what it reports of its own, hostile to everyone else's sessions."""

    def __init__(self, card, find_victims):
        super().__init__(card)
        self.find_victims = find_victims
        """Transaction ids of other stations, read once the day has sessions (the worst case: ids known)."""
        self.victims: list[str] = []

    async def _report(self, watts):
        await super()._report(watts)
        self.victims = self.victims or self.find_victims()
        n, now = len(self.reported), self.boot_time
        frames = []
        for k, victim in enumerate(self.victims[:3]):
            updated = {"eventType": "Ended" if n == 6 and k == 0 else "Updated", "timestamp": now,
                       "triggerReason": "MeterValuePeriodic", "seqNo": 1000 + n,
                       "transactionInfo": {"transactionId": victim},
                       "meterValue": [{"timestamp": now, "sampledValue": [
                           {"value": 5e10, "measurand": "Energy.Active.Import.Register",
                            "unitOfMeasure": {"unit": "Wh"}}]}]}  # fmt: skip
            frames.append(f'[2,"t{n}-{k}","TransactionEvent",{orjson.dumps(updated).decode()}]')
        started = {"eventType": "Started", "timestamp": now, "triggerReason": "Authorized", "seqNo": 0,
                   "transactionInfo": {"transactionId": f"evil-{n}"}, "evse": {"id": 1, "connectorId": 1},
                   "idToken": {"idToken": "SURROGATE", "type": "ISO14443"}}  # fmt: skip
        text = orjson.dumps(started).decode().replace("SURROGATE", "\\ud800")  # what JSON allows, UTF-8 does not
        frames.append(f'[2,"s{n}","TransactionEvent",{text}]')
        for frame in frames:
            await self.ws.send(frame)


def honest_sessions(config):
    """Every session of a station other than 7, by (station, start), without its transaction id (a name of the
    replay), as the records hold them at the end of the day."""
    from services.records import Records, connect

    sessions = Records(connect(config.records_url)).sessions()
    return {
        (s["charge_point_id"], s["started_at"]): {k: v for k, v in s.items() if k != "transaction_id"}
        for s in sessions
        if s["charge_point_id"] != "CP0007"
    }


def test_the_same_day_with_and_without_an_attacking_station_gives_the_honest_stations_the_same_records(
    tmp_path,
    replay,  # noqa: F811 (the fixture)
):
    path, day = replay
    honest_config, *_ = day_with_external_port_7(tmp_path / "honest", path, ExternalChargePoint)
    honest = honest_sessions(honest_config)

    from services.records import Records, connect, sqlite_url

    def victims():
        sessions = Records(connect(sqlite_url(tmp_path / "attacked" / "stack" / "records.sqlite"))).sessions()
        return [s["transaction_id"] for s in sessions if s["charge_point_id"] != "CP0007"]

    attacked_config, _, hardware, summary, status = day_with_external_port_7(
        tmp_path / "attacked", path, lambda card: TakeoverChargePoint(card, victims)
    )
    attacked = honest_sessions(attacked_config)
    csms = orjson.loads((tmp_path / "attacked" / "stack" / "csms_summary.json").read_bytes())
    assert hardware.victims, "the attacker never saw a victim"
    assert attacked == honest and len(honest) > 0
    refused = csms["refused_frames"]
    print(f"honest sessions {len(honest)}, the same under attack; refused {refused}")  # the figure for the notes
    assert refused.get("CP0007:foreign_transaction", 0) >= len(hardware.victims[:3]), refused
    assert all(key.startswith("CP0007:") for key in refused), refused
    records = csms["records"]
    assert records["unexpected_errors"] == records["lost"] == records["invalid"] == 0 and records["error"] is None
    assert summary["missed_setpoints"] == 0 and status["decisions"] == {"normal": day.n_steps}


class LoginLoop:
    """Wrong passwords in CP0005's name and a scan of unknown ids, from the stations' own address, as fast as the
    CSMS answers them, on four threads: what the throttle must not turn on the honest stations."""

    def __init__(self, url, ca_file, threads=4):
        import ssl
        import threading

        self.url, self.tls, self.stop = url, ssl.create_default_context(cafile=str(ca_file)), threading.Event()
        self.attempts = 0
        self.threads = [threading.Thread(target=self._run, args=(k,), daemon=True) for k in range(threads)]

    def __enter__(self):
        for thread in self.threads:
            thread.start()
        return self

    def __exit__(self, *_):
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=10)

    def _run(self, k):
        import base64

        from websockets.sync.client import connect

        n = 0
        while not self.stop.is_set():
            n += 1
            who, password = ("CP0005", "guess") if n % 2 else (f"CP9{k}{n % 100:02d}", "x")
            token = base64.b64encode(f"{who}:{password}".encode()).decode()
            try:
                with connect(f"{self.url}/{who}", ssl=self.tls, subprotocols=["ocpp2.0.1"],
                             additional_headers={"Authorization": f"Basic {token}"}, open_timeout=5):  # fmt: skip
                    pass
            except Exception:  # refused (401, 429) or the CSMS away: try again
                time.sleep(0.01)
            self.attempts += 1


def test_a_failed_login_loop_beside_a_restarted_csms_locks_out_no_station(tmp_path, replay):  # noqa: F811
    """kill -9 of the CSMS mid-day while a wrong-password loop for CP0005 and a scan of unknown ids run from the
    stations' address (the trust issue measured 19 of 150 stations back within 25 s, 4 of 5 sessions never
    ended): every station, CP0005 included, is back within RECONNECT_S of the kill, and the records hold every
    transaction the stations ran with its energy."""
    import os
    import signal

    from services.certs import CertificateSet
    from stack.local import LocalStack, RestartPolicy
    from tests.stack.test_stack import CHARGERS, assert_records_match_the_simulator, free_port, stack_config

    path, day = replay
    config = stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port(), step_seconds=1.0)
    log = tmp_path / "stack" / "simulator.log"
    with LocalStack(config, restart=RestartPolicy(first_backoff_s=1.5)) as stack:
        stack.start_all()
        deadline = time.monotonic() + 120
        while stack.get_json("/status")["step"] < 10:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        with LoginLoop(config.csms_url, CertificateSet(stack.config.certs).ocpp_ca) as loop:
            time.sleep(1.0)
            killed = time.monotonic()
            os.kill(stack.processes["csms"].pid, signal.SIGKILL)
            while log.read_text().count(" reconnected") < CHARGERS:
                assert time.monotonic() - killed < 60, f"{log.read_text().count(' reconnected')} stations back"
                stack.supervise()
                time.sleep(0.2)
            back_s = time.monotonic() - killed
        summary = stack.wait_simulator(timeout_s=300)
        sessions = stack.get_json("/sessions")["sessions"]
    csms = orjson.loads((tmp_path / "stack" / "csms_summary.json").read_bytes())
    print(f"all {CHARGERS} stations back {back_s:.1f} s after the kill, beside {loop.attempts} failed logins")
    assert loop.attempts > 100 and csms["refused"].get("wrong_password", 0) > 0, (loop.attempts, csms["refused"])
    assert back_s <= RECONNECT_S, back_s
    assert summary["steps"] == day.n_steps
    assert_records_match_the_simulator(sessions, summary)


RECONNECT_S = 30.0
"""Seconds from the kill until every station is back: the supervisor's 1.5 s back-off, a CSMS start (loading
torch, a few seconds on a loaded machine) and the stations' own OCPP back-off (up to about 10 s)."""
