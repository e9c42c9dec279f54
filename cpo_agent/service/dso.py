"""A site's standing against the DSO's limits (``CPO_AGENT_DSO_INTERFACE=openadr3``): what was in force at each
decided step, how far the policy's setpoints had to be cut, the site's measured import against it, and how long a
new limit took from the DSO's publication to the setpoints the CSMS turns into profiles. What `/dso/limits`,
`/dso/compliance` and the ``v2g_dso_*`` metrics report; the system of record keeps the same per step (table
``dso_limits``)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np

from cpo_agent.algorithms.site_limit import SiteLimit

from .ven import InForce

__all__ = ["PROFILE_ROUNDING_KW", "DsoStanding", "LimitStep", "held_to", "tolerance_kw"]

PROFILE_ROUNDING_KW = 0.05e-3
"""The CSMS writes a profile's limit to 0.1 W (`cpo_agent.csms.smart_charging`): a charger may draw up to 0.05 W
above its setpoint, so a site of n chargers up to n times that above a limit its setpoints meet exactly."""


def tolerance_kw(n_chargers: int) -> float:
    """How far above a limit a site of ``n_chargers`` may measure without exceeding it (`PROFILE_ROUNDING_KW`)."""
    return n_chargers * PROFILE_ROUNDING_KW + 1e-6


def held_to(now_kw: float | None, before_kw: float | None) -> float | None:
    """The limit a step is held to: the one in force, or, when it changed during the step, the larger of it and
    the one the step started under (part of the step ran under each); None: no limit."""
    if now_kw is None or before_kw is None:
        return now_kw if before_kw is None else before_kw
    return max(now_kw, before_kw)


@dataclass
class LimitStep:
    """One decided step under a DSO limit."""

    epoch: str
    step: int
    time: datetime
    in_force: InForce
    policy_kw: float
    """The policy's setpoints' net import before the limit [kW]."""
    setpoints_kw: float
    """After it: what was sent [kW]."""
    published_ns: int
    reach_s: float | None
    """A new limit's first step: seconds from the DSO's publication (the VTN's modification time) to these
    setpoints; None on the steps after."""
    measured_kw: float | None = None
    """The site's net import the connection's meter read for the step (None until it is in)."""
    capped: bool = False
    """The limit cut the policy's setpoints."""
    limit_before: SiteLimit | None = None
    """The limit the step was first decided under, when the DSO's limit changed during the step (its setpoints
    were cut again, `Controller.limit_changed`): part of the step ran under it, so the step is held to the larger."""

    @property
    def binding(self) -> SiteLimit:
        """The limit the step's measured import is held to (see ``limit_before``)."""
        now, before = self.in_force.limit, self.limit_before
        if before is None:
            return now
        return SiteLimit(held_to(now.import_kw, before.import_kw), held_to(now.export_kw, before.export_kw))

    def row(self) -> dict[str, Any]:
        limit = self.binding
        margin = None if self.measured_kw is None or limit.import_kw is None else limit.import_kw - self.measured_kw
        return {
            "epoch": self.epoch, "step": self.step, "time": self.time.isoformat(), "source": self.in_force.source,
            "event_id": self.in_force.event_id, "import_limit_kw": self.in_force.limit.import_kw,
            "export_limit_kw": self.in_force.limit.export_kw, "policy_kw": round(self.policy_kw, 6),
            "import_limit_before_kw": None if self.limit_before is None else self.limit_before.import_kw,
            "setpoints_kw": round(self.setpoints_kw, 6), "measured_kw": self.measured_kw,
            "margin_kw": None if margin is None else round(margin, 6), "reach_s": self.reach_s,
        }  # fmt: skip


@dataclass
class DsoStanding:
    """One site's DSO limits as decided and measured; the controller holds its lock around every call."""

    n_chargers: int
    steps: deque[LimitStep] = field(default_factory=lambda: deque(maxlen=2000))
    in_force: InForce | None = None
    capped_steps: int = 0
    cut_kwh: float = 0.0
    exceeded_steps: int = 0
    safe_mode_steps: int = 0
    reach_s: list[float] = field(default_factory=list)
    _seen: set[tuple[str | None, datetime | None]] = field(default_factory=set)

    def decided(
        self, epoch: str, step: int, moment: datetime, in_force: InForce, policy_kw: np.ndarray,
        setpoints_kw: np.ndarray, *, published_ns: int, step_hours: float,
    ) -> LimitStep:  # fmt: skip
        version = (in_force.event_id, in_force.modified_at)
        reach = None
        if in_force.source == "event" and version not in self._seen and in_force.modified_at is not None:
            # A version of the DSO's limits in force for the first time: how long it took from its publication.
            reach = max(0.0, published_ns / 1e9 - in_force.modified_at.timestamp())
            self.reach_s.append(reach)
        self._seen.add(version)
        self.in_force = in_force
        before, after = float(policy_kw.sum()), float(setpoints_kw.sum())
        capped = not np.allclose(policy_kw, setpoints_kw, rtol=0.0, atol=1e-9)
        self.cut_kwh += float(np.abs(policy_kw - setpoints_kw).sum()) * step_hours
        decided = LimitStep(epoch, step, moment, in_force, before, after, published_ns, reach, capped=capped)
        last = self.steps[-1] if self.steps else None
        if last is not None and (last.epoch, last.step) == (epoch, step):  # cut again mid-step: one row per step
            decided.limit_before = last.limit_before or last.in_force.limit
            decided.measured_kw = last.measured_kw
            self._count(last, -1)  # the step is counted once, as it is now
            self.steps[-1] = decided
        else:
            self.steps.append(decided)
        self._count(decided, +1)
        return decided

    def _count(self, decided: LimitStep, sign: int) -> None:
        self.capped_steps += sign * int(decided.capped)
        self.safe_mode_steps += sign * int(decided.in_force.source != "event")

    def measured(self, epoch: str, step: int, import_kw: float) -> LimitStep | None:
        """The connection's meter for a decided step: counted as exceeded beyond the profiles' rounding."""
        for decided in reversed(self.steps):
            if (decided.epoch, decided.step) == (epoch, step):
                if decided.measured_kw is None:
                    decided.measured_kw = import_kw
                    limit = decided.binding
                    tolerance = tolerance_kw(self.n_chargers)
                    over_import = limit.import_kw is not None and import_kw > limit.import_kw + tolerance
                    over_export = limit.export_kw is not None and -import_kw > limit.export_kw + tolerance
                    self.exceeded_steps += int(over_import or over_export)
                return decided
        return None

    def summary(self) -> dict[str, Any]:
        reach = np.asarray(self.reach_s)
        limit = None if self.in_force is None else self.in_force.limit
        return {
            "import_limit_kw": None if limit is None else limit.import_kw,
            "export_limit_kw": None if limit is None else limit.export_kw,
            "source": None if self.in_force is None else self.in_force.source,
            "steps": len(self.steps), "capped_steps": self.capped_steps, "cut_kwh": round(self.cut_kwh, 3),
            "exceeded_steps": self.exceeded_steps, "safe_mode_steps": self.safe_mode_steps,
            "limit_changes": int(reach.size),
            "reach_s_p50": None if reach.size == 0 else round(float(np.percentile(reach, 50)), 3),
            "reach_s_max": None if reach.size == 0 else round(float(reach.max()), 3),
        }  # fmt: skip
