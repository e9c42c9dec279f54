"""The Dutch Grid-Aware Charging (GAC 2.2) rules on OpenADR 3.0.1 objects, as JSON dicts (camelCase, as they go
over the wire): what the DSO's VTN checks before it serves a program or an event, and what the CPO's VEN checks
before it applies one. Every check reports every problem it finds, each naming where (power-grid-model's way):
an empty list is a compliant object.

- A program: ``programType`` ``DSO_CPO_INTERFACE-2.2.0``, ``retailerName`` the DSO's EAN13 (with its GS1 check
  digit), ``bindingEvents`` true (OpenADR 3.0.1 has them as the program's own fields).
- A VEN: its name is the CPO's EAN13.
- An event: no priority; targets of type ``POWER_SERVICE_LOCATION``, each an EAN18 grid-connection id; one
  payload descriptor ``IMPORT_CAPACITY_LIMIT`` in ``KW`` (case-sensitive), and for V2G at most one more,
  ``EXPORT_CAPACITY_LIMIT`` in ``KW``; intervals continuous (one ``intervalPeriod`` on the event) or separated (one
  on each interval), ids strictly increasing, without gaps or overlaps, each with one finite, non-negative value per
  payload type; and (a ``published_at`` given) covering the two local calendar days after publication,
  Europe/Amsterdam midnight to midnight: 47, 48 or 49 hours.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping, Sequence
from datetime import UTC, date, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

PROGRAM_TYPE = "DSO_CPO_INTERFACE-2.2.0"
IMPORT_LIMIT, EXPORT_LIMIT = "IMPORT_CAPACITY_LIMIT", "EXPORT_CAPACITY_LIMIT"
UNITS = "KW"
TARGET_TYPE = "POWER_SERVICE_LOCATION"
LOCAL = ZoneInfo("Europe/Amsterdam")
SAFE_MODE = "SAFE_MODE"
"""The ``eventName`` of a program's safe-mode event (GAC 2.1 required one in each program): one interval of limits
that a VEN applies while it cannot reach the VTN; not held to the two-day span."""
MAX_LIMIT_KW = 1e6
"""A limit above 1 GW at one grid connection of a distribution grid is a wrong message, not a limit."""
DURATION = re.compile(r"^P(?:(?P<days>\d+)D)?(?:T(?:(?P<hours>\d+)H)?(?:(?P<minutes>\d+)M)?(?:(?P<seconds>\d+)S)?)?$")


def gs1_check_digit_ok(code: str, length: int) -> bool:
    """``code`` is ``length`` digits whose last is the GS1 check digit of the others (EAN13, EAN18)."""
    if len(code) != length or not code.isdigit():
        return False
    digits = [int(c) for c in code[:-1]]
    # GS1: from the right of the payload, weights 3, 1, 3, 1, ...
    total = sum(d * (3 if k % 2 == 0 else 1) for k, d in enumerate(reversed(digits)))
    return (10 - total % 10) % 10 == int(code[-1])


def ean13(code: str) -> str:
    """A valid EAN13 with its GS1 check digit appended to a 12-digit payload (tests and demos name parties so)."""
    for check in "0123456789":
        if gs1_check_digit_ok(code + check, 13):
            return code + check
    raise ValueError(f"{code!r} is not a 12-digit payload")


def ean18(code: str) -> str:
    """A valid EAN18 grid-connection id from a 17-digit payload."""
    for check in "0123456789":
        if gs1_check_digit_ok(code + check, 18):
            return code + check
    raise ValueError(f"{code!r} is not a 17-digit payload")


def duration_of(text: str) -> timedelta | None:
    """An ISO 8601 duration of days, hours, minutes and seconds (``PT15M``), or None when it is not one."""
    match = DURATION.fullmatch(text) if isinstance(text, str) else None
    if match is None or text in ("P", "PT"):
        return None
    return timedelta(**{k: int(v) for k, v in match.groupdict().items() if v is not None})


def two_local_days(published_at: datetime) -> tuple[datetime, datetime]:
    """The span GAC events cover: the two Europe/Amsterdam calendar days after ``published_at``, in UTC."""
    day: date = published_at.astimezone(LOCAL).date() + timedelta(days=1)
    start = datetime(day.year, day.month, day.day, tzinfo=LOCAL)
    after = day + timedelta(days=2)
    return start.astimezone(UTC), datetime(after.year, after.month, after.day, tzinfo=LOCAL).astimezone(UTC)


def program_problems(program: Mapping[str, Any]) -> list[str]:
    """Every way ``program`` (OpenADR 3.0.1: the program's own fields) is not a GAC 2.2 program."""
    problems = []
    if program.get("programType") != PROGRAM_TYPE:
        problems.append(f"programType: must be {PROGRAM_TYPE!r}")
    retailer = program.get("retailerName")
    if not isinstance(retailer, str) or not gs1_check_digit_ok(retailer, 13):
        problems.append("retailerName: must be the DSO's EAN13 (13 digits, GS1 check digit)")
    if program.get("bindingEvents") is not True:
        problems.append("bindingEvents: must be true")
    if not program.get("programName"):
        problems.append("programName: missing")
    return problems


def ven_problems(ven: Mapping[str, Any]) -> list[str]:
    """Every way ``ven`` is not a GAC VEN: its name is the CPO's EAN13."""
    name = ven.get("venName")
    return [] if isinstance(name, str) and gs1_check_digit_ok(name, 13) else ["venName: must be the CPO's EAN13"]


def _descriptor_problems(event: Mapping[str, Any]) -> tuple[list[str], list[str]]:
    """Problems of the payload descriptors, and the payload types they declare."""
    descriptors = event.get("payloadDescriptors")
    if not isinstance(descriptors, list) or not descriptors:
        return ["payloadDescriptors: missing"], []
    problems, kinds = [], []
    for k, descriptor in enumerate(descriptors):
        kind, units = descriptor.get("payloadType"), descriptor.get("units")
        if kind not in (IMPORT_LIMIT, EXPORT_LIMIT):
            problems.append(f"payloadDescriptors[{k}].payloadType: {kind!r}, not {IMPORT_LIMIT} or {EXPORT_LIMIT}")
        if units != UNITS:
            problems.append(f"payloadDescriptors[{k}].units: {units!r}, must be {UNITS!r} (case-sensitive)")
        kinds.append(kind)
    if IMPORT_LIMIT not in kinds:
        problems.append(f"payloadDescriptors: no {IMPORT_LIMIT}")
    if len(kinds) != len(set(kinds)):
        problems.append("payloadDescriptors: a payload type declared twice")
    return problems, kinds


def _target_problems(event: Mapping[str, Any]) -> list[str]:
    targets = event.get("targets")
    if not isinstance(targets, list) or not targets:
        return ["targets: missing (the grid connections it binds)"]
    problems = []
    for k, target in enumerate(targets):
        if target.get("type") != TARGET_TYPE:
            problems.append(f"targets[{k}].type: {target.get('type')!r}, must be {TARGET_TYPE}")
        values = target.get("values") or []
        if not values or not all(isinstance(v, str) and gs1_check_digit_ok(v, 18) for v in values):
            problems.append(f"targets[{k}].values: must be EAN18 grid-connection ids (18 digits, GS1 check digit)")
    return problems


def _period(period: Any, where: str, problems: list[str]) -> tuple[datetime, timedelta] | None:
    if not isinstance(period, Mapping):
        return None
    try:
        start = datetime.fromisoformat(str(period.get("start")).replace("Z", "+00:00"))
    except ValueError:
        problems.append(f"{where}.start: not an ISO 8601 time")
        return None
    duration = duration_of(period.get("duration", ""))
    if start.tzinfo is None:
        problems.append(f"{where}.start: without a time zone")
        return None
    if duration is None or duration <= timedelta(0):
        problems.append(f"{where}.duration: not a positive ISO 8601 duration")
        return None
    return start, duration


def _payload_problems(interval: Mapping[str, Any], where: str, kinds: Sequence[str]) -> list[str]:
    problems, seen = [], []
    for payload in interval.get("payloads") or []:
        kind, values = payload.get("type"), payload.get("values")
        seen.append(kind)
        if kind not in kinds:
            problems.append(f"{where}.payloads: {kind!r} is not a declared payload type")
        if not isinstance(values, list) or len(values) != 1:
            problems.append(f"{where}.payloads[{kind}]: must hold exactly one value")
            continue
        value = values[0]
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
            problems.append(f"{where}.payloads[{kind}]: {value!r} is not a finite, non-negative limit [kW]")
        elif value > MAX_LIMIT_KW:
            problems.append(f"{where}.payloads[{kind}]: {value!r} kW is not a plausible limit (above {MAX_LIMIT_KW:g})")
    missing = [k for k in kinds if k not in seen]
    if missing:
        problems.append(f"{where}.payloads: no {', '.join(missing)}")
    if len(seen) != len(set(seen)):
        problems.append(f"{where}.payloads: a payload type given twice")
    return problems


def interval_spans(event: Mapping[str, Any], problems: list[str]) -> list[tuple[datetime, datetime]]:
    """Each interval's [start, end) in UTC (continuous: from the event's period; separated: each its own), with
    the problems of the definition appended to ``problems``."""
    intervals = event.get("intervals") or []
    shared = event.get("intervalPeriod")
    own = [i.get("intervalPeriod") for i in intervals]
    if shared is not None and any(p is not None for p in own):
        problems.append("intervals: an intervalPeriod on the event and on intervals (continuous or separated)")
        return []
    if shared is None and any(p is None for p in own):
        problems.append("intervals: an interval without intervalPeriod, and none on the event")
        return []
    spans = []
    if shared is not None:
        period = _period(shared, "intervalPeriod", problems)
        if period is None:
            return []
        start, step = period
        spans = [(start + k * step, start + (k + 1) * step) for k in range(len(intervals))]
    else:
        for k, p in enumerate(own):
            period = _period(p, f"intervals[{k}].intervalPeriod", problems)
            if period is None:
                return []
            spans.append((period[0], period[0] + period[1]))
    return [(a.astimezone(UTC), b.astimezone(UTC)) for a, b in spans]


def event_problems(event: Mapping[str, Any], *, published_at: datetime | None = None) -> list[str]:
    """Every way ``event`` is not a GAC 2.2 capacity-limit event (``published_at``: also its two-day span)."""
    problems = []
    if event.get("priority") is not None:
        problems.append("priority: must not be set")
    if not event.get("programID"):
        problems.append("programID: missing")
    problems += _target_problems(event)
    descriptor_problems, kinds = _descriptor_problems(event)
    problems += descriptor_problems
    intervals = event.get("intervals")
    if not isinstance(intervals, list) or not intervals:
        return [*problems, "intervals: none"]
    ids = [i.get("id") for i in intervals]
    if not all(isinstance(i, int) for i in ids) or any(b <= a for a, b in itertools.pairwise(ids)):
        problems.append("intervals.id: must be integers, strictly increasing")
    for k, interval in enumerate(intervals):
        problems += _payload_problems(interval, f"intervals[{k}]", kinds)
    spans = interval_spans(event, problems)
    for k, ((_, end), (start, _)) in enumerate(itertools.pairwise(spans)):
        if start > end:
            problems.append(f"intervals[{k + 1}]: starts {start - end} after the previous one ends (a gap)")
        elif start < end:
            problems.append(f"intervals[{k + 1}]: starts {end - start} before the previous one ends (an overlap)")
    if event.get("eventName") == SAFE_MODE:
        if len(intervals) != 1:
            problems.append(f"intervals: a {SAFE_MODE} event holds exactly one interval, not {len(intervals)}")
    elif published_at is not None and spans:
        first, last = two_local_days(published_at)
        if (spans[0][0], spans[-1][1]) != (first, last):
            hours = (last - first) / timedelta(hours=1)
            problems.append(
                f"intervals: cover {spans[0][0].isoformat()} to {spans[-1][1].isoformat()}, not the two local days "
                f"after publication ({first.isoformat()} to {last.isoformat()}, {hours:.0f} h)"
            )
    return problems


def limits_kw(event: Mapping[str, Any], kind: str = IMPORT_LIMIT) -> list[tuple[datetime, datetime, float]]:
    """The limits of a compliant event: (start, end, kW) per interval, UTC."""
    problems: list[str] = []
    spans = interval_spans(event, problems)
    values = [
        next(float(p["values"][0]) for p in interval["payloads"] if p["type"] == kind)
        for interval in event.get("intervals") or []
    ]
    return [(a, b, v) for (a, b), v in zip(spans, values, strict=True)]


INTERVAL = timedelta(minutes=15)


def capacity_event(
    program_id: str,
    connections: Sequence[str],
    published_at: datetime,
    import_kw: Sequence[float],
    export_kw: Sequence[float] | None = None,
    *,
    name: str = "capacity-limits",
    start: datetime | None = None,
) -> dict[str, Any]:
    """A GAC 2.2 event of 15-minute limits over the two local days after ``published_at`` (one value per
    interval: 188, 192 or 196 of them, as the days have 47, 48 or 49 hours), continuous intervals; with ``start``,
    one interval per value from there instead (a replay in simulated time, whose VTN does not check the span)."""
    if start is None:
        start, end = two_local_days(published_at)
        count = (end - start) // INTERVAL
    else:
        count = len(import_kw)
        end = start + count * INTERVAL
    if len(import_kw) != count or (export_kw is not None and len(export_kw) != count):
        raise ValueError(f"{count} intervals from {start.isoformat()} to {end.isoformat()}, not {len(import_kw)}")
    descriptors = [{"objectType": "EVENT_PAYLOAD_DESCRIPTOR", "payloadType": IMPORT_LIMIT, "units": UNITS}]
    if export_kw is not None:
        descriptors.append({"objectType": "EVENT_PAYLOAD_DESCRIPTOR", "payloadType": EXPORT_LIMIT, "units": UNITS})
    intervals = []
    for k in range(count):
        payloads = [{"type": IMPORT_LIMIT, "values": [float(import_kw[k])]}]
        if export_kw is not None:
            payloads.append({"type": EXPORT_LIMIT, "values": [float(export_kw[k])]})
        intervals.append({"id": k, "payloads": payloads})
    return {
        "programID": program_id,
        "eventName": name,
        "targets": [{"type": TARGET_TYPE, "values": list(connections)}],
        "payloadDescriptors": descriptors,
        "intervalPeriod": {"start": start.isoformat().replace("+00:00", "Z"), "duration": "PT15M"},
        "intervals": intervals,
    }


def safe_mode_event(
    program_id: str,
    connections: Sequence[str],
    start: datetime,
    import_kw: float,
    export_kw: float | None = None,
    *,
    duration: str = "P366D",
) -> dict[str, Any]:
    """The program's safe-mode event: from ``start`` on, the limits a VEN that lost the VTN applies."""
    event = capacity_event(program_id, connections, start, [import_kw], None if export_kw is None else [export_kw],
                           name=SAFE_MODE, start=start)  # fmt: skip
    event["intervalPeriod"]["duration"] = duration
    return event


__all__ = [
    "EXPORT_LIMIT",
    "IMPORT_LIMIT",
    "INTERVAL",
    "LOCAL",
    "MAX_LIMIT_KW",
    "PROGRAM_TYPE",
    "SAFE_MODE",
    "TARGET_TYPE",
    "UNITS",
    "capacity_event",
    "duration_of",
    "ean13",
    "ean18",
    "event_problems",
    "gs1_check_digit_ok",
    "interval_spans",
    "limits_kw",
    "program_problems",
    "safe_mode_event",
    "two_local_days",
    "ven_problems",
]  # fmt: skip
