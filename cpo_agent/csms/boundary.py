"""The charge-point boundary: every frame a charge point sends is screened here before the ``ocpp`` library
routes it, because a charge point is hardware the CPO does not control.

Three checks, in order, each raising `Refusal` with the OCPP-J error code the specification names:

1. `parse_frame`: the OCPP-J RPC framework (JSON text, an array, a known MessageTypeId, a string MessageId of at
   most 36 characters, the element count of its type). JSON has no NaN or Infinity, and a number too large for
   a double is refused as well (``FormatViolation``).
2. `check_schema`: the action's JSON schema as the ``ocpp`` package ships it (`ocpp.messages.get_validator`),
   each violated keyword mapped to its error code (`SCHEMA_CODES`).
3. `Plausibility.check`: physics and time. SoC in 0-100 %, |power| at most the EVSE's rating + 10 %, the energy
   register never decreasing within a transaction, unit multipliers within -3..3, energies and powers of
   NotifyEVChargingNeeds non-negative and bounded, and every timestamp RFC 3339 with a zone and within the
   window `PAST_WINDOW` .. `FUTURE_WINDOW` around the CSMS's clock (``PropertyConstraintViolation``).

A refused frame never reaches a handler, so the port keeps its last good state. Every refusal has a short
``reason`` the gateway counts per charge point. OCPP 2.1's SEND (6) and CALLRESULTERROR (5) are parsed for 2.1
connections only; neither is ever answered (OCPP 2.1 RPC framework), so a refusal of one is only counted.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from jsonschema.exceptions import ValidationError as SchemaError
from ocpp.messages import MessageType, get_validator

from services.clock import parse_ocpp_timestamp

__all__ = [
    "CALL_RESULT_ERROR",
    "FUTURE_WINDOW",
    "MAX_MESSAGE_ID_CHARS",
    "PAST_WINDOW",
    "SCHEMA_CODES",
    "SEND",
    "Frame",
    "Plausibility",
    "Refusal",
    "check_schema",
    "error_frame",
    "parse_frame",
]

CALL_RESULT_ERROR = 5
"""OCPP 2.1 CALLRESULTERROR: an error about a CALLRESULT the other side sent; never answered."""
SEND = 6
"""OCPP 2.1 SEND: an unconfirmed message; never answered."""
MAX_MESSAGE_ID_CHARS = 36
"""OCPP-J: the MessageId is a string of at most 36 characters."""
UNREADABLE_ID = "-1"
"""OCPP-J: the MessageId to answer with when the frame's own cannot be read."""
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
SCHEMA_CODES = {
    "type": "TypeConstraintViolation",
    "maxLength": "TypeConstraintViolation",
    "minLength": "TypeConstraintViolation",
    "required": "OccurrenceConstraintViolation",
    "minItems": "OccurrenceConstraintViolation",
    "maxItems": "OccurrenceConstraintViolation",
    "enum": "PropertyConstraintViolation",
    "minimum": "PropertyConstraintViolation",
    "maximum": "PropertyConstraintViolation",
    "exclusiveMinimum": "PropertyConstraintViolation",
    "exclusiveMaximum": "PropertyConstraintViolation",
    "pattern": "PropertyConstraintViolation",
    "additionalProperties": "FormatViolation",
}
"""JSON-schema keyword violated -> OCPP-J error code (OCPP-J 2.0.1 section 4.3: data types are type
constraints, presence and counts occurrence constraints, values property constraints, structure format);
any other keyword is a FormatViolation."""
FRAME_HEAD = re.compile(r'\s*\[\s*2\s*,\s*"([^"\\]{1,36})"\s*,')
"""The start of a CALL, ``[2, "<MessageId>",``: the MessageId of a frame whose JSON is broken further on."""
RFC3339 = re.compile(r"\d{4}-\d{2}-\d{2}[Tt]\d{2}:\d{2}:\d{2}(\.\d{1,9})?([Zz]|[+-]\d{2}:\d{2})")


class Refusal(Exception):
    """A frame refused at the boundary: the OCPP-J error ``code`` to answer with (when ``answer``), the
    MessageId to answer to, and the ``reason`` counted per charge point."""

    def __init__(self, code: str, description: str, *, reason: str, unique_id: str, answer: bool = True) -> None:
        super().__init__(f"{code}: {description}")
        self.code, self.description, self.reason = code, description, reason
        self.unique_id, self.answer = unique_id, answer


@dataclass(frozen=True)
class Frame:
    """One screened OCPP-J frame."""

    message_type: int
    unique_id: str
    action: str | None
    """The action of a CALL or SEND; None for results and errors."""
    payload: Any


def error_frame(unique_id: str, code: str, description: str) -> str:
    """A CALLERROR frame ``[4, id, code, description, {}]`` (the description cut to 255 characters)."""
    return json.dumps([MessageType.CallError, unique_id, code, description[:255], {}])


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:40]} is out of the range of a double")
    return value


def _readable_id(frame: Any) -> str:
    readable = isinstance(frame, list) and len(frame) > 1 and isinstance(frame[1], str)
    return frame[1] if readable and 0 < len(frame[1]) <= MAX_MESSAGE_ID_CHARS else UNREADABLE_ID


def parse_frame(raw: str | bytes, *, version: str) -> Frame:
    """The frame's parts, or `Refusal` for anything the OCPP-J RPC framework does not allow; ``version`` is the
    connection's subprotocol (``ocpp2.0.1`` or ``ocpp2.1``)."""
    if isinstance(raw, bytes):
        raise Refusal("RpcFrameworkError", "OCPP-J frames are text, not binary", reason="binary_frame", unique_id="-1")
    try:
        frame = json.loads(raw, parse_constant=_no_constant, parse_float=_finite_float)
    except ValueError as exc:
        reason = "non_finite_number" if "JSON number" in str(exc) or "range" in str(exc) else "not_json"
        # The MessageId can often still be read (a NaN deep in the payload): answer the caller's own call.
        head = FRAME_HEAD.match(raw)
        unique_id = head[1] if head else UNREADABLE_ID
        raise Refusal("FormatViolation", f"not valid JSON: {exc}", reason=reason, unique_id=unique_id) from None
    unique_id = _readable_id(frame)
    if not isinstance(frame, list) or len(frame) < 2:
        raise Refusal(
            "RpcFrameworkError",
            "an OCPP-J frame is an array [MessageTypeId, MessageId, ...]",
            reason="not_a_frame",
            unique_id=unique_id,
        )
    message_type = frame[0]
    known = {MessageType.Call, MessageType.CallResult, MessageType.CallError}
    if version == "ocpp2.1":
        known |= {CALL_RESULT_ERROR, SEND}
    if isinstance(message_type, bool) or not isinstance(message_type, int) or message_type not in known:
        raise Refusal(
            "MessageTypeNotSupported",
            f"MessageTypeId {str(message_type)[:20]} is not supported ({version})",
            reason="unknown_message_type",
            unique_id=unique_id,
        )
    unanswered = message_type in (CALL_RESULT_ERROR, SEND, MessageType.CallResult, MessageType.CallError)
    if not isinstance(frame[1], str) or not 0 < len(frame[1]) <= MAX_MESSAGE_ID_CHARS:
        raise Refusal(
            "RpcFrameworkError",
            f"the MessageId must be a string of 1 to {MAX_MESSAGE_ID_CHARS} characters",
            reason="bad_message_id",
            unique_id=UNREADABLE_ID,
            answer=not unanswered,
        )
    expected = {MessageType.Call: 4, SEND: 4, MessageType.CallResult: 3, MessageType.CallError: 5}
    size = expected.get(message_type, 5)
    if len(frame) != size:
        raise Refusal(
            "RpcFrameworkError",
            f"a frame of MessageTypeId {message_type} has {size} elements, got {len(frame)}",
            reason="wrong_element_count",
            unique_id=frame[1],
            answer=not unanswered,
        )
    if message_type in (MessageType.Call, SEND):
        action, payload = frame[2], frame[3]
        if not isinstance(action, str) or not isinstance(payload, dict):
            raise Refusal(
                "FormatViolation",
                "a CALL is [2, MessageId, Action, {payload}]",
                reason="bad_call",
                unique_id=frame[1],
                answer=message_type == MessageType.Call,
            )
        return Frame(message_type, frame[1], action, payload)
    if message_type == MessageType.CallResult:
        if not isinstance(frame[2], dict):
            raise Refusal("FormatViolation", "a CALLRESULT's payload is an object", reason="bad_result",
                          unique_id=frame[1], answer=False)  # fmt: skip
        return Frame(message_type, frame[1], None, frame[2])
    return Frame(message_type, frame[1], None, frame[2:])


def check_schema(frame: Frame, *, version: str) -> None:
    """`Refusal` when a CALL's payload breaks its action's schema (the ``ocpp`` package's schemas)."""
    assert frame.action is not None
    validator = get_validator(MessageType.Call, frame.action, version.removeprefix("ocpp"))
    error = next(iter(validator.iter_errors(frame.payload)), None)
    if error is None:
        return
    code = SCHEMA_CODES.get(str(error.validator), "FormatViolation")
    where = "/".join(str(p) for p in error.absolute_path) or "payload"
    raise Refusal(code, f"{where}: {_short(error)}", reason=f"schema_{error.validator}", unique_id=frame.unique_id)


def _short(error: SchemaError) -> str:
    return error.message[:200]


class Plausibility:
    """Physical and temporal bounds on what a charge point reports (see the module doc).

    ``rating_kw``: the EVSE's rating (energies are bounded by `MAX_ENERGY_WH`). `check` is pure but for the
    energy registers it remembers per transaction (`accept_register`)."""

    def __init__(self, *, rating_kw: float) -> None:
        self.rating_kw = rating_kw
        self.registers_wh: dict[str, float] = {}
        """The last accepted Energy.Active.Import.Register per transaction id [Wh]."""

    def check(self, action: str, payload: dict[str, Any], *, now: datetime | None, unique_id: str) -> float | None:
        """Raise `Refusal` for an implausible value; returns the frame's highest energy register [Wh] when it
        carries one (to `accept_register` once the frame is handled). ``now``: the CSMS's clock, None while it
        does not know the time yet (a CSMS restarted mid-day, before the next clock message): timestamps are then
        checked for their form only."""

        def refuse(reason: str, description: str) -> Refusal:
            return Refusal("PropertyConstraintViolation", description, reason=reason, unique_id=unique_id)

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
        register = None
        for sample in _sampled_values(action, payload):
            unit = dict(sample.get("unitOfMeasure") or {})
            unit.setdefault("unit", sample.get("unit", ""))  # OCPP 1.6: the unit is on the sample itself
            multiplier = unit.get("multiplier", 0)
            if not -3 <= multiplier <= 3:
                raise refuse("implausible_multiplier", f"unit multiplier {multiplier} is not within -3..3")
            try:  # a number in 2.x; a decimal string in 1.6 ("NaN" and "inf" parse, and are refused below)
                value = float(sample["value"]) * 10.0**multiplier
            except (TypeError, ValueError):
                raise refuse("not_a_number", f"sampled value {str(sample['value'])[:40]!r} is not a number") from None
            if not math.isfinite(value):
                raise refuse("non_finite_number", f"sampled value {sample['value']!r} is not finite")
            measurand = sample.get("measurand", "Energy.Active.Import.Register")
            if measurand == "SoC" and not 0.0 <= value <= 100.0:
                raise refuse("soc_out_of_range", f"SoC {value:g} % is not within 0-100 %")
            if measurand.startswith("Power.Active"):
                kw = value if unit.get("unit") == "kW" else value / 1000.0
                if abs(kw) > self.rating_kw * RATING_MARGIN:
                    raise refuse(
                        "power_out_of_range",
                        f"{measurand} {kw:g} kW exceeds the EVSE's rating of {self.rating_kw:g} kW + 10 %",
                    )
            if measurand in ("Energy.Active.Import.Register", "Energy.Active.Export.Register"):
                wh = value * 1000.0 if unit.get("unit") == "kWh" else value
                if wh < 0 or wh > 1e12:
                    raise refuse("register_out_of_range", f"energy register {wh:g} Wh is not within 0..1e12 Wh")
                if measurand == "Energy.Active.Import.Register":  # the one the CSMS follows per transaction
                    register = wh if register is None else max(register, wh)
        seq_no = payload.get("seqNo") if action == "TransactionEvent" else None
        if seq_no is not None and not 0 <= seq_no <= MAX_SEQ_NO:  # the schema only says "integer"
            raise refuse("implausible_seq_no", f"seqNo {seq_no} is not within 0..{MAX_SEQ_NO}")
        transaction = (payload.get("transactionInfo") or {}).get("transactionId", payload.get("transactionId"))
        if action == "StopTransaction":  # 1.6: the final register reading
            register = max(register or 0.0, float(payload.get("meterStop", 0)))
        if register is not None and transaction is not None:
            last = self.registers_wh.get(str(transaction))
            if last is not None and register < last - REGISTER_RESOLUTION_WH:
                raise refuse(
                    "register_decreased",
                    f"energy register {register:g} Wh is below {last:g} Wh reported earlier in transaction "
                    f"{transaction}",
                )
        if action == "NotifyEVChargingNeeds":
            self._check_needs(payload.get("chargingNeeds") or {}, refuse)
        return register

    def accept_register(self, transaction_id: str, register_wh: float | None, *, ended: bool = False) -> None:
        """Remember a handled frame's register (and forget a transaction that ended)."""
        if ended:
            self.registers_wh.pop(transaction_id, None)
        elif register_wh is not None:
            self.registers_wh[transaction_id] = max(register_wh, self.registers_wh.get(transaction_id, 0.0))

    def _check_needs(self, needs: dict[str, Any], refuse: Any) -> None:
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


def _timestamp(text: Any, name: str, refuse: Any) -> datetime:
    if not isinstance(text, str) or RFC3339.fullmatch(text) is None:
        raise refuse("bad_timestamp", f"{name} {str(text)[:40]!r} is not an RFC 3339 date-time with a time zone")
    try:
        return parse_ocpp_timestamp(text)
    except ValueError:
        raise refuse("bad_timestamp", f"{name} {text[:40]!r} is not a valid date-time") from None


def _timestamps(action: str, payload: dict[str, Any]) -> Iterator[tuple[str, Any]]:
    if "timestamp" in payload and action in ("StatusNotification", "TransactionEvent", "StartTransaction",
                                             "StopTransaction"):  # fmt: skip
        yield "timestamp", payload["timestamp"]
    for reading in _meter_values(action, payload):
        if "timestamp" in reading:
            yield "meterValue.timestamp", reading["timestamp"]
    if action == "NotifyEVChargingNeeds":
        needs = payload.get("chargingNeeds") or {}
        if "departureTime" in needs:
            yield "departureTime", needs["departureTime"]


def _meter_values(action: str, payload: dict[str, Any]) -> list[dict[str, Any]]:
    if action not in ("TransactionEvent", "MeterValues", "StopTransaction"):
        return []
    readings = payload.get("transactionData" if action == "StopTransaction" else "meterValue") or []
    return [r for r in readings if isinstance(r, dict)]


def _sampled_values(action: str, payload: dict[str, Any]) -> Iterator[dict[str, Any]]:
    for reading in _meter_values(action, payload):
        for sample in reading.get("sampledValue") or []:
            if isinstance(sample, dict):
                yield sample
