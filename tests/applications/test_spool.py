"""A lone decider restarted after kill -9 records the steps it had published and not recorded
(`cpo_agent.service.spool`), without processes: the decider's journal cut off after its setpoints went out, a new
controller on the same records and spool folder (the restarted agent)."""

import os
import struct

from cpo_agent.service.journal import Journal
from cpo_agent.service.main import resume
from cpo_agent.service.sites import SiteFleet
from cpo_agent.service.spool import MAGIC, Spool
from services.records import Records, RecordWriter, connect
from tests.applications.test_witness import (
    KEYS,
    MEASURED,
    controller,
    database,
    received,
    site_day,
    source,
    step_inputs,
)

__all__ = ["source"]  # the module's fixture, used here


def published_day(source, decider, fleet, steps, *, recorded_steps):
    """``steps`` steps decided and published as `main.decide_ready` does (setpoints out, then the spool); the
    journal gets the first ``recorded_steps`` only (then kill -9); the decisions it did not get."""
    day = site_day(source)
    dropped = []
    for step in range(steps):
        for key, message in step_inputs(source, day, step):
            decider.receive(received(key, message))
        setpoints = decider.decide()
        fleet.spool([decider])
        if step < recorded_steps:
            decider.record()
        else:  # killed: what the journal had not been handed is gone with the process
            dropped.extend(decider.unrecorded)
            decider.unrecorded.clear()
        decider.receive(received(KEYS.voltages, day.apply(setpoints)))
    return dropped


def test_a_restarted_decider_records_the_steps_it_published_before_the_kill_and_not_after(tmp_path, source):
    url, folder = database(tmp_path / "records.sqlite"), tmp_path / "spool" / "agent"
    decider = controller(source, url)
    decider.take_over(1)
    fleet = SiteFleet([decider])
    assert fleet.open_spools(folder) == 0
    dropped = published_day(source, decider, fleet, 10, recorded_steps=8)
    assert decider.journal.writer.wait_written(20)
    records = Records(connect(url))
    assert [d["step"] for d in records.decisions(site="site1")] == list(range(8))
    assert len(os.listdir(folder / "site1")) == 8  # the last 8 steps kept, no more
    assert all(f.stat().st_mode & 0o077 == 0 for f in (folder / "site1").iterdir())  # owner-only, as the folder

    another = database(tmp_path / "another.sqlite")  # records that never saw this run: none of its steps
    elsewhere = controller(source, another)
    resume(elsewhere, Records(connect(another)))
    assert SiteFleet([elsewhere]).open_spools(folder) == 0

    restarted = controller(source, url)  # the supervisor's restart: the same name, so the same folder
    resume(restarted, records)  # as the agent starts: from its last recorded decision, step 7
    again = SiteFleet([restarted])
    assert again.open_spools(folder) == 2  # of the 8 kept, those after it
    witness = again.witnesses[KEYS.setpoints]
    restarted.take_over(2)
    assert witness.recover(records) == 2 and witness.recovered == 2
    restarted.record()
    assert restarted.journal.writer.wait_written(20)
    rows = {d["step"]: d for d in records.decisions(site="site1")}
    assert sorted(rows) == list(range(10))

    # What the decider would have written for steps 8 and 9 (its journal on a database of its own).
    reference = database(tmp_path / "reference.sqlite")
    decider.journal = Journal(RecordWriter(connect(reference), service="cpo_agent", flush_interval_s=0.05))
    decider.unrecorded.extend(dropped)
    decider.record()
    assert decider.journal.writer.wait_written(20)
    expected = {d["step"]: d for d in Records(connect(reference)).decisions(site="site1")}
    for step in (8, 9):
        assert {k: v for k, v in rows[step].items() if k not in MEASURED} == {
            k: v for k, v in expected[step].items() if k not in MEASURED
        }  # the same code on the same inputs in one process: the same digits
    assert again.spools["site1"].errors == 0


def test_a_torn_or_foreign_spool_file_is_skipped_and_counted_and_an_unwritable_spool_stops_nothing(tmp_path, source):
    url, folder = database(tmp_path / "records.sqlite"), tmp_path / "spool"
    decider = controller(source, url)
    fleet = SiteFleet([decider])
    fleet.open_spools(folder)
    published_day(source, decider, fleet, 4, recorded_steps=4)
    files = sorted((folder / "site1").iterdir())
    files[0].write_bytes(files[0].read_bytes()[:-10])  # cut short (a full disk)
    files[1].write_bytes(b"something else entirely")
    data, at = files[2].read_bytes(), len(MAGIC) + 8  # a whole file whose setpoints hold a NaN power
    (length,) = struct.unpack_from(">Q", data, len(MAGIC))
    setpoints = data[at : at + length].replace(b'"power_kw":[', b'"power_kw":[NaN,', 1)
    files[2].write_bytes(MAGIC + struct.pack(">Q", len(setpoints)) + setpoints + data[at + length :])
    spool = Spool(folder / "site1")
    assert [s.setpoints.step for s in spool.load()] == [3] and spool.errors == 3
    assert files[3].read_bytes().startswith(MAGIC)

    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the spool's folder should be")
    stuck = controller(source, url)
    stuck_fleet = SiteFleet([stuck])
    stuck_fleet.open_spools(blocked)
    published_day(source, stuck, stuck_fleet, 2, recorded_steps=2)
    assert stuck_fleet.spools["site1"].errors == 2 and stuck.last_decided_step == 1  # it decided on, said so
