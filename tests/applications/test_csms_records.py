"""The CSMS's records (`cpo_agent.csms.ledger`): transactions, their energy from the station's registers, events
once per seqNo (a resent or late one counts nothing twice), and a restarted CSMS that reads its open transactions
back and steers them on."""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import text

from cpo_agent.csms.ledger import Ledger
from services.records import Records, RecordWriter, connect, migrate, sqlite_url
from tests.applications.test_boundary import STAMP, gateway, send, started
from tests.applications.test_boundary import connect as open_connection


def event(kind, seq, *, register, export=0.0, timestamp=STAMP, offline=False, transaction="t1", soc=50.0):
    frame = started(transaction=transaction, soc=soc, register=register, seq=seq, event=kind, timestamp=timestamp)
    frame["meterValue"][0]["sampledValue"].append({"value": export, "measurand": "Energy.Active.Export.Register"})
    if kind != "Started":
        frame.pop("idToken", None)
        frame["triggerReason"] = "MeterValuePeriodic" if kind == "Updated" else "EVDeparted"
    if kind == "Ended":
        frame["transactionInfo"]["stoppedReason"] = "EVDisconnected"
    if offline:
        frame["offline"] = True
    return frame


def recording_gateway(url):
    engine = connect(url)
    migrate(engine)
    writer = RecordWriter(engine, service="csms", flush_interval_s=0.05)
    gw = gateway()
    gw.state.ledger = Ledger(writer)
    return gw, writer


def test_a_transaction_is_recorded_with_its_energy_and_a_resent_event_counts_nothing_twice(tmp_path):
    url = sqlite_url(tmp_path / "records.sqlite")
    gw, writer = recording_gateway(url)
    handler, socket = open_connection(gw, 0)
    frames = [
        event("Started", 1, register=1000.0),
        event("Updated", 2, register=6000.0, timestamp="2020-08-03T05:15:00.000Z"),
        event("Updated", 2, register=6000.0, timestamp="2020-08-03T05:15:00.000Z", offline=True),  # resent
        event("Updated", 3, register=9000.0, export=500.0, timestamp="2020-08-03T05:30:00.000Z"),
        event("Ended", 4, register=9000.0, export=1500.0, timestamp="2020-08-03T05:45:00.000Z", soc=70.0),
        # a late copy of an event of the ended transaction: recorded once, no new session
        event("Updated", 3, register=9000.0, export=500.0, timestamp="2020-08-03T05:30:00.000Z", offline=True),
    ]
    for k, frame in enumerate(frames):
        answers = send(gw, handler, socket, [2, f"m{k}", "TransactionEvent", frame])
        assert answers and answers[0][0] == 3, answers  # every one answered (CALLRESULT)
    assert gw.ports[0].session is None
    assert writer.wait_written(10)
    session = Records(connect(url)).session("t1")
    assert session is not None
    assert session["energy_charged_kwh"] == 8.0 and session["energy_discharged_kwh"] == 1.5
    assert (session["soc_start"], session["soc_end"], session["status"]) == (50.0, 70.0, "ended")
    assert session["stop_reason"] == "EVDisconnected" and session["ended_at"] == "2020-08-03T05:45:00+00:00"
    assert [m["energy_import_wh"] for m in session["meter_values"]] == [1000.0, 6000.0, 9000.0, 9000.0]
    with writer.engine.connect() as connection:
        seqs = connection.execute(text("select seq_no from transaction_events order by seq_no")).scalars().all()
    assert seqs == [1, 2, 3, 4]
    assert gw.counts.requests[("CP0000", "TransactionEvent", "repeated")] == 1
    assert gw.counts.requests[("CP0000", "TransactionEvent", "after_end")] == 1
    writer.close()


def test_a_restarted_csms_reads_its_open_transactions_back_and_steers_them(tmp_path):
    url = sqlite_url(tmp_path / "records.sqlite")
    gw, writer = recording_gateway(url)
    handler, socket = open_connection(gw, 1)
    send(gw, handler, socket, [2, "a", "TransactionEvent", event("Started", 1, register=2000.0)])
    update = event("Updated", 2, register=4000.0, timestamp="2020-08-03T05:15:00.000Z")
    send(gw, handler, socket, [2, "b", "TransactionEvent", update])
    assert writer.wait_written(10)
    writer.close()
    # kill -9 and start again: a fresh gateway, the same records
    again, writer = recording_gateway(url)
    assert again.restore(Records(connect(url)).open_transactions()) == 1
    session = again.ports[1].session
    assert session is not None and session.authorized and session.transaction_id == "t1"
    assert session.id_token == "EV-GOOD" and session.last_seq_no == 2
    handler, socket = open_connection(again, 1)
    # the station reconnects and reports on: no new idToken needed, the energy goes on from the same start
    later = event("Updated", 3, register=7000.0, timestamp="2020-08-03T05:30:00.000Z")
    send(again, handler, socket, [2, "c", "TransactionEvent", later])
    telemetry = again.telemetry(again.last_clock)
    assert telemetry.present[1] == 1 and not telemetry.arrivals  # the agent sees no EV arrive or leave
    assert writer.wait_written(10)
    assert Records(connect(url)).session("t1")["energy_charged_kwh"] == 5.0
    writer.close()


def test_the_ledger_writes_every_column_of_a_transaction_row_and_restore_reads_the_same_names():
    """One map (`cpo_agent.csms.state.SESSION_COLUMNS`) names the session's fields in the records: the ledger's row
    is the table's columns, and what a restart reads back is a subset of them."""
    from cpo_agent.csms.state import SESSION_COLUMNS, EVSession, Port
    from services.charge_points import RegistryEntry
    from services.records.schema import TABLES

    class Writer:
        def __init__(self):
            self.rows = []

        def submit(self, table, row):
            self.rows.append((table, row))

    writer = Writer()
    port = Port(RegistryEntry(0, "CP0000", "salt", "x"), bus=1)
    Ledger(writer, site="site7").transaction(port, EVSession("t", energy_kwh=1.0), datetime(2020, 8, 3, tzinfo=UTC))
    ((table, row),) = writer.rows
    assert table == "transactions" and set(row) == set(TABLES["transactions"].c.keys()) and row["site"] == "site7"
    assert set(SESSION_COLUMNS.values()) <= set(row)
