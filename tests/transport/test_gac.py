"""The Grid-Aware Charging 2.2 rules (`services.openadr.gac`): data-driven cases, each broken object naming every
problem it has; the two local days across both DST changes; GS1 check digits against published codes."""

from __future__ import annotations

import copy
import math
from datetime import UTC, datetime, timedelta

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.openadr import gac

DSO, CPO = gac.ean13("871234567890"), gac.ean13("871234567891")
CONNECTION = gac.ean18("87123456789012345")
PUBLISHED = datetime(2026, 6, 10, 9, 0, tzinfo=UTC)


def program():
    return {"programName": "gac-dso", "programType": "DSO_CPO_INTERFACE-2.2.0", "retailerName": DSO,
            "bindingEvents": True}  # fmt: skip


def event(export=True):
    start, end = gac.two_local_days(PUBLISHED)
    n = (end - start) // gac.INTERVAL
    return gac.capacity_event("p1", [CONNECTION], PUBLISHED, [100.0] * n, [50.0] * n if export else None)


def test_gs1_check_digits_of_published_codes():
    assert gac.gs1_check_digit_ok("4006381333931", 13)  # the GS1 example EAN13
    assert gac.gs1_check_digit_ok("5901234123457", 13) and gac.gs1_check_digit_ok("9780306406157", 13)
    assert not gac.gs1_check_digit_ok("4006381333932", 13)
    assert not gac.gs1_check_digit_ok("400638133393", 13) and not gac.gs1_check_digit_ok("40063813339x1", 13)
    wrong = CONNECTION[:-1] + str((int(CONNECTION[-1]) + 1) % 10)
    assert gac.gs1_check_digit_ok(CONNECTION, 18) and not gac.gs1_check_digit_ok(wrong, 18)


@given(st.text(alphabet="0123456789", min_size=12, max_size=12))
def test_every_12_digit_payload_has_exactly_one_check_digit(payload):
    assert sum(gac.gs1_check_digit_ok(payload + d, 13) for d in "0123456789") == 1


@pytest.mark.parametrize(
    ("published", "hours"),
    [
        (datetime(2026, 6, 10, 9, tzinfo=UTC), 48),
        (datetime(2026, 3, 27, 12, tzinfo=UTC), 47),  # 28 and 29 March: summer time starts on the 29th
        (datetime(2026, 10, 24, 12, tzinfo=UTC), 49),  # 25 and 26 October: winter time starts on the 25th
        (datetime(2026, 6, 10, 22, 30, tzinfo=UTC), 48),  # 00:30 local on the 11th: the 12th and 13th
    ],
)
def test_the_two_local_days_are_47_48_or_49_hours_from_amsterdam_midnight(published, hours):
    start, end = gac.two_local_days(published)
    assert (end - start) == timedelta(hours=hours)
    assert start.astimezone(gac.LOCAL).hour == 0 and end.astimezone(gac.LOCAL).hour == 0
    assert start.astimezone(gac.LOCAL).date() == published.astimezone(gac.LOCAL).date() + timedelta(days=1)
    built = gac.capacity_event("p1", [CONNECTION], published, [1.0] * (hours * 4))
    assert gac.event_problems(built, published_at=published) == []


def test_what_the_rules_pass_is_an_openadr_3_object_to_a_library_this_project_did_not_write():
    """toadr3's OpenADR 3.0.1 models read the program and the event as they are."""
    from toadr3.models import Event, Program

    parsed = Event.model_validate(event())
    assert len(parsed.intervals) == 192 and parsed.payload_descriptors[1].payload_type == "EXPORT_CAPACITY_LIMIT"
    assert parsed.targets[0].values == [CONNECTION]
    read = Program.model_validate(program())
    assert (read.program_type, read.retailer_name, read.binding_events) == ("DSO_CPO_INTERFACE-2.2.0", DSO, True)


def test_a_compliant_program_ven_and_event_have_no_problem():
    assert gac.program_problems(program()) == []
    assert gac.ven_problems({"venName": CPO}) == []
    assert gac.event_problems(event(), published_at=PUBLISHED) == []
    limits = gac.limits_kw(event())
    assert len(limits) == 192 and limits[0][2] == 100.0 and limits[1][0] == limits[0][1]
    assert gac.limits_kw(event(), gac.EXPORT_LIMIT)[0][2] == 50.0


def broken(change):
    value = event()
    change(value)
    return value


def setter(path, new):
    def change(obj):
        *parents, last = path
        for key in parents:
            obj = obj[key]
        obj[last] = new

    return change


EVENT_CASES = {
    "a priority": (setter(["priority"], 1), ["priority: must not be set"]),
    "no program": (setter(["programID"], ""), ["programID: missing"]),
    "a target that is no EAN18": (setter(["targets", 0, "values"], ["123"]), ["targets[0].values"]),
    "another target type": (setter(["targets", 0, "type"], "VEN_NAME"), ["targets[0].type"]),
    "units in lower case": (setter(["payloadDescriptors", 0, "units"], "kW"), ["payloadDescriptors[0].units"]),
    "a price": (setter(["payloadDescriptors", 0, "payloadType"], "PRICE"),
                ["payloadDescriptors[0].payloadType", "no IMPORT_CAPACITY_LIMIT", "not a declared payload type"]),
    "a negative limit": (setter(["intervals", 3, "payloads", 0, "values"], [-5.0]), ["intervals[3].payloads"]),
    "a NaN limit": (setter(["intervals", 4, "payloads", 0, "values"], [math.nan]), ["intervals[4].payloads"]),
    "two values": (setter(["intervals", 5, "payloads", 0, "values"], [1.0, 2.0]), ["exactly one value"]),
    "ids not increasing": (setter(["intervals", 6, "id"], 2), ["strictly increasing"]),
    "no duration": (setter(["intervalPeriod", "duration"], "15 minutes"), ["intervalPeriod.duration"]),
    "a naive start": (setter(["intervalPeriod", "start"], "2026-06-10T22:00:00"), ["without a time zone"]),
    "a day too short": (lambda e: e["intervals"].pop(), ["not the two local days"]),
    "an implausible limit": (setter(["intervals", 7, "payloads", 0, "values"], [2e6]), ["not a plausible limit"]),
    "a safe-mode event of many intervals": (setter(["eventName"], gac.SAFE_MODE), ["exactly one interval"]),
}  # fmt: skip


def test_a_safe_mode_event_is_one_interval_held_to_no_two_day_span():
    event = gac.safe_mode_event("p1", [gac.ean18("87123456789012345")], PUBLISHED, 20.0, 0.0)
    assert gac.event_problems(event, published_at=PUBLISHED) == []
    assert gac.limits_kw(event)[0][2] == 20.0 and gac.limits_kw(event, gac.EXPORT_LIMIT)[0][2] == 0.0


@pytest.mark.parametrize("case", EVENT_CASES, ids=list(EVENT_CASES))
def test_every_broken_event_names_its_problem(case):
    change, expected = EVENT_CASES[case]
    problems = gac.event_problems(broken(change), published_at=PUBLISHED)
    for text in expected:
        assert any(text in problem for problem in problems), (case, problems)


def test_separated_intervals_with_a_gap_and_an_overlap_name_both_and_mixing_the_two_forms_is_refused():
    value = event(export=False)
    start = datetime.fromisoformat(value.pop("intervalPeriod")["start"].replace("Z", "+00:00"))
    offsets = [0, 15, 45, 55]  # a gap before the third, an overlap before the fourth
    value["intervals"] = value["intervals"][:4]
    for interval, minutes in zip(value["intervals"], offsets, strict=True):
        interval["intervalPeriod"] = {"start": (start + timedelta(minutes=minutes)).isoformat(), "duration": "PT15M"}
    problems = gac.event_problems(value)
    assert any("a gap" in p for p in problems) and any("an overlap" in p for p in problems), problems
    mixed = copy.deepcopy(value)
    mixed["intervalPeriod"] = {"start": start.isoformat(), "duration": "PT15M"}
    assert any("continuous or separated" in p for p in gac.event_problems(mixed))


def test_a_broken_program_and_ven_name_every_problem():
    bad = {"programType": "DSO_CPO_INTERFACE-2.1.1", "retailerName": "8712345678900"}
    problems = gac.program_problems(bad)
    assert len(problems) == 4, problems  # type, retailer's check digit, binding events, name
    assert gac.ven_problems({"venName": "ven-1"}) == ["venName: must be the CPO's EAN13"]
    assert gac.duration_of("PT15M") == timedelta(minutes=15) and gac.duration_of("P1DT2H") == timedelta(hours=26)
    assert gac.duration_of("PT") is None and gac.duration_of("15M") is None
