"""The system of record (`services.records`) on SQLite and on a real PostgreSQL server: migrations, the writer's
batching, idempotence and degradation, and the queries behind the agent's /sessions and /decisions."""

from __future__ import annotations

import sqlite3
import time
from datetime import UTC, datetime, timedelta

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from services.records import Records, RecordWriter, connect, current_revision, head_revision, metadata, migrate
from services.records import sqlite_url as sqlite_file_url

T0 = datetime(2020, 8, 3, 5, 0, tzinfo=UTC)


def transaction(tid, cp="cp-0", *, started=T0, ended=None, charged=0.0, **more):
    return {
        "transaction_id": tid, "charge_point_id": cp, "evse_id": 1, "id_token": "TOKEN", "authorized": True,
        "bidirectional": True, "started_at": started, "ended_at": ended, "energy_charged_kwh": charged,
        "energy_discharged_kwh": 0.0, "soc_start": 20.0, "soc_end": None, **more,
    }  # fmt: skip


def written(url, facts, *, update=()):
    engine = connect(url)
    migrate(engine)
    writer = RecordWriter(engine, service="test", flush_interval_s=0.05)
    for table, row in facts:
        writer.submit(table, row)
    for table, row in update:
        writer.update(table, row)
    assert writer.wait_written(20)
    return writer, Records(connect(url))


# ---- migrations -------------------------------------------------------------------------------------------------
def test_migrations_upgrade_an_empty_database_and_match_the_tables(url):
    engine = connect(url)
    assert current_revision(engine) is None
    migrate(engine)
    assert current_revision(engine) == head_revision() == "0008"
    with engine.connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), metadata)
    assert differences == []  # the migrations build exactly the tables services.records.schema declares


def test_migrations_upgrade_from_the_previous_revision_keeping_its_rows_and_downgrade_one_step(url):
    engine = connect(url)
    migrate(engine, "0001")
    assert set(inspect(engine).get_table_names()) >= {"transactions", "meter_values"}
    assert "decisions" not in inspect(engine).get_table_names()
    with engine.begin() as connection:
        connection.execute(metadata.tables["transactions"].insert(), [transaction("kept")])
    migrate(engine, "0002")  # 0001 -> 0002
    assert current_revision(engine) == "0002" and "decisions" in inspect(engine).get_table_names()
    assert stored(engine, "transaction_id") == ["kept"]
    migrate(engine, "-1")
    assert current_revision(engine) == "0001" and "decisions" not in inspect(engine).get_table_names()
    assert stored(engine, "transaction_id") == ["kept"]
    migrate(engine, "0007")  # 0001 -> 0007: the idToken column widened, the keys per charge point (SQLite: rebuilt)
    assert current_revision(engine) == "0007" and "dso_limits" in inspect(engine).get_table_names()
    with engine.begin() as connection:
        connection.execute(text("INSERT INTO decisions VALUES ('e', 0, 's', '2020-08-03 05:00:00', 'normal', 'pi_td3',"
                                " 1.0, 2.0, 0.0, 1, NULL, NULL, NULL, NULL)"))  # fmt: skip
    migrate(engine)
    assert current_revision(engine) == "0008"
    assert [d["decider"] for d in Records(engine).decisions()] == [0]  # a row from before: below every lease
    migrate(engine, "-1")
    assert current_revision(engine) == "0007"
    assert "decider" not in {c["name"] for c in inspect(engine).get_columns("decisions")}
    with engine.begin() as connection:
        connection.execute(text("DELETE FROM decisions"))
    migrate(engine, "-1")
    assert current_revision(engine) == "0006" and "dso_limits" not in inspect(engine).get_table_names()
    migrate(engine, "-1")
    assert current_revision(engine) == "0005" and stored(engine, "transaction_id") == ["kept"]
    migrate(engine, "-1")
    assert current_revision(engine) == "0004" and "decider_leases" not in inspect(engine).get_table_names()
    assert stored(engine, "transaction_id") == ["kept"]
    with engine.begin() as connection:  # the same id at another charge point is a transaction of its own now
        connection.execute(metadata.tables["transactions"].insert(), [transaction("kept", cp="cp-9")])
    assert stored(engine, "charge_point_id") == ["cp-0", "cp-9"]
    with engine.begin() as connection:
        connection.execute(metadata.tables["transactions"].delete().where(text("charge_point_id = 'cp-9'")))
    migrate(engine, "-1")
    assert current_revision(engine) == "0003" and stored(engine, "transaction_id") == ["kept"]
    migrate(engine, "-1")
    assert current_revision(engine) == "0002" and stored(engine, "transaction_id") == ["kept"]
    migrate(engine)
    with engine.begin() as connection:  # what OCPP 2.1 allows, on both databases
        connection.execute(metadata.tables["transactions"].insert(), [transaction("long", id_token="T" * 255)])
    assert {s["transaction_id"]: s["id_token"] for s in Records(engine).sessions()}["long"] == "T" * 255


def stored(engine, column):
    """One column of the stored transactions, by start and id, read as any revision has it (the queries read the
    newest revision's columns)."""
    with engine.connect() as connection:
        query = f"SELECT {column} FROM transactions ORDER BY started_at, transaction_id, charge_point_id"
        return list(connection.execute(text(query)).scalars())


# ---- writing ----------------------------------------------------------------------------------------------------
def test_upserts_keep_the_last_values_and_write_once_rows_ignore_a_repeat(url):
    facts = [
        ("transactions", transaction("a", charged=1.0)),
        ("transactions", transaction("a", charged=2.5)),  # the same transaction later in the batch: one row
        ("transaction_events", {"transaction_id": "a", "seq_no": 1, "charge_point_id": "cp-0",
                                "event_type": "Started", "timestamp": T0, "offline": False}),
        ("transaction_events", {"transaction_id": "a", "seq_no": 1, "charge_point_id": "cp-0",
                                "event_type": "Started", "timestamp": T0, "offline": True}),  # a resent event
        ("meter_values", {"transaction_id": "a", "charge_point_id": "cp-0", "measured_at": T0, "power_kw": 7.0}),
        ("meter_values", {"transaction_id": "a", "charge_point_id": "cp-0", "measured_at": T0, "power_kw": 7.0}),
    ]  # fmt: skip
    writer, records = written(url, facts)
    # and again in a later batch: still one row each
    writer.submit("transactions", transaction("a", charged=3.0, ended=T0 + timedelta(hours=2), soc_end=80.0))
    writer.submit("meter_values", {"transaction_id": "a", "charge_point_id": "cp-0", "measured_at": T0})
    assert writer.wait_written(20)
    detail = records.session("a")
    assert detail is not None and detail["energy_charged_kwh"] == 3.0 and detail["status"] == "ended"
    assert detail["soc_end"] == 80.0 and len(detail["meter_values"]) == 1
    with writer.engine.connect() as connection:
        assert connection.execute(text("select count(*) from transaction_events")).scalar() == 1
    assert writer.counts.lost == 0 and writer.counts.invalid == 0
    writer.close()


def test_an_update_lands_on_its_row_in_the_same_or_a_later_batch_and_a_bad_fact_holds_up_no_other(url):
    decision = {"epoch": "e", "site": "s", "time": T0, "mode": "normal", "policy": "pi_td3", "decision_ms": 1.0,
                "charge_kw": 10.0, "discharge_kw": 0.0, "sessions": 2}  # fmt: skip
    facts = [
        ("decisions", decision | {"step": 0}),
        ("decisions", decision | {"step": 1, "time": T0 + timedelta(minutes=15)}),
    ]
    measured = {"epoch": "e", "vm_min_pu_measured": 0.97, "vm_max_pu_measured": 1.0}
    writer, records = written(url, facts, update=[("decisions", measured | {"step": 0})])
    writer.update("decisions", measured | {"step": 1})
    writer.update("decisions", measured | {"step": 7})  # no such decision: nothing changes, nothing fails
    writer.submit("transactions", {"transaction_id": "incomplete"})  # NOT NULL columns missing: refused alone
    writer.submit("transactions", transaction("fine"))
    assert writer.wait_written(20)
    rows = records.decisions()
    assert [r["vm_min_pu_measured"] for r in rows] == [0.97, 0.97]
    assert writer.counts.invalid == 1 and [s["transaction_id"] for s in records.sessions()] == ["fine"]
    assert writer.healthy
    writer.close()


def test_a_stale_deciders_rows_never_overwrite_the_newer_deciders_and_its_own_later_ones_do(url):
    decision = {"epoch": "e", "step": 0, "site": "s", "time": T0, "mode": "normal", "policy": "pi_td3",
                "decision_ms": 1.0, "discharge_kw": 0.0, "sessions": 2}  # fmt: skip
    ledger = {"site": "s", "epoch": "e", "step": 0, "time": T0, "source": "event", "policy_kw": 9.0}
    facts = [  # in one batch: the agent that took the site over (epoch 2), then the woken one it fenced (epoch 1)
        ("decisions", decision | {"charge_kw": 20.0, "decider": 2}),
        ("decisions", decision | {"charge_kw": 99.0, "decider": 1}),
        ("dso_limits", ledger | {"setpoints_kw": 20.0, "decider": 2}),
        ("dso_limits", ledger | {"setpoints_kw": 99.0, "decider": 1}),
    ]
    writer, records = written(url, facts, update=[("decisions", {"epoch": "e", "step": 0, "decider": 1,
                                                                 "charge_kw": 98.0})])  # fmt: skip
    assert [(d["charge_kw"], d["decider"]) for d in records.decisions()] == [(20.0, 2)]
    for stale in ({"charge_kw": 97.0, "decider": 1}, {"charge_kw": 96.0, "decider": 0}):  # in later batches
        writer.submit("decisions", decision | stale)
        writer.submit("dso_limits", ledger | {"setpoints_kw": stale["charge_kw"], "decider": stale["decider"]})
        writer.update("decisions", {"epoch": "e", "step": 0} | stale)
        assert writer.wait_written(20)
    assert [(d["charge_kw"], d["decider"]) for d in records.decisions()] == [(20.0, 2)]
    assert [(r["setpoints_kw"], r["decider"]) for r in records.dso_limits()] == [(20.0, 2)]
    writer.update("decisions", {"epoch": "e", "step": 0, "vm_min_pu_measured": 0.97})  # unfenced: what was applied
    writer.submit("dso_limits", ledger | {"setpoints_kw": 21.0, "decider": 2})  # the holder again: its own row
    writer.update("decisions", {"epoch": "e", "step": 0, "decider": 2, "charge_kw": 21.0})  # its recut
    assert writer.wait_written(20)
    assert [(d["charge_kw"], d["vm_min_pu_measured"]) for d in records.decisions()] == [(21.0, 0.97)]
    writer.submit("decisions", decision | {"charge_kw": 30.0, "decider": 3})  # a later takeover: its row
    assert writer.wait_written(20)
    assert [(d["charge_kw"], d["decider"]) for d in records.decisions()] == [(30.0, 3)]
    assert [(r["setpoints_kw"], r["decider"]) for r in records.dso_limits()] == [(21.0, 2)]
    assert writer.counts.invalid == 0 and writer.healthy
    writer.close()


def test_sessions_filter_by_time_and_charge_point_identically_on_both_databases(url):
    facts = [
        ("transactions", transaction("early", "cp-1", started=T0, ended=T0 + timedelta(hours=1), charged=5.0)),
        ("transactions", transaction("late", "cp-2", started=T0 + timedelta(hours=3))),
        ("transactions", transaction("mid", "cp-1", started=T0 + timedelta(hours=2), ended=T0 + timedelta(hours=4))),
    ]
    _, records = written(url, facts)
    assert [s["transaction_id"] for s in records.sessions()] == ["early", "mid", "late"]
    after = records.sessions(since=T0 + timedelta(hours=1, minutes=30))
    assert [s["transaction_id"] for s in after] == ["mid", "late"]  # "early" ended before
    assert [s["transaction_id"] for s in records.sessions(until=T0 + timedelta(hours=2))] == ["early"]
    assert [s["transaction_id"] for s in records.sessions(charge_point="cp-1")] == ["early", "mid"]
    naive = records.sessions(since=(T0 + timedelta(hours=1, minutes=30)).replace(tzinfo=None))  # taken as UTC
    assert [s["transaction_id"] for s in naive] == ["mid", "late"]
    first = records.sessions()[0]
    assert first == {
        "transaction_id": "early", "charge_point_id": "cp-1", "site": None, "evse_id": 1, "id_token": "TOKEN",
        "started_at": "2020-08-03T05:00:00+00:00", "ended_at": "2020-08-03T06:00:00+00:00",
        "energy_charged_kwh": 5.0, "energy_discharged_kwh": 0.0, "soc_start": 20.0, "soc_end": None,
        "status": "ended",
    }  # fmt: skip
    assert [t["transaction_id"] for t in records.open_transactions()] == ["late"]


# ---- a database that is away ------------------------------------------------------------------------------------
def test_a_locked_sqlite_database_degrades_the_writer_loudly_and_the_queued_facts_land_when_it_is_free(tmp_path):
    path = tmp_path / "records.sqlite"
    engine = connect(sqlite_file_url(path), busy_timeout_s=0.2)
    migrate(engine)
    writer = RecordWriter(engine, service="test", flush_interval_s=0.05, retry_s=0.1)
    lock = sqlite3.connect(path, isolation_level=None)
    lock.execute("BEGIN EXCLUSIVE")  # another process holds the database
    for k in range(50):
        writer.submit("transactions", transaction(f"t{k}"))
    writer.flush()
    deadline = time.monotonic() + 10
    while writer.healthy:
        assert time.monotonic() < deadline, "the writer never noticed the lock"
        time.sleep(0.05)
    assert "locked" in (writer.error or "") and writer.queued == 50 and writer.counts.write_errors >= 1
    lock.execute("ROLLBACK")
    lock.close()
    assert writer.wait_written(20) and writer.healthy
    assert writer.counts.lost == 0 and len(Records(engine).sessions()) == 50
    writer.close()


def test_an_unreachable_server_queues_facts_up_to_the_bound_and_counts_the_rest_as_lost():
    from benchmarks.common import free_port

    engine = connect(f"postgresql+psycopg://cpo@127.0.0.1:{free_port()}/records", busy_timeout_s=1)
    writer = RecordWriter(engine, service="test", max_queued=10, flush_interval_s=0.05, retry_s=0.1)
    for k in range(25):
        writer.submit("transactions", transaction(f"t{k}"))
    writer.flush()
    deadline = time.monotonic() + 10
    while writer.healthy:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert writer.queued == 10 and writer.counts.lost == 15 and "OperationalError" in (writer.error or "")
    writer.close(timeout_s=0.5)
    assert writer.counts.lost == 25  # what could not be written at shutdown is counted too, never silent


def test_a_full_sqlite_database_is_a_write_error_not_a_crash(tmp_path):
    path = tmp_path / "records.sqlite"
    engine = connect(sqlite_file_url(path))
    migrate(engine)
    with engine.connect() as connection:
        pages = connection.execute(text("PRAGMA page_count")).scalar()

    from sqlalchemy import event

    @event.listens_for(engine, "connect")
    def _full(connection, _):  # the disk is full: no page beyond those used now
        connection.execute(f"PRAGMA max_page_count={pages}")

    engine.dispose()
    writer = RecordWriter(engine, service="test", flush_interval_s=0.05, retry_s=0.1)
    for k in range(2000):
        writer.submit(
            "meter_values", {"transaction_id": "t", "charge_point_id": "cp", "measured_at": T0 + timedelta(seconds=k)}
        )
    writer.flush()
    deadline = time.monotonic() + 10
    while writer.healthy:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert "full" in (writer.error or "") and writer.queued == 2000
    writer.close(timeout_s=0.5)
    assert writer.counts.lost == 2000


@pytest.mark.parametrize(
    "bad, reason",
    [
        ({"id_token": "\ud800"}, "id_token: not encodable as UTF-8"),
        ({"id_token": "A\x00B"}, "id_token: holds NUL"),
        ({"id_token": "T" * 300}, "id_token: 300 characters, more than 255"),
        ({"colour": "red"}, "unknown column 'colour'"),
        ({"transaction_id": None}, ""),  # replaced below: the key left out
        ({"energy_charged_kwh": "lots"}, "energy_charged_kwh: str, not a number"),
        ({"started_at": "yesterday"}, "started_at: str, not a time"),
    ],
)
def test_a_fact_the_database_would_refuse_is_dropped_alone_at_submit_counted_and_logged_without_its_values(
    url, bad, reason, caplog
):
    """One bad idToken (a lone surrogate, a NUL, 300 characters), an unknown column, a missing key or a value of
    the wrong kind: refused at `submit` with every reason named by column, never the value; the writer goes on,
    healthy, and writes the next fact."""
    from services.records.metrics import RecordsCollector

    fact = transaction("bad") | bad
    if "transaction_id" in bad:
        del fact["transaction_id"]
        reason = "transaction_id: missing (primary key)"
    engine = connect(url)
    migrate(engine)
    writer = RecordWriter(engine, service="test", flush_interval_s=0.05)
    with caplog.at_level("ERROR", logger="records"):
        writer.submit("transactions", fact)
    writer.submit("transactions", transaction("fine", id_token="\u00e9\u00e8-255-" + "x" * 200))
    assert writer.wait_written(20)
    assert [s["transaction_id"] for s in Records(connect(url)).sessions()] == ["fine"]
    assert writer.counts.invalid == 1 and writer.counts.invalid_by_table == {"transactions": 1}
    assert writer.healthy and writer.counts.unexpected_errors == 0
    logged = caplog.text
    assert reason in logged and "red" not in logged and "lots" not in logged and "TTTT" not in logged
    metrics = {m.name: m for m in RecordsCollector(writer).collect()}
    assert metrics["v2g_records_invalid"].samples[0].value == 1
    writer.close()


def test_an_unexpected_error_in_the_writer_is_counted_unhealthy_and_the_writer_goes_on(url, monkeypatch):
    """Whatever a driver raises on a batch (not an outage, not a refused fact): counted, v2g_records_healthy 0 and
    the writer's `healthy` false for `UNEXPECTED_HOLD_S`, the fact that raises dropped alone, the others written,
    and later facts too."""
    from services.records import writer as store
    from services.records.metrics import RecordsCollector

    real = store.write_batch

    def breaks_on_poison(engine, batch):
        batch = list(batch)
        if any(row.get("transaction_id") == "poison" for _, row in batch):
            raise RuntimeError("a driver's own bug")
        return real(engine, batch)

    monkeypatch.setattr(store, "write_batch", breaks_on_poison)
    engine = connect(url)
    migrate(engine)
    writer = RecordWriter(engine, service="test", flush_interval_s=0.05)
    for tid in ("before", "poison", "after"):
        writer.submit("transactions", transaction(tid))
    assert writer.wait_written(20)
    assert writer.counts.unexpected_errors == 1 and writer.counts.invalid == 1
    assert not writer.healthy and writer.error is None  # the database is fine; the writer says what happened
    metrics = {m.name: m for m in RecordsCollector(writer).collect()}
    assert metrics["v2g_records_healthy"].samples[0].value == 0
    assert metrics["v2g_records_unexpected_errors"].samples[0].value == 1
    writer.submit("transactions", transaction("later"))
    assert writer.wait_written(20)
    assert sorted(s["transaction_id"] for s in Records(connect(url)).sessions()) == ["after", "before", "later"]
    monkeypatch.setattr(store, "UNEXPECTED_HOLD_S", 0.0)
    assert writer.healthy
    writer.close()


def wait_unreachable(writer, what, timeout_s=20.0):
    """Until the writer reports the database unreachable (its first write was refused)."""
    deadline = time.monotonic() + timeout_s
    while writer.reachable:
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_a_database_without_its_tables_yet_keeps_the_facts_queued_until_it_is_migrated(url):
    """The database's own errors are retried, never taken for a bad fact: before the migration (a service that
    started while the server was away) SQLite says no such table and PostgreSQL undefined table; nothing is
    dropped, and once the tables are there every fact lands."""
    engine = connect(url)
    writer = RecordWriter(engine, service="test", flush_interval_s=0.05, retry_s=0.1)
    writer.submit("transactions", transaction("waiting"))
    wait_unreachable(writer, "the missing tables were not reported")
    assert writer.counts.invalid == 0 and writer.counts.unexpected_errors == 0 and writer.queued == 1
    migrate(connect(url))
    assert writer.wait_written(20)
    assert [s["transaction_id"] for s in Records(connect(url)).sessions()] == ["waiting"]
    writer.close()


def test_a_writer_that_saw_the_previous_schema_writes_once_the_migration_is_done(url):
    """A service writing while another migrates: its connection parsed revision 0003's transactions (keyed by id
    alone), so its upsert on (transaction id, charge point) is refused; once the migration is done the next retry
    lands (a fresh connection: SQLite keeps a parsed schema until a transaction reads the file)."""
    engine = connect(url)
    migrate(engine, "0003")
    writer = RecordWriter(engine, service="test", flush_interval_s=0.05, retry_s=0.1)
    writer.submit("transactions", transaction("waiting"))
    wait_unreachable(writer, "the old schema's refusal was not reported")
    migrate(connect(url))
    assert writer.wait_written(20)
    assert [s["transaction_id"] for s in Records(connect(url)).sessions()] == ["waiting"]
    writer.close()


def test_a_transaction_is_its_charge_points_and_the_same_id_elsewhere_is_another_session(url):
    """OCPP 2.x transaction ids are unique per station only: two stations' "1" are two rows, each with its own
    events and meter values; asking for "1" without saying whose is `AmbiguousTransaction`."""
    from services.records.queries import AmbiguousTransaction

    facts = [("transactions", transaction("1", cp=cp, charged=k + 1.0)) for k, cp in enumerate(("cp-a", "cp-b"))]
    event = {"transaction_id": "1", "seq_no": 1, "event_type": "Started", "trigger_reason": "CablePluggedIn",
             "timestamp": T0, "offline": False}  # fmt: skip
    facts += [("transaction_events", event | {"charge_point_id": cp}) for cp in ("cp-a", "cp-b")]
    facts += [("meter_values", {"transaction_id": "1", "charge_point_id": cp, "measured_at": T0, "power_kw": kw})
              for cp, kw in (("cp-a", 7.0), ("cp-b", 11.0))]  # fmt: skip
    writer, records = written(url, facts)
    assert sorted((s["charge_point_id"], s["energy_charged_kwh"]) for s in records.sessions()) == [
        ("cp-a", 1.0), ("cp-b", 2.0)
    ]  # fmt: skip
    with pytest.raises(AmbiguousTransaction):
        records.session("1")
    assert records.session("1", charge_point="cp-b")["meter_values"][0]["power_kw"] == 11.0
    assert records.session("1", charge_point="cp-c") is None
    with records.engine.connect() as connection:
        assert connection.execute(text("select count(*) from transaction_events")).scalar() == 2
    writer.close()


def test_a_new_sqlite_records_file_is_owner_only(tmp_path):
    """It holds idTokens: 0600 from its creation, its WAL too."""
    import stat as modes

    path = tmp_path / "records.sqlite"
    writer, _ = written(sqlite_file_url(path), [("transactions", transaction("t"))])
    assert modes.S_IMODE(path.stat().st_mode) == 0o600
    assert all(modes.S_IMODE(p.stat().st_mode) == 0o600 for p in tmp_path.glob("records.sqlite-*"))
    writer.close()
