"""OCPP-J framing and schemas: the first two of the boundary's checks on every frame a charge point sends, before
the ``ocpp`` library routes it, because a charge point is hardware the CPO does not control.

1. `parse_frame`: the OCPP-J RPC framework (JSON text, an array, a MessageTypeId the dialect knows, a string
   MessageId of at most 36 characters, the element count of its type). JSON has no NaN or Infinity, and a number
   too large for a double is refused as well (``FormatViolation``).
2. `check_schema`: the action's JSON schema as the ``ocpp`` package ships it (`ocpp.messages.get_validator`),
   each violated keyword mapped to its error code (`SCHEMA_CODES`).

The third, physics and time, is `services.ocpp.plausibility`. Each raises `Refusal` with the OCPP-J error code the
specification names and a short ``reason`` the CSMS counts per charge point. OCPP 2.1's SEND (6) and
CALLRESULTERROR (5) are parsed for 2.1 connections only; neither is ever answered (OCPP 2.1 RPC framework), so a
refusal of one is only counted.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

from jsonschema.exceptions import ValidationError as SchemaError
from ocpp.messages import MessageType, get_validator

from .dialects import CALL_RESULT_ERROR, SEND, Dialect

__all__ = [
    "CALL_RESULT_ERROR",
    "MAX_MESSAGE_ID_CHARS",
    "SCHEMA_CODES",
    "SEND",
    "Frame",
    "Refusal",
    "check_schema",
    "error_frame",
    "parse_frame",
]

MAX_MESSAGE_ID_CHARS = 36
"""OCPP-J: the MessageId is a string of at most 36 characters."""
UNREADABLE_ID = "-1"
"""OCPP-J: the MessageId to answer with when the frame's own cannot be read."""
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


def _encodable(value: Any) -> bool:
    """Whether every string in a parsed frame (keys too) can be written as UTF-8."""
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return False
        return True
    if isinstance(value, list):
        return all(_encodable(item) for item in value)
    if isinstance(value, dict):
        return all(_encodable(key) and _encodable(item) for key, item in value.items())
    return True


def _readable_id(frame: Any) -> str:
    readable = isinstance(frame, list) and len(frame) > 1 and isinstance(frame[1], str)
    return frame[1] if readable and 0 < len(frame[1]) <= MAX_MESSAGE_ID_CHARS else UNREADABLE_ID


def parse_frame(raw: str | bytes, *, dialect: Dialect) -> Frame:
    """The frame's parts, or `Refusal` for anything the OCPP-J RPC framework does not allow; ``dialect``: the
    connection's OCPP version (which message types it knows)."""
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
    if not _encodable(frame):  # a lone surrogate ("\\ud800") parses, and no database or log can take it
        raise Refusal("FormatViolation", "text that is not valid Unicode (a lone surrogate)",
                      reason="unencodable_text", unique_id=unique_id)  # fmt: skip
    if not isinstance(frame, list) or len(frame) < 2:
        raise Refusal(
            "RpcFrameworkError",
            "an OCPP-J frame is an array [MessageTypeId, MessageId, ...]",
            reason="not_a_frame",
            unique_id=unique_id,
        )
    message_type = frame[0]
    known = dialect.message_types
    if isinstance(message_type, bool) or not isinstance(message_type, int) or message_type not in known:
        raise Refusal(
            "MessageTypeNotSupported",
            f"MessageTypeId {str(message_type)[:20]} is not supported ({dialect.subprotocol})",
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


def check_schema(frame: Frame, *, dialect: Dialect) -> None:
    """`Refusal` when a CALL's payload breaks its action's schema (the ``ocpp`` package's schemas)."""
    assert frame.action is not None
    validator = get_validator(MessageType.Call, frame.action, dialect.name)
    error = next(iter(validator.iter_errors(frame.payload)), None)
    if error is None:
        return
    code = SCHEMA_CODES.get(str(error.validator), "FormatViolation")
    where = "/".join(str(p) for p in error.absolute_path) or "payload"
    raise Refusal(code, f"{where}: {_short(error)}", reason=f"schema_{error.validator}", unique_id=frame.unique_id)


def _short(error: SchemaError) -> str:
    """What the schema wanted, never the value the station sent (it may be an idToken: personal data, and the
    description is logged): the keyword and its constraint, e.g. ``maxLength 36``, ``type string``."""
    constraint = error.validator_value
    if isinstance(constraint, dict | list) and len(str(constraint)) > 80:
        constraint = f"({type(constraint).__name__} of {len(constraint)})"
    return f"violates {error.validator} {constraint}"[:200]
