"""A decider's own last published steps on local disk, so that an agent killed between publishing a step's
setpoints and recording them, and restarted alone (no standby to witness them, `cpo_agent.service.witness`),
records that step when it decides again.

Right after the setpoints go out (`cpo_agent.service.main.decide_ready`) each site's decided step is written here:
one file per step (the setpoints, the fleet telemetry and the feed it was decided on, as the messages' own
encoding), written whole then renamed into place, the last `WITNESSED_STEPS` kept. No fsync: the files live in the
kernel's page cache, which a killed process does not take with it (a machine that loses power does; the records'
database is the durable copy). At start the agent reads them back into its sites' witnesses, and once it decides a
site they recover the steps the records lack, as a standby's do. A spool that cannot be written or read is said
in the log and counted (`v2g_spool_errors_total{site}`); deciding goes on.
"""

from __future__ import annotations

import logging
import os
import re
import struct
from pathlib import Path

from services import codec
from services.schemas import FeedStep, FleetTelemetry, Setpoints

from .journal import Decided
from .witness import WITNESSED_STEPS, Seen

log = logging.getLogger("cpo_agent")

MAGIC = b"v2g-spool 1\n"
"""A spool file's first bytes (a file without them is not one of ours: skipped)."""
_LENGTH = struct.Struct(">Q")
_NAME = re.compile(r"^(\d{12})\.step$")


def folder_name(text: str) -> str:
    """A lease holder's or a site's name as one safe path component (``host:8000`` → ``host_8000``)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text) or "_"


class Spool:
    """One site's spool in ``folder`` (owner-only)."""

    def __init__(self, folder: Path, *, keep: int = WITNESSED_STEPS) -> None:
        self.folder, self.keep = folder, keep
        self.errors = 0
        """Steps not written, and files not read back (each logged)."""
        self._failing = False
        self._next = 1 + max((int(m.group(1)) for m in self._files()), default=0)

    def _files(self) -> list[re.Match[str]]:
        try:
            names = os.listdir(self.folder)
        except FileNotFoundError:
            return []
        except OSError as error:  # not a folder, not readable: nothing to read back, and writing will say so
            log.warning("spool %s not readable (%s)", self.folder, error)
            return []
        return sorted((m for name in names if (m := _NAME.match(name))), key=lambda m: int(m.group(1)))

    def write(self, decided: Decided) -> None:
        """Keep one published step (one with fleet telemetry: only those can be recorded later); never raises."""
        if decided.fleet is None or decided.recut:
            return
        parts = [codec.encode(decided.setpoints), codec.encode(decided.fleet)]
        parts.append(b"" if decided.feed is None else codec.encode(decided.feed))
        payload = MAGIC + b"".join(_LENGTH.pack(len(part)) + part for part in parts)
        seq, self._next = self._next, self._next + 1
        try:
            self.folder.mkdir(mode=0o700, parents=True, exist_ok=True)
            temporary = self.folder / ".writing"
            with os.fdopen(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "wb") as file:
                file.write(payload)
            os.replace(temporary, self.folder / f"{seq:012d}.step")  # whole or not at all
            (self.folder / f"{seq - self.keep:012d}.step").unlink(missing_ok=True)
        except OSError as error:
            self.errors += 1
            if not self._failing:  # once per outage, not once per step
                log.error("spool %s not written (%s): a kill before the records lose the step", self.folder, error)
            self._failing = True
            return
        self._failing = False

    def load(self) -> list[Seen]:
        """The steps kept, oldest first; a file that cannot be read or decoded is skipped, counted and logged."""
        seen = []
        for match in self._files()[-self.keep :]:
            path = self.folder / match.group(0)
            try:
                seen.append(_decoded(path.read_bytes()))
            except (OSError, ValueError, codec.MessageError) as error:
                self.errors += 1
                log.warning("spool file %s skipped: %s", path, error)
        return seen


def _decoded(data: bytes) -> Seen:
    if not data.startswith(MAGIC):
        raise ValueError("not a spool file")
    parts, at = [], len(MAGIC)
    for _ in range(3):
        if at + _LENGTH.size > len(data):
            raise ValueError("cut short")
        (length,) = _LENGTH.unpack_from(data, at)
        at += _LENGTH.size
        if at + length > len(data):
            raise ValueError("cut short")
        parts.append(data[at : at + length])
        at += length
    setpoints = codec.decode(parts[0], Setpoints)
    fleet = codec.decode(parts[1], FleetTelemetry)
    feed = codec.decode(parts[2], FeedStep) if parts[2] else None
    return Seen(setpoints, fleet, feed)


__all__ = ["MAGIC", "Spool", "folder_name"]
