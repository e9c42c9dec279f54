"""The replay's progress on disk, so that a simulator that dies (kill -9, a crash) and is restarted resumes the
day where it was instead of starting a new one: what the world and its charge points would keep through a
restart of their controller.

Written atomically after every applied step: the replay (epoch, day), the powers applied so far (the world is
rebuilt by stepping the environment with them again: the physics is deterministic, so the EVs' energies come back
exactly), the finished days' metrics, and each emulated charge point's persistent state (its transaction, seqNo,
energy registers, per-transaction energy and the TransactionEvents it has not delivered yet). A snapshot of another
replay case is ignored.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .chargepoints import EmulatedSite


@dataclass
class Snapshot:
    """What a restarted simulator needs to go on with the same replay."""

    case: dict[str, Any]
    """The replay case it belongs to (feeder, chargers, seed, ...): another case starts afresh."""
    epoch: str
    day: int
    applied: list[list[float]]
    """Powers applied at every step of the current day [kW], per charger."""
    days: list[dict[str, Any]] = field(default_factory=list)
    """Metrics of the finished days (their powers and voltages: `save_days`)."""
    points: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per charger id: its charge point's persistent state."""
    missed_setpoints: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    """The tally's counts so far (the summary counts the whole day, across restarts)."""


def save(path: Path, snapshot: Snapshot) -> None:
    """Write atomically (a kill mid-write leaves the previous snapshot)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial")
    partial.write_text(json.dumps(snapshot.__dict__))
    os.replace(partial, path)


def load(path: Path, case: dict[str, Any]) -> Snapshot | None:
    """The snapshot of this replay case, or None (none, unreadable, or of another case)."""
    try:
        data = json.loads(path.read_text())
        snapshot = Snapshot(**data)
    except (OSError, ValueError, TypeError):
        return None
    return snapshot if snapshot.case == case else None


def days_path(path: Path) -> Path:
    return path.with_suffix(".days.npz")


def save_days(path: Path, applied: list[np.ndarray], vm_pu: list[np.ndarray]) -> None:
    """The finished days' powers and voltages (written once a day, beside the snapshot)."""
    partial = path.with_suffix(".days.partial.npz")
    np.savez(partial, applied=np.asarray(applied, dtype=float), vm_pu=np.asarray(vm_pu, dtype=float))
    os.replace(partial, days_path(path))


def load_days(path: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    try:
        with np.load(days_path(path)) as data:
            return list(data["applied"]), list(data["vm_pu"])
    except (OSError, ValueError, KeyError):
        return [], []


def points_state(site: EmulatedSite) -> dict[str, dict[str, Any]]:
    """Each emulated charge point's persistent state."""
    return {str(charger): point.saved() for charger, point in site.points.items()}


def restore_points(site: EmulatedSite, state: dict[str, dict[str, Any]]) -> None:
    """Give the charge points back their state before they connect (no BootNotification again: they booted)."""
    for charger, point in site.points.items():
        saved = state.get(str(charger))
        if saved is None:
            continue
        point.restore(saved)


def as_rows(values: list[np.ndarray]) -> list[list[float]]:
    return [np.asarray(v, dtype=float).tolist() for v in values]


__all__ = ["Snapshot", "as_rows", "load", "load_days", "points_state", "restore_points", "save", "save_days"]
