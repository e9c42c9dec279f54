"""A DSO's capacity limit on a whole site (OpenADR 3 / Grid-Aware Charging: ``IMPORT_CAPACITY_LIMIT`` and
``EXPORT_CAPACITY_LIMIT`` at the grid connection) applied to per-charger setpoints.

The site's net import is the sum of its chargers' powers (positive charges, negative discharges). Over an import
limit, the charging powers are cut by one common amount (each to no less than zero, a discharging charger left as
it is): the least-squares change of the setpoints that meets the limit without discharging anyone's battery more
than the policy asked. Over an export limit, the discharging powers are cut the same way. This is the Euclidean
projection onto ``{sum(p) <= import}`` (or ``>= -export``) within those per-charger bounds; the common amount is
found by bisection, which is exact to the tolerance because the site's total is monotone in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SiteLimit", "cap_site_kw"]


@dataclass(frozen=True)
class SiteLimit:
    """The limits in force at a site's grid connection for one interval [kW]; None: no such limit."""

    import_kw: float | None
    export_kw: float | None = None

    def __post_init__(self) -> None:
        for name in ("import_kw", "export_kw"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")


def _shift(power_kw: np.ndarray, lower: np.ndarray, upper: np.ndarray, target_kw: float, sign: float) -> np.ndarray:
    """``clip(power - sign * t, lower, upper)`` with the smallest t >= 0 whose total is on the limit's side."""

    def total(t: float) -> float:
        return float(np.clip(power_kw - sign * t, lower, upper).sum())

    low, high = 0.0, float(np.abs(power_kw).max(initial=0.0)) + 1.0
    for _ in range(200):  # halves [low, high] to well below a watt of kW-scale powers
        middle = 0.5 * (low + high)
        if sign * (total(middle) - target_kw) > 0:
            low = middle
        else:
            high = middle
        if high - low < 1e-9:
            break
    return np.clip(power_kw - sign * high, lower, upper)


def cap_site_kw(power_kw: np.ndarray, limit: SiteLimit | None) -> np.ndarray:
    """The setpoints [kW] changed as little as possible so that the site's net import is within ``limit``
    (see the module doc); unchanged when they are within it already or no limit is given."""
    power = np.asarray(power_kw, dtype=float)
    if limit is None or power.size == 0:
        return power.copy()
    total = float(power.sum())
    if limit.import_kw is not None and total > limit.import_kw:
        # Only charging is cut, each charger to no less than 0 kW; discharging ones keep their setpoint.
        return _shift(power, np.minimum(power, 0.0), power, limit.import_kw, +1.0)
    if limit.export_kw is not None and -total > limit.export_kw:
        # Only discharging is cut, each to no more than 0 kW; charging ones keep theirs.
        return _shift(power, power, np.maximum(power, 0.0), -limit.export_kw, -1.0)
    return power.copy()
