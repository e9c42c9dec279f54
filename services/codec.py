"""Bytes on the wire: messages without arrays are orjson, messages with arrays are a frame.

A frame is

    b"V2GF" | uint32 little-endian header length | orjson header | array bytes, back to back

where the header holds the scalar fields and, per array, its name, dtype and length. `decode` accepts either
form and raises `MessageError` with a one-line reason for anything that is not a valid message of the type.
"""

from __future__ import annotations

import struct
from typing import Any, TypeVar

import numpy as np
import orjson
from pydantic import ValidationError

from services.schemas import SCHEMA_VERSION, Message

MAGIC = b"V2GF"
_LENGTH = struct.Struct("<I")
_DTYPES = {"f8": np.float64, "i8": np.int64}
M = TypeVar("M", bound=Message)


class MessageError(ValueError):
    """A payload that is not a valid message; ``reason`` is a short category for counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode(message: Message) -> bytes:
    """A message as bytes: orjson for control messages, a frame with raw arrays for array messages."""
    fields = message.model_dump(mode="python")
    arrays = {name: value for name, value in fields.items() if isinstance(value, np.ndarray)}
    scalars = {name: value for name, value in fields.items() if name not in arrays}
    if not arrays:
        return orjson.dumps(scalars)
    specs, blobs = [], []
    for name, array in arrays.items():
        code = "f8" if array.dtype.kind == "f" else "i8"
        data = np.ascontiguousarray(array, dtype=_DTYPES[code])
        specs.append([name, code, int(data.size)])
        blobs.append(data.tobytes())
    header = orjson.dumps({"fields": scalars, "arrays": specs})
    return b"".join([MAGIC, _LENGTH.pack(len(header)), header, *blobs])


def decode(payload: bytes, model: type[M]) -> M:
    """Bytes as a message of ``model``; `MessageError` (with a reason) for anything else."""
    fields = _decode_frame(payload) if payload[:4] == MAGIC else _decode_json(payload)
    if fields.get("schema_version") != SCHEMA_VERSION:
        raise MessageError("schema_version", f"unsupported schema_version {fields.get('schema_version')!r}")
    try:
        return model.model_validate(fields)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or model.__name__
        raise MessageError("invalid", f"{model.kind}: {where}: {first['msg']}") from None


def _decode_json(payload: bytes) -> dict[str, Any]:
    try:
        fields = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:
        raise MessageError("malformed", f"not JSON: {exc}") from None
    if not isinstance(fields, dict):
        raise MessageError("malformed", f"expected a JSON object, got {type(fields).__name__}")
    return fields


def _decode_frame(payload: bytes) -> dict[str, Any]:
    view = memoryview(payload)
    try:
        (length,) = _LENGTH.unpack_from(view, 4)
        header = orjson.loads(view[8 : 8 + length])
        fields, specs = dict(header["fields"]), header["arrays"]
        offset = 8 + length
        for name, code, size in specs:
            dtype = np.dtype(_DTYPES[code])
            end = offset + int(size) * dtype.itemsize
            if end > len(payload):
                raise ValueError(f"array {name!r} runs past the end of the payload")
            fields[name] = np.frombuffer(view[offset:end], dtype=dtype)
            offset = end
        if offset != len(payload):
            raise ValueError(f"{len(payload) - offset} trailing bytes")
    except (struct.error, orjson.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise MessageError("malformed", f"bad frame: {exc}") from None
    return fields
