"""The version-neutral messages this product exchanges over OCPP: what a charge point reported, once its dialect
(`services.ocpp.dialects`) has read it. The CSMS's functional blocks take these, never a version's payload."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Literal

from .meter import MeterReading

EventKind = Literal["Started", "Updated", "Ended"]


@dataclass(frozen=True)
class TransactionEvent:
    """A transaction started, updated or ended at a charge point (2.x TransactionEvent, 1.6 Start/Stop)."""

    kind: EventKind
    transaction_id: str
    timestamp: datetime
    meter: MeterReading | None = None
    id_token: str | None = None
    """The idToken presented with the event (None: none)."""
    seq_no: int | None = None
    """2.x: the station's event counter (None: 1.6, which has none)."""
    offline: bool = False
    """Queued while the station was offline (its timestamp is when it happened, not the station's now)."""
    trigger: str | None = None
    stop_reason: str | None = None


@dataclass(frozen=True)
class EvNeeds:
    """What an EV stated of itself (2.x NotifyEVChargingNeeds); None: not stated."""

    departure: datetime | None = None
    energy_amount_kwh: float | None = None
    capacity_kwh: float | None = None
    max_charge_kw: float | None = None
    max_discharge_kw: float | None = None
    bidirectional: bool = False
    """The EV offers bidirectional transfer and the version can steer it (OCPP 2.1 only)."""


__all__ = ["EvNeeds", "EventKind", "MeterReading", "TransactionEvent"]
