"""The trust issue's attacks on a real stack (router, DSO feed, agent, CSMS, simulator as processes): the same OCPP
day once with an honest station on port 7 and once with an attacker there, who holds valid credentials of its own
and, after each honest report, names the other stations' transactions (their ids given to it: the worst case)
with an energy register of 5e10 Wh, ends one of them, and starts a transaction with a lone-surrogate idToken.
Every honest station's records are the same in both days, every attack is refused and counted as its station's,
and the system of record stays healthy."""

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
