"""The simulated clock's pace: one 15-minute step per ``step_seconds`` of wall time (900 is real time), or, with
0, each step as soon as the previous one is done (accelerated replay); and how OCPP writes its timestamps."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime

REAL_TIME_STEP_SECONDS = 900.0


class StepClock:
    """Paces the simulated clock (see the module doc)."""

    def __init__(self, step_seconds: float) -> None:
        if step_seconds < 0:
            raise ValueError(f"step_seconds must be >= 0, got {step_seconds}")
        self.step_seconds = step_seconds
        self._next = time.monotonic()

    def wait_next(self, stop: threading.Event) -> bool:
        """Block until the next step is due; False when ``stop`` was set meanwhile. A late step starts at once
        and the pace continues from it (no burst of catch-up steps)."""
        if stop.wait(max(0.0, self._next - time.monotonic())):
            return False
        self._next = max(self._next + self.step_seconds, time.monotonic())
        return True


def ocpp_timestamp(moment: datetime) -> str:
    """An OCPP timestamp: UTC, milliseconds, ``Z`` (what the CSMS and the emulated charge points send)."""
    return moment.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def parse_ocpp_timestamp(text: str) -> datetime:
    """An OCPP timestamp as an aware datetime (``Z`` or an offset; one without either is taken as UTC)."""
    moment = datetime.fromisoformat(text.replace("Z", "+00:00"))
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)
