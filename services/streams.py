"""Which step numbers a receiver accepts, so that one forged or replayed message cannot poison a stream.

Every step message carries the publisher's ``epoch`` (chosen at random when the simulator starts a replay) and
its ``step``. A receiver accepts a step only within a window around the last one it accepted,
[last - `PAST_STEPS`, last + `AHEAD_STEPS`] (or around another stream's last step, for streams that follow the
simulated clock); anything outside is ``implausible_step`` and does not move the window. A restart is
recognised from a new epoch, never guessed from the step: a new epoch is accepted when it begins (step <=
`AHEAD_STEPS`), an epoch seen before is ``stale_epoch``. Inside the window a repeated step is ``duplicate`` and
an older one ``out_of_order``.
"""

from __future__ import annotations

from collections import deque

__all__ = ["AHEAD_STEPS", "PAST_STEPS", "StepWindow"]

PAST_STEPS = 16
"""K: how far behind the last accepted step a message may be and still count as late (then out_of_order)."""
AHEAD_STEPS = 4
"""M: how far ahead of the last accepted step a message may be (a few lost messages); also how early in its
replay a new epoch must be first seen."""


class StepWindow:
    """The accepted steps of one stream (see the module doc)."""

    def __init__(self, *, past: int = PAST_STEPS, ahead: int = AHEAD_STEPS) -> None:
        self.past, self.ahead = past, ahead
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
            return "implausible_step"
        if epoch != self.epoch:  # the anchor's epoch, new to this stream
            return self._accept(epoch, step, restart=True)
        if step in self._recent:
            return "duplicate"
        if self.last is not None and step < self.last:
            return "out_of_order"
        return self._accept(epoch, step, restart=False)

    def _accept(self, epoch: str, step: int, *, restart: bool) -> str | None:
        if restart:
            if self.epoch is not None:
                self._old_epochs.append(self.epoch)
            self._recent.clear()
        self.epoch, self.last = epoch, step
        self._recent.append(step)
        return None
