"""The step window of a stream (`services.streams.StepWindow`), data-driven: what a receiver accepts, and how a
clock-following stream comes back after a gap longer than the window (a healed partition)."""

import pytest

from services.streams import AHEAD_STEPS, RESYNC_STEPS, StepWindow

CASES = [
    # (steps in order, resync_after, the verdicts)
    ([0, 1, 2, 3], None, [None, None, None, None]),
    ([0, 2, 2, 1], None, [None, None, "duplicate", "out_of_order"]),
    ([0, 1, 40, 41, 42, 43], None, [None, None] + ["implausible_step"] * 4),  # no resync: refused for good
    ([0, 1, 40, 41, 42, 43], RESYNC_STEPS, [None, None, "implausible_step", "implausible_step", None, None]),
    ([0, 1, 40, 2, 3], RESYNC_STEPS, [None, None, "implausible_step", None, None]),  # one forged step: nothing moved
    ([0, 1, 40, 50, 60, 2], RESYNC_STEPS, [None, None] + ["implausible_step"] * 3 + [None]),  # not consecutive
    (
        [0, 1, 40, 41, 2, 42],
        RESYNC_STEPS,
        [None, None, "implausible_step", "implausible_step", None, "implausible_step"],
    ),
    ([0, 1, 1 + AHEAD_STEPS], RESYNC_STEPS, [None, None, None]),  # inside the window: as before
]


@pytest.mark.parametrize(("steps", "resync_after", "verdicts"), CASES)
def test_a_window_accepts_and_resyncs_as_stated(steps, resync_after, verdicts):
    window = StepWindow(resync_after=resync_after)
    assert [window.check("e1", step) for step in steps] == verdicts


def test_a_resync_is_counted_and_later_steps_follow_the_new_place():
    window = StepWindow(resync_after=RESYNC_STEPS)
    for step in (0, 1, 30, 31, 32):
        window.check("e1", step)
    assert window.resyncs == 1 and window.last == 32
    assert window.check("e1", 33) is None and window.check("e1", 2) == "implausible_step"


def test_a_stream_judged_around_another_never_resyncs_by_itself():
    clock, feed = StepWindow(resync_after=RESYNC_STEPS), StepWindow(resync_after=RESYNC_STEPS)
    clock.check("e1", 0)
    assert [feed.check("e1", s, around=clock) for s in (20, 21, 22)] == ["implausible_step"] * 3
