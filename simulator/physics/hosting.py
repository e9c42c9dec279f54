"""A site's hosting capacity, whence a DSO's capacity limits: from its own network and its forecast. Per
interval, the largest import (and export, for V2G) a site may draw at its connection that keeps every bus of the
feeder inside the voltage band under the forecast loads, found by bisection on the project's power flow, every
interval solved as one batch per bisection step.

The site's power is spread over its chargers' buses as the chargers are placed (`simulator.physics.fleet`).
Importing lowers every voltage of a radial feeder with constant-power loads and exporting raises it, so the band's
lower edge bounds the import and its upper edge the export. On a grid whose lines and transformers carry ratings
(a pandapower or SimBench grid, `simulator.physics.branches`) every branch must also stay within ``loading_pct`` of
its rating; the RL-ADN feeders carry none, so there the band alone binds. A site whose grid is already outside the
band or over a rating at zero (the network in trouble) gets an all-zero limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator.physics import branches, power_flow
from simulator.physics.feeders import Feeder

BAND_PU = (0.95, 1.05)


@dataclass(frozen=True)
class SiteLimits:
    """A site's limits per interval of a forecast."""

    import_kw: np.ndarray
    """[T] the largest site import per interval that keeps the band [kW]."""
    export_kw: np.ndarray
    """[T] the largest site export per interval that keeps the band [kW]."""


def band_kept(
    feeder: Feeder, load_kw: np.ndarray, load_kvar: np.ndarray, weights: np.ndarray, site_kw: np.ndarray,
    band: tuple[float, float] = BAND_PU, loading_pct: float = 100.0,
) -> np.ndarray:  # fmt: skip
    """[T] whether every bus stays in ``band`` (and, on a rated grid, every branch within ``loading_pct`` of its
    rating) with ``site_kw`` [T] (import positive) added at the site's buses."""
    p = load_kw + site_kw[:, None] * weights[None, :]
    result = power_flow.solve(feeder, p, load_kvar)
    vm = result.vm_pu.numpy()[:, 1:]  # the slack is held at its set point
    kept = (vm.min(axis=1) >= band[0]) & (vm.max(axis=1) <= band[1]) & result.converged.numpy()
    if feeder.rating_from_ka is not None:
        loading = branches.branch_flows(feeder, result.v_pu).loading_percent.numpy()
        kept &= loading.max(axis=1, initial=0.0) <= loading_pct
    return kept


def site_limits(
    feeder: Feeder,
    load_kw: np.ndarray,
    load_kvar: np.ndarray,
    site_buses: np.ndarray,
    *,
    max_kw: float,
    tol_kw: float = 0.5,
    band: tuple[float, float] = BAND_PU,
    loading_pct: float = 100.0,
) -> SiteLimits:
    """Per interval of the forecast (``load_kw``/``load_kvar`` [T, n_buses], load convention), the site's
    largest import and export in [0, ``max_kw``] within ``tol_kw`` that keep every bus in ``band`` and, on a rated
    grid, every branch within ``loading_pct`` of its rating."""
    weights = np.bincount(site_buses, minlength=feeder.n_buses).astype(float) / len(site_buses)
    steps = load_kw.shape[0]

    def largest(sign: float) -> np.ndarray:
        low, high = np.zeros(steps), np.full(steps, float(max_kw))
        ok_at_zero = band_kept(feeder, load_kw, load_kvar, weights, low, band, loading_pct)
        at_max = band_kept(feeder, load_kw, load_kvar, weights, sign * high, band, loading_pct)
        while (high - low).max() > tol_kw:
            middle = (low + high) / 2
            ok = band_kept(feeder, load_kw, load_kvar, weights, sign * middle, band, loading_pct)
            low, high = np.where(ok, middle, low), np.where(ok, high, middle)
        limit = np.where(at_max, max_kw, low)
        return np.where(ok_at_zero | at_max, limit, 0.0)

    return SiteLimits(import_kw=largest(1.0), export_kw=largest(-1.0))


__all__ = ["BAND_PU", "SiteLimits", "band_kept", "site_limits"]
