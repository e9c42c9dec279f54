"""What the agent learns, as facts for the system of record (`services.records`): every decision (step, mode,
policy, decision time, the setpoints' totals, the lowest and highest voltage the power flow predicts for them,
and once the simulator has applied them the measured ones) and the DSO feed steps it decided on.

`Controller.decide` only notes what it decided; `record` runs after the setpoints are published (the predicted
voltages cost a power flow) and queues the facts, which the writer's thread writes (`RecordWriter`). Each decision's
row and ledger row carry the decider's lease epoch (`Setpoints.decider`): the system of record keeps the newest
decider's row of a step (`services.records.schema.FENCED`), so a stale decider woken after a takeover cannot
overwrite it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from services.records import RecordWriter
from services.schemas import FeedStep, FleetTelemetry, Setpoints, Voltages
from simulator.physics.dynamics import ChargingPhysics, Exogenous

from .dso import LimitStep

log = logging.getLogger("cpo_agent.records")


@dataclass(frozen=True)
class Decided:
    """One decision, as `Controller.decide` left it for the journal."""

    setpoints: Setpoints
    fleet: FleetTelemetry | None
    """None: decided without fleet telemetry (``chargers_unreachable``)."""
    feed: FeedStep | None
    """The DSO feed step decided on (None: the safe fallback's flat charging, or none at all)."""
    predicted_vm_pu: np.ndarray | None = None
    """|V| per bus the exact power flow gave for these setpoints while deciding (the shield's), if any."""
    dso: LimitStep | None = None
    """The DSO's limit the step was decided under (OpenADR 3), if any."""
    recut: bool = False
    """The step's setpoints cut again to a DSO limit that changed mid-step (`Controller.limit_changed`): its
    decision row gets the new totals, its ledger row the new limit."""


class Journal:
    """The agent's side of the records."""

    def __init__(self, writer: RecordWriter) -> None:
        self.writer = writer

    def record(
        self, decided: Decided, *, physics: ChargingPhysics | None = None, exogenous: Exogenous | None = None
    ) -> None:
        """Queue a decision and the feed step it used, with the lowest and highest voltage predicted for the
        setpoints: those the decision already solved for, else the power flow of the step's physics and inputs."""
        setpoints = decided.setpoints
        power = np.asarray(setpoints.power_kw, dtype=float)
        if decided.recut and decided.dso is not None:
            self.writer.update("decisions", {"epoch": setpoints.epoch, "step": setpoints.step,
                                             "decider": setpoints.decider,
                                             "charge_kw": float(power[power > 0].sum()),
                                             "discharge_kw": float(-power[power < 0].sum())})  # fmt: skip
            self.writer.submit("dso_limits", self._dso_row(setpoints, decided.dso))
            self.writer.flush()
            return
        low = high = None
        if decided.predicted_vm_pu is not None:
            low, high = float(decided.predicted_vm_pu.min()), float(decided.predicted_vm_pu.max())
        elif physics is not None and exogenous is not None:
            try:
                result = physics.voltages(torch.as_tensor(power, dtype=torch.float64)[None, :], exogenous)
                vm = result.vm_pu[0]
                low, high = float(vm.min()), float(vm.max())
            except Exception as error:  # a prediction that fails must not lose the decision's record
                log.warning("step %d: no voltage prediction for the record (%s)", setpoints.step, error)
        sessions = 0 if decided.fleet is None else int(decided.fleet.present.sum())
        self.writer.submit("decisions", {
            "epoch": setpoints.epoch, "step": setpoints.step, "site": setpoints.site, "time": setpoints.time,
            "mode": setpoints.mode, "policy": setpoints.policy, "decision_ms": setpoints.decision_ms,
            "charge_kw": float(power[power > 0].sum()), "discharge_kw": float(-power[power < 0].sum()),
            "sessions": sessions, "vm_min_pu_predicted": low, "vm_max_pu_predicted": high,
            "decider": setpoints.decider,
        })  # fmt: skip
        feed = decided.feed
        if feed is not None:
            self.writer.submit("feed_steps", {
                "epoch": feed.epoch, "step": feed.step, "time": feed.time, "feeder": feed.feeder,
                "price_charge_eur_mwh": feed.price_charge_eur_mwh,
                "price_discharge_eur_mwh": feed.price_discharge_eur_mwh,
                "load_kw_total": float(feed.load_kw.sum()), "load_kvar_total": float(feed.load_kvar.sum()),
                "pv_kw_total": float(feed.pv_kw.sum()),
            })  # fmt: skip
        if decided.dso is not None:
            self.writer.submit("dso_limits", self._dso_row(setpoints, decided.dso))
        self.writer.flush()

    @staticmethod
    def _dso_row(setpoints: Setpoints, under: LimitStep) -> dict[str, object]:
        limit, in_force = under.in_force.limit, under.in_force
        return {
            "site": setpoints.site, "decider": setpoints.decider, "epoch": under.epoch, "step": under.step,
            "time": under.time, "source": in_force.source,
            "event_id": in_force.event_id, "event_modified_at": in_force.modified_at,
            "import_limit_kw": limit.import_kw, "export_limit_kw": limit.export_kw, "policy_kw": under.policy_kw,
            "import_limit_before_kw": None if under.limit_before is None else under.limit_before.import_kw,
            "setpoints_kw": under.setpoints_kw, "reach_s": under.reach_s,
        }  # fmt: skip

    def dso_measured(self, site: str, under: LimitStep) -> None:
        """The connection's measured import for a step decided under a DSO limit, onto its ledger row."""
        self.writer.update("dso_limits", {"site": site, "epoch": under.epoch, "step": under.step,
                                          "measured_kw": under.measured_kw})  # fmt: skip

    def measured(self, voltages: Voltages) -> None:
        """The voltages the simulator measured for a decided step, onto that decision's row."""
        self.writer.update("decisions", {
            "epoch": voltages.epoch, "step": voltages.step,
            "vm_min_pu_measured": float(voltages.vm_pu.min()), "vm_max_pu_measured": float(voltages.vm_pu.max()),
        })  # fmt: skip


__all__ = ["Decided", "Journal"]
