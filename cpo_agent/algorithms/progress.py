"""Progress for long commands: a tqdm bar on a terminal, and one quiet line per interval elsewhere (CI, logs),
so that a log shows how far a job got without a line per iteration."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator, Sized
from types import TracebackType
from typing import IO, Any, TypeVar

from tqdm import tqdm

__all__ = ["Progress", "progress"]

T = TypeVar("T")
QUIET_INTERVAL_S = 30.0
"""Seconds between progress lines when not attached to a terminal."""


class Progress:
    """Count work done towards ``total``: ``update(n, **status)``; ``close()`` (or ``with``) prints the end."""

    def __init__(
        self,
        total: float | None,
        *,
        desc: str,
        unit: str = "it",
        interval_s: float = QUIET_INTERVAL_S,
        stream: IO[str] | None = None,
        enabled: bool = True,
    ) -> None:
        self.total, self.desc, self.unit, self.interval_s = total, desc, unit, interval_s
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.done = 0.0
        self.started = self._last = time.monotonic()
        self.status: dict[str, Any] = {}
        self._bar = None
        if enabled and self.stream.isatty():
            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True)

    def update(self, n: float = 1, **status: Any) -> None:
        """Add ``n`` done; ``status`` is shown next to the count."""
        self.done += n
        self.status.update(status)
        if self._bar is not None:
            self._bar.update(n)
            if status:
                self._bar.set_postfix(self.status, refresh=False)
        elif self.enabled and time.monotonic() - self._last >= self.interval_s:
            self._line()

    def set(self, done: float, **status: Any) -> None:
        """Set the amount done (for budgets measured, not counted)."""
        self.update(done - self.done, **status)

    def _line(self, final: bool = False) -> None:
        self._last = time.monotonic()
        elapsed = self._last - self.started
        of = f"/{self.total:g}" if self.total else ""
        share = f" ({100 * self.done / self.total:.0f}%)" if self.total else ""
        extra = "".join(f", {key} {value}" for key, value in self.status.items())
        end = " done" if final else ""
        print(f"{self.desc}: {self.done:g}{of} {self.unit}{share} in {elapsed:.0f} s{extra}{end}", file=self.stream)

    def close(self) -> None:
        """Finish the bar, or print the closing line."""
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            self._line(final=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.close()


def progress(items: Iterable[T], *, total: int | None = None, desc: str, unit: str = "it") -> Iterator[T]:
    """Iterate ``items`` with a `Progress`."""
    if total is None and isinstance(items, Sized):
        total = len(items)
    with Progress(total, desc=desc, unit=unit) as bar:
        for item in items:
            yield item
            bar.update()
