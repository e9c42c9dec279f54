"""Which step numbers a receiver accepts, so that one forged or replayed message cannot poison a stream.

Every step message carries the publisher's ``epoch`` (chosen at random when the simulator starts a replay) and
its ``step``. A receiver accepts a step only within a window around the last one it accepted,
[last - `PAST_STEPS`, last + `AHEAD_STEPS`] (or around another stream's last step, for streams that follow the
simulated clock); anything outside is ``implausible_step`` and does not move the window. A restart is
recognised from a new epoch, never guessed from the step: a new epoch is accepted when it begins (step <=
`AHEAD_STEPS`), an epoch seen before is ``stale_epoch``. Inside the window a repeated step is ``duplicate`` and
an older one ``out_of_order``.

A stream that follows the simulated clock itself (``resync_after``) may also come back after a gap longer than
the window, e.g. from the other side of a network partition that healed: a jump ahead in the same epoch is
refused, but once ``resync_after`` steps in a row continue from it (s, s + 1, s + 2, ...), the window moves
there. One forged or replayed message still moves nothing; a jump needs a run of consecutive steps from the
stream's own (authenticated) publisher, not interrupted by a step inside the window.
"""

from __future__ import annotations

from collections import deque

__all__ = ["AHEAD_STEPS", "PAST_STEPS", "RESYNC_STEPS", "StepWindow"]

PAST_STEPS = 16
"""K: how far behind the last accepted step a message may be and still count as late (then out_of_order)."""
AHEAD_STEPS = 4
"""M: how far ahead of the last accepted step a message may be (a few lost messages); also how early in its
replay a new epoch must be first seen."""
RESYNC_STEPS = 3
"""Consecutive steps beyond the window after which a clock-following stream resyncs there (see the module doc)."""


class StepWindow:
    """The accepted steps of one stream (see the module doc)."""

    def __init__(self, *, past: int = PAST_STEPS, ahead: int = AHEAD_STEPS, resync_after: int | None = None) -> None:
        self.past, self.ahead, self.resync_after = past, ahead, resync_after
        self._jump: tuple[str, int, int] | None = None
        """(epoch, last step, how many in a row) of a run of steps beyond the window (``resync_after``)."""
        self.resyncs = 0
        """Times the window moved to a run of steps beyond it."""
        self.epoch: str | None = None
        self.last: int | None = None
        self._recent: deque[int] = deque(maxlen=past + 1)
        self._old_epochs: deque[str] = deque(maxlen=16)

    def check(self, epoch: str, step: int, *, around: StepWindow | None = None) -> str | None:
        """Accept (None) or reject (the reason) a step; an accepted one moves the window. With ``around``, the
        window is centred on that stream's last accepted step instead of this one's."""
        anchor = around if around is not None and around.last is not None else self
        if anchor.last is None or anchor.epoch is None:
            return self._accept(epoch, step, restart=epoch != self.epoch)
        if epoch != anchor.epoch:
            if epoch in self._old_epochs or epoch in anchor._old_epochs:
                return "stale_epoch"
            if step > self.ahead:
                return "implausible_step"
            return self._accept(epoch, step, restart=epoch != self.epoch)
        if not anchor.last - self.past <= step <= anchor.last + self.ahead:
            if around is None and self.resync_after is not None and step > anchor.last + self.ahead:
                return self._run_ahead(epoch, step)
            return "implausible_step"
        if epoch != self.epoch:  # the anchor's epoch, new to this stream
            return self._accept(epoch, step, restart=True)
        if step in self._recent:
            return "duplicate"
        if self.last is not None and step < self.last:
            return "out_of_order"
        return self._accept(epoch, step, restart=False)

    def _run_ahead(self, epoch: str, step: int) -> str | None:
        """A step beyond the window: refused, unless it completes a run of ``resync_after`` consecutive ones."""
        assert self.resync_after is not None
        run = self._jump
        count = run[2] + 1 if run is not None and run[0] == epoch and step == run[1] + 1 else 1
        self._jump = (epoch, step, count)
        if count < self.resync_after:
            return "implausible_step"
        self.resyncs += 1
        self._recent.clear()
        return self._accept(epoch, step, restart=False)

    def _accept(self, epoch: str, step: int, *, restart: bool) -> str | None:
        self._jump = None  # a step inside the window breaks a run beyond it: the run must be uninterrupted
        if restart:
            if self.epoch is not None:
                self._old_epochs.append(self.epoch)
            self._recent.clear()
        self.epoch, self.last = epoch, step
        self._recent.append(step)
        return None
