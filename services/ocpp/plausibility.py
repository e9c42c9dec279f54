"""Physics and time: the boundary's third check, on what a charge point reports, after the frame and its schema
(`services.ocpp.framing`).

SoC in 0-100 %, |power| at most the EVSE's rating + 10 %, the energy register never decreasing within a
transaction, unit multipliers within -3..3, energies and powers of NotifyEVChargingNeeds non-negative and
bounded, and every timestamp RFC 3339 with a zone and within the window `PAST_WINDOW` .. `FUTURE_WINDOW` around
the CSMS's clock (``PropertyConstraintViolation``). A refused frame never reaches a handler, so the port keeps its
last good state. The values are read by the same reader the CSMS's handlers use (`services.ocpp.meter`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator
from datetime import datetime, timedelta
from typing import Any

from services.clock import parse_ocpp_timestamp

from .framing import Refusal
from .meter import IMPORT_REGISTER, REGISTERS, Sample, readings, samples

__all__ = ["FUTURE_WINDOW", "PAST_WINDOW", "RATING_MARGIN", "Plausibility", "transaction_of"]

MAX_SEQ_NO = 2**31 - 1
"""Largest TransactionEvent seqNo taken (a station counts from 0, one per event; beyond, it cannot be recorded)."""
PAST_WINDOW = timedelta(days=7)
"""How far behind the CSMS's clock a charge point's timestamp may be (events queued while offline)."""
FUTURE_WINDOW = timedelta(hours=1)
"""How far ahead of the CSMS's clock a charge point's timestamp may be (clock drift)."""
DEPARTURE_WINDOW = timedelta(days=14)
"""How far ahead an EV's departure time may lie."""
REGISTER_RESOLUTION_WH = 1.0
"""An energy register may read up to 1 Wh below an earlier reading (1.6's meterStop is whole Wh, MeterValues may
carry decimals) before it counts as going backwards."""
RATING_MARGIN = 1.10
"""Reported power may exceed the EVSE's rating by 10 % (metering tolerance) before it is refused."""
MAX_ENERGY_WH = 1e6
"""Largest energy amount of NotifyEVChargingNeeds or register step taken as physical [Wh] (1 MWh)."""
MAX_REGISTER_WH = 1e12
RFC3339 = re.compile(r"\d{4}-\d{2}-\d{2}[Tt]\d{2}:\d{2}:\d{2}(\.\d{1,9})?([Zz]|[+-]\d{2}:\d{2})")
STAMPED_ACTIONS = ("StatusNotification", "TransactionEvent", "StartTransaction", "StopTransaction")
"""The requests whose own ``timestamp`` is checked."""

Refuse = Callable[[str, str], Refusal]


class Plausibility:
    """Physical and temporal bounds on what a charge point reports (see the module doc).

    ``rating_kw``: the EVSE's rating (energies are bounded by `MAX_ENERGY_WH`). `check` is pure but for the
    energy registers it remembers per charge point and transaction (`accept_register`): a station's register is
    its own, whatever another station says about a transaction of the same id."""

    def __init__(self, *, rating_kw: float) -> None:
        self.rating_kw = rating_kw
        self.registers_wh: dict[tuple[str, str], float] = {}
        """The last accepted Energy.Active.Import.Register per (charge point, transaction id) [Wh]."""

    def check(
        self, action: str, payload: dict[str, Any], *, now: datetime | None, unique_id: str, charge_point: str = ""
    ) -> float | None:
        """Raise `Refusal` for an implausible value; returns the frame's highest energy register [Wh] when it
        carries one (to `accept_register` once the frame is handled). ``now``: the CSMS's clock, None while it
        does not know the time yet (a CSMS restarted mid-day, before the next clock message): timestamps are then
        checked for their form only."""

        def refuse(reason: str, description: str) -> Refusal:
            return Refusal("PropertyConstraintViolation", description, reason=reason, unique_id=unique_id)

        self._check_timestamps(action, payload, now, refuse)
        register = None
        for sample in samples(_meter_values(action, payload)):
            wh = self._check_sample(sample, refuse)
            if wh is not None:  # the import register: the one the CSMS follows per transaction
                register = wh if register is None else max(register, wh)
        seq_no = payload.get("seqNo") if action == "TransactionEvent" else None
        if seq_no is not None and not 0 <= seq_no <= MAX_SEQ_NO:  # the schema only says "integer"
            raise refuse("implausible_seq_no", f"seqNo {seq_no} is not within 0..{MAX_SEQ_NO}")
        transaction = transaction_of(payload)
        if action == "StopTransaction":  # 1.6: the final register reading
            register = max(register or 0.0, float(payload.get("meterStop", 0)))
        if register is not None and transaction is not None:
            last = self.registers_wh.get((charge_point, transaction))
            if last is not None and register < last - REGISTER_RESOLUTION_WH:
                raise refuse(
                    "register_decreased",
                    f"energy register {register:g} Wh is below {last:g} Wh reported earlier in transaction "
                    f"{transaction}",
                )
        if action == "NotifyEVChargingNeeds":
            self._check_needs(payload.get("chargingNeeds") or {}, refuse)
        return register

    def accept_register(
        self, transaction_id: str, register_wh: float | None, *, ended: bool = False, charge_point: str = ""
    ) -> None:
        """Remember a handled frame's register (and forget a transaction that ended)."""
        key = (charge_point, transaction_id)
        if ended:
            self.registers_wh.pop(key, None)
        elif register_wh is not None:
            self.registers_wh[key] = max(register_wh, self.registers_wh.get(key, 0.0))

    @staticmethod
    def _check_timestamps(action: str, payload: dict[str, Any], now: datetime | None, refuse: Refuse) -> None:
        for name, text in _timestamps(action, payload):
            moment = _timestamp(text, name, refuse)
            if now is None:
                continue
            if name == "departureTime":
                if not now - PAST_WINDOW <= moment <= now + DEPARTURE_WINDOW:
                    raise refuse("implausible_timestamp", f"{name} {text} is not within 14 days of {now:%Y-%m-%d}")
            elif not now - PAST_WINDOW <= moment <= now + FUTURE_WINDOW:
                raise refuse(
                    "implausible_timestamp",
                    f"{name} {text} is not within 7 days before and 1 hour after the CSMS's clock ({now.isoformat()})",
                )

    def _check_sample(self, sample: Sample, refuse: Refuse) -> float | None:
        """Refuse an implausible sample; the import register's reading [Wh] when the sample is one."""
        if not -3 <= sample.multiplier <= 3:
            raise refuse("implausible_multiplier", f"unit multiplier {sample.multiplier} is not within -3..3")
        try:  # a number in 2.x; a decimal string in 1.6 ("NaN" and "inf" parse, and are refused below)
            value = sample.number()
        except (TypeError, ValueError):
            raise refuse("not_a_number", f"sampled value {str(sample.value)[:40]!r} is not a number") from None
        if not math.isfinite(value):
            raise refuse("non_finite_number", f"sampled value {sample.value!r} is not finite")
        if sample.measurand == "SoC" and not 0.0 <= value <= 100.0:
            raise refuse("soc_out_of_range", f"SoC {value:g} % is not within 0-100 %")
        if sample.measurand.startswith("Power.Active"):
            kw = sample.kilowatts()
            if abs(kw) > self.rating_kw * RATING_MARGIN:
                raise refuse(
                    "power_out_of_range",
                    f"{sample.measurand} {kw:g} kW exceeds the EVSE's rating of {self.rating_kw:g} kW + 10 %",
                )
        if sample.measurand not in REGISTERS:
            return None
        wh = sample.watt_hours()
        if wh < 0 or wh > MAX_REGISTER_WH:
            raise refuse("register_out_of_range", f"energy register {wh:g} Wh is not within 0..1e12 Wh")
        return wh if sample.measurand == IMPORT_REGISTER else None

    def _check_needs(self, needs: dict[str, Any], refuse: Refuse) -> None:
        max_kw = self.rating_kw * RATING_MARGIN
        for group in ("acChargingParameters", "dcChargingParameters", "v2xChargingParameters"):
            parameters = needs.get(group) or {}
            for name, value in parameters.items():
                if not isinstance(value, int | float) or isinstance(value, bool):
                    continue
                lower = name.lower()
                if value < 0 and "discharge" not in lower:
                    raise refuse("implausible_ev_parameter", f"{group}.{name} {value:g} is negative")
                if "energy" in lower and abs(value) > MAX_ENERGY_WH:
                    raise refuse("implausible_ev_parameter", f"{group}.{name} {value:g} Wh exceeds 1 MWh")
                if "power" in lower and abs(value) > max_kw * 1000.0:
                    raise refuse(
                        "implausible_ev_parameter",
                        f"{group}.{name} {value:g} W exceeds the EVSE's rating of {self.rating_kw:g} kW + 10 %",
                    )


def transaction_of(payload: dict[str, Any]) -> str | None:
    """The transaction a request names (2.x ``transactionInfo.transactionId``; 1.6 ``transactionId``)."""
    named = (payload.get("transactionInfo") or {}).get("transactionId", payload.get("transactionId"))
    return None if named is None else str(named)


def _timestamp(text: Any, name: str, refuse: Refuse) -> datetime:
    if not isinstance(text, str) or RFC3339.fullmatch(text) is None:
        raise refuse("bad_timestamp", f"{name} {str(text)[:40]!r} is not an RFC 3339 date-time with a time zone")
    try:
        return parse_ocpp_timestamp(text)
    except ValueError:
        raise refuse("bad_timestamp", f"{name} {text[:40]!r} is not a valid date-time") from None


def _timestamps(action: str, payload: dict[str, Any]) -> Iterator[tuple[str, Any]]:
    if "timestamp" in payload and action in STAMPED_ACTIONS:
        yield "timestamp", payload["timestamp"]
    for reading in readings(_meter_values(action, payload)):
        if "timestamp" in reading:
            yield "meterValue.timestamp", reading["timestamp"]
    if action == "NotifyEVChargingNeeds":
        needs = payload.get("chargingNeeds") or {}
        if "departureTime" in needs:
            yield "departureTime", needs["departureTime"]


def _meter_values(action: str, payload: dict[str, Any]) -> Any:
    if action not in ("TransactionEvent", "MeterValues", "StopTransaction"):
        return []
    return payload.get("transactionData" if action == "StopTransaction" else "meterValue") or []
