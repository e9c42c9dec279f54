"""The simulator's replay snapshot (`simulator.service.snapshot`): a restarted simulator rebuilds the world
exactly from the powers applied so far, and takes back its charge points' transactions, seqNo and registers."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime

import numpy as np

from services.charge_points import ChargePointCredentials
from services.keys import Keys
from simulator.physics.env import ChargingEnv
from simulator.physics.fleet import EVParameters
from simulator.physics.scenario_source import ScenarioSource
from simulator.service import snapshot
from simulator.service.chargepoints import EmulatedSite
from simulator.service.main import fast_forward
from simulator.service.metrics import Tally
from simulator.service.site_day import SiteDay

CHARGERS = 12


def world(source):
    env = ChargingEnv(source.feeder, n_chargers=CHARGERS)
    return SiteDay(env, source.day(0), site="s", first_step=0, epoch="e")


def test_fast_forward_rebuilds_the_world_exactly_and_a_snapshot_of_another_case_is_ignored(tmp_path):
    source = ScenarioSource("34bus", chargers=CHARGERS, seed=3, steps=40)
    before = world(source)
    rng = np.random.default_rng(0)
    for _ in range(30):
        before.apply_power(rng.uniform(-20, 20, CHARGERS), source="agent")
    path = tmp_path / "simulator_state.json"
    case = {"feeder": "34bus", "seed": "3"}
    snapshot.save(path, snapshot.Snapshot(case=case, epoch="e", day=0, applied=snapshot.as_rows(before.applied)))
    saved = snapshot.load(path, case)
    assert saved is not None and snapshot.load(path, case | {"seed": "4"}) is None
    after = world(source)
    fast_forward(after, saved.applied, [], Tally(Keys("34bus", "s")))
    assert after.step == before.step == 30
    np.testing.assert_array_equal(after.env.energy.numpy(), before.env.energy.numpy())
    np.testing.assert_array_equal(np.array(after.vm_pu), np.array(before.vm_pu))
    path.write_text("{half")  # a torn file (it is written atomically, but a disk can fail): start afresh
    assert snapshot.load(path, case) is None


def test_the_charge_points_take_back_their_transactions_registers_and_seq_no(tmp_path):
    """Their undelivered TransactionEvents too (a simulator killed while the CSMS was down and the station not yet
    back: without them the records missed the transaction's last meter values and its end)."""
    credentials = [ChargePointCredentials(k, f"CP{k:04d}", "pw") for k in range(3)]

    def site():
        return EmulatedSite(credentials, url="wss://x/ocpp", ca_file=None, ev=EVParameters(), step_minutes=15)

    running = site()
    point = running.points[1]
    point.transaction_id, point.seq_no, point.link.booted = "tx", 7, True
    point.meter.energy_register_wh, point.meter.export_register_wh = 1234.5, 67.0
    point.meter.energy_kwh_by_transaction = {"tx": [1.2, 0.1]}
    now = datetime(2020, 8, 3, 12, 45, tzinfo=UTC)
    reading = point.meter_value(now, 30.0, 0.0)
    point.offline_events = [
        replace(point.dialect.transaction_event(kind, "EVDeparted", now, seq_no=seq, transaction_id="tx",
                                                meter=reading), offline=True)
        for seq, kind in ((8, "Updated"), (9, "Ended"))
    ]  # fmt: skip
    point.needs_pending = (12.5, now)
    path = tmp_path / "simulator_state.json"  # through the file, as a restarted simulator reads it
    snapshot.save(path, snapshot.Snapshot(case={}, epoch="e", day=0, applied=[], points=snapshot.points_state(running)))
    loaded = snapshot.load(path, {})
    assert loaded is not None
    again = site()
    snapshot.restore_points(again, loaded.points)
    back = again.points[1]
    assert back.offline_events == point.offline_events and back.needs_pending == (12.5, now)
    assert again.points[0].offline_events == [] and again.points[0].needs_pending is None
    assert (back.transaction_id, back.seq_no, back.link.booted) == ("tx", 7, True)
    assert (back.meter.energy_register_wh, back.meter.export_register_wh) == (1234.5, 67.0)
    assert back.meter.energy_kwh_by_transaction == {"tx": [1.2, 0.1]} and again.points[0].transaction_id is None
