"""A standby records what a killed decider published and had not recorded (`cpo_agent.service.witness`), without
processes: two controllers on one records database, the decider's journal cut off after publishing a step."""

import time

import pytest
from sqlalchemy import select

from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
from cpo_agent.service.controller import Controller, Limits
from cpo_agent.service.journal import Journal
from cpo_agent.service.sites import SiteFleet
from dso_feed.feed import feed_message
from services import codec
from services.keys import Keys
from services.records import Records, RecordWriter, connect, migrate, sqlite_url
from services.records.schema import TABLES
from services.zenoh_session import Received
from simulator.physics.env import ChargingEnv
from simulator.physics.scenario_source import ScenarioSource
from simulator.service.site_day import SiteDay

CHARGERS = 12
EPOCH = "test-epoch"
KEYS = Keys("34bus", "site1")
MEASURED = ("vm_min_pu_measured", "vm_max_pu_measured")
"""Columns a recovered row leaves empty: the step's voltages came while the recovering agent stood by."""


@pytest.fixture(scope="module")
def source():
    return ScenarioSource("34bus", chargers=CHARGERS, seed=3, steps=40)


def database(path):
    url = sqlite_url(path)
    migrate(connect(url))
    return url


def controller(source, url):
    writer = RecordWriter(connect(url), service="cpo_agent", flush_interval_s=0.05)
    return Controller(
        keys=KEYS, feeder=source.feeder, n_chargers=CHARGERS, policy=ChargeAsFastAsPossible(CHARGERS),
        limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=2), journal=Journal(writer),
    )  # fmt: skip


def received(key, message):
    return Received(key, message if isinstance(message, bytes) else codec.encode(message), time.monotonic())


def site_day(source):
    """The emulated site of the scenario's first day (what the simulator steps)."""
    return SiteDay(
        ChargingEnv(source.feeder, n_chargers=CHARGERS), source.day(0), site="site1", first_step=0, epoch=EPOCH
    )


def step_inputs(source, day, step):
    """A step's DSO feed and the site's fleet telemetry, as (key, message) in the order they arrive."""
    return ((KEYS.feed_step, feed_message(source, step, EPOCH)), (KEYS.fleet, day.telemetry()))


def run_day(source, decider, standby_fleet, steps, *, recorded_steps):
    """The decider decides ``steps`` steps, the standby taking every input in; the decider's journal gets the
    first ``recorded_steps`` only (then kill -9: published, not recorded)."""
    day = site_day(source)
    for step in range(steps):
        for key, message in step_inputs(source, day, step):
            decider.receive(received(key, message))
            standby_fleet.receive(received(key, message))
        setpoints = decider.decide()
        standby_fleet.receive(received(KEYS.setpoints, setpoints))  # as the router delivers it to the standby
        if step < recorded_steps:
            decider.record()
        voltages = day.apply(setpoints)
        decider.receive(received(KEYS.voltages, voltages))
        standby_fleet.receive(received(KEYS.voltages, voltages))


def test_the_standby_records_the_step_a_killed_decider_published_and_had_not_recorded(tmp_path, source):
    url = database(tmp_path / "records.sqlite")
    decider, standby = controller(source, url), controller(source, url)
    standby.active = False
    fleet = SiteFleet([standby])
    witness = fleet.witnesses[KEYS.setpoints]
    run_day(source, decider, fleet, 6, recorded_steps=4)
    assert decider.journal.writer.wait_written(20)
    records = Records(connect(url))
    assert [d["step"] for d in records.decisions(site="site1")] == [0, 1, 2, 3]
    assert witness.recover(records) == 0  # still the standby: nothing is recorded here
    standby.take_over(2)
    assert witness.recover(records) == 2 and witness.recovered == 2
    standby.record()
    assert standby.journal.writer.wait_written(20)
    rows = {d["step"]: d for d in records.decisions(site="site1")}
    assert sorted(rows) == list(range(6))  # each step once
    assert witness.recover(records) == 0  # the witnessed steps are spent

    # What the decider itself would have written for steps 4 and 5 (its journal on a database of its own).
    reference = database(tmp_path / "reference.sqlite")
    decider.journal = Journal(RecordWriter(connect(reference), service="cpo_agent", flush_interval_s=0.05))
    decider.record()
    assert decider.journal.writer.wait_written(20)
    expected = {d["step"]: d for d in Records(connect(reference)).decisions(site="site1")}
    assert sorted(expected) == [4, 5]
    for step in (4, 5):
        assert {k: v for k, v in rows[step].items() if k not in MEASURED} == {
            k: v for k, v in expected[step].items() if k not in MEASURED
        }  # the same code on the same inputs in one process: the same digits
        assert rows[step]["vm_min_pu_predicted"] is not None and rows[step]["vm_min_pu_measured"] is None
    with connect(url).connect() as connection:  # and the feed steps they were decided on
        fed = {row.step for row in connection.execute(select(TABLES["feed_steps"]))}
    assert fed == set(range(6))


def test_a_decider_ignores_its_own_setpoints_and_a_standby_counts_a_malformed_one(tmp_path, source):
    url = database(tmp_path / "records.sqlite")
    decider, standby = controller(source, url), controller(source, url)
    own = SiteFleet([decider])
    run_day(source, decider, own, 2, recorded_steps=2)
    assert not own.witnesses[KEYS.setpoints].seen  # active: its own setpoints come back and are not kept
    standby.active = False
    fleet = SiteFleet([standby])
    fleet.receive(received(KEYS.setpoints, b"\x00not setpoints"))
    assert standby.gate.rejections()[KEYS.setpoints] == {"malformed": 1}
    assert not fleet.witnesses[KEYS.setpoints].seen


def test_a_standby_keeps_no_stale_deciders_setpoints_nor_a_malformed_or_non_finite_one(tmp_path, source):
    # What the simulator and the CSMS refuse (a decider epoch below the highest seen, stale_decider) or cannot
    # decode (NaN power: FiniteFloat) is not kept to be recorded later; each is counted on the setpoints key.
    url = database(tmp_path / "records.sqlite")
    decider, standby = controller(source, url), controller(source, url)
    standby.active = False
    fleet = SiteFleet([standby])
    witness = fleet.witnesses[KEYS.setpoints]
    day = site_day(source)
    for key, message in step_inputs(source, day, 0):
        decider.receive(received(key, message))
        fleet.receive(received(key, message))
    setpoints = decider.decide()
    fleet.receive(received(KEYS.setpoints, setpoints.model_copy(update={"decider": 2})))
    fleet.receive(received(KEYS.setpoints, setpoints.model_copy(update={"decider": 1})))  # fenced: 2 was seen
    nan = codec.encode(setpoints).replace(b'"power_kw":[', b'"power_kw":[NaN,', 1)
    fleet.receive(received(KEYS.setpoints, nan))
    assert [s.setpoints.decider for s in witness.seen] == [2]
    rejected = standby.gate.rejections()[KEYS.setpoints]
    assert rejected == {"stale_decider": 1, "malformed": 1}, rejected


def test_a_woken_stale_deciders_record_of_a_step_leaves_the_row_of_the_decider_that_took_over(tmp_path, source):
    # The frozen decider (lease 1) wakes and records the step the new decider (lease 2) decided and recorded: its
    # setpoints were refused where they are applied (stale_decider), and its row must not replace the new one's.
    url = database(tmp_path / "records.sqlite")
    stale, new = controller(source, url), controller(source, url)
    stale.take_over(1)
    new.take_over(2)
    new.policy_name = "taken_over"  # tells the two rows apart (the same policy: the same setpoints)
    day = site_day(source)
    for agent in (new, stale):
        for key, message in step_inputs(source, day, 0):
            agent.receive(received(key, message))
        agent.decide()
        agent.record()
        assert agent.journal.writer.wait_written(20)
    (row,) = Records(connect(url)).decisions(site="site1")
    assert (row["policy"], row["decider"]) == ("taken_over", 2)
    assert stale.journal.writer.healthy and stale.journal.writer.counts.invalid == 0
