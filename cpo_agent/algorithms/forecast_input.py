"""The DSO's forecast as an input of the actor: what the grid will do over the next four hours, in four windows.

The forecast MPC beats a policy of eq. (14)'s state because it knows the evening peak is coming; the DSO publishes
that forecast (`simulator.physics.forecast`, online ``dso/<feeder>/forecast``). A forecast-reading actor gets, after
the observation, per window of leads (1–3, 4–7, 8–11, 12–15 steps ahead) the forecast's mean net injection at every
non-slack bus minus the observation's current one (p.u. of the feeder's base, as the observation's p block), then
per window the mean charging price minus the current one (the observation's price units). As differences from now,
a missing forecast reads as persistence: all zeros, the same input as a flat forecast.

An actor can read further (`Reading`, kept in its checkpoint): more per-bus windows of two hours, or beyond its
per-bus windows the feeder's total and the price per two-hour window. Neither helped the taught brain on the
validation days (`docs/results.md`, "How far ahead the forecast reaches"); the shipped one reads the four windows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from simulator.physics.forecast import Forecast
from simulator.physics.layout import ObservationLayout

__all__ = [
    "DEFAULT_READING",
    "HORIZON",
    "WINDOWS",
    "Reading",
    "Windows",
    "feature_count",
    "forecast_features",
    "horizon_of",
    "total_windows_for",
    "windows_for",
]

Windows = tuple[tuple[int, int], ...]
WINDOWS: Windows = ((1, 4), (4, 8), (8, 12), (12, 16))
"""[first, last) forecast rows (leads in steps) of each window; row 0 is the current step. A checkpoint without
``forecast_windows`` reads these."""
HORIZON = 16
"""Steps of forecast the default windows read (what the DSO feed publishes by default)."""
LONG_WINDOW_STEPS = 8
"""Beyond four hours, a window per two hours: the forecast is coarser there and the plan needs only its shape."""


def windows_for(steps: int) -> Windows:
    """The windows of a forecast read ``steps`` ahead: the four of the first four hours, then two-hour ones
    (the last one ending at ``steps``)."""
    if steps < HORIZON:
        raise ValueError(f"an actor reads at least {HORIZON} steps of forecast, got {steps}")
    return WINDOWS + total_windows_for(HORIZON, steps)


def horizon_of(windows: Windows, totals: Windows = ()) -> int:
    """Steps of forecast the windows (and the windows of totals) read (rows 0 … horizon − 1)."""
    return max(windows[-1][1], totals[-1][1] if totals else 0)


def total_windows_for(first: int, steps: int) -> Windows:
    """Two-hour windows from ``first`` steps ahead to ``steps`` (none for ``steps`` <= ``first``), read as the
    feeder's total: a coming trough's size and time in two numbers per window, without a value per bus to overfit."""
    return tuple((start, min(start + LONG_WINDOW_STEPS, steps)) for start in range(first, steps, LONG_WINDOW_STEPS))


PRICE_SCALE = 10.0 / 1000.0
"""EUR/MWh to the observation's price units (EUR/kWh × 10, `ChargingPhysics.observe`)."""


def feature_count(layout: ObservationLayout, windows: Windows = WINDOWS, totals: Windows = ()) -> int:
    """Inputs appended after the observation: a value per window and non-slack bus, then a price per window; then
    per window of ``totals`` the feeder's total injection and the price."""
    return len(windows) * (layout.bus_block + 1) + 2 * len(totals)


def _window_means(rows: np.ndarray, windows: Windows) -> np.ndarray:
    """Mean of each window's rows [len(windows), ...]; a short forecast (the day's end, or a feed publishing
    fewer steps than the windows read) repeats its last row."""
    padded = np.concatenate([rows, np.repeat(rows[-1:], max(windows[-1][1] - len(rows), 0), axis=0)])
    return np.stack([padded[first:last].mean(axis=0) for first, last in windows])


def forecast_features(
    observation: torch.Tensor, forecasts: Sequence[Forecast | None], layout: ObservationLayout, s_base_kva: float,
    windows: Windows = WINDOWS, totals: Windows = (),
) -> torch.Tensor:  # fmt: skip
    """[batch, `feature_count`] for observations [batch, layout size] and each row's forecast (None: zeros)."""
    out = np.zeros((observation.shape[0], feature_count(layout, windows, totals)))
    now = observation.detach().to(torch.float64).numpy()
    for row, forecast in enumerate(forecasts):
        if forecast is None or row >= len(out):
            continue
        injection = -(forecast.load_kw - forecast.pv_kw)[:, 1:] / s_base_kva
        buses = _window_means(injection, windows) - now[row, layout.block("p")]
        price = _window_means(forecast.price_charge_eur_mwh * PRICE_SCALE, windows) - now[row, 2]
        parts = [buses.ravel(), price]
        if totals:
            total_now = now[row, layout.block("p")].sum()
            parts += [_window_means(injection.sum(axis=1), totals) - total_now,
                      _window_means(forecast.price_charge_eur_mwh * PRICE_SCALE, totals) - now[row, 2]]  # fmt: skip
        out[row] = np.concatenate(parts)
    return torch.as_tensor(out, dtype=observation.dtype)


@dataclass(frozen=True)
class Reading:
    """What of the DSO's forecast an actor reads: ``windows`` per bus (and the price), ``totals`` of the feeder's
    total (and the price). A checkpoint keeps it (`to_payload`); one without reads the default."""

    windows: Windows = WINDOWS
    totals: Windows = ()

    @classmethod
    def reaching(cls, steps: int = HORIZON, total_steps: int = 0) -> Reading:
        """Per-bus windows to ``steps`` ahead, totals from there to ``total_steps`` (`windows_for`)."""
        return cls(windows_for(steps), total_windows_for(steps, total_steps))

    @property
    def horizon(self) -> int:
        """Steps of forecast read (what to ask of the feed)."""
        return horizon_of(self.windows, self.totals)

    def count(self, layout: ObservationLayout) -> int:
        """`feature_count` of this reading."""
        return feature_count(layout, self.windows, self.totals)

    def features(
        self, observation: torch.Tensor, forecasts: Sequence[Forecast | None], layout: ObservationLayout,
        s_base_kva: float,
    ) -> torch.Tensor:  # fmt: skip
        """`forecast_features` of this reading."""
        return forecast_features(observation, forecasts, layout, s_base_kva, self.windows, self.totals)

    def to_payload(self) -> dict[str, list[list[int]]]:
        """The checkpoint's keys."""
        return {"forecast_windows": [list(w) for w in self.windows],
                "forecast_total_windows": [list(w) for w in self.totals]}  # fmt: skip

    @classmethod
    def of_payload(cls, payload: dict[str, Any]) -> Reading:
        """A checkpoint's reading (the default where it names none)."""

        def windows(key: str, default: Windows) -> Windows:
            return tuple((int(a), int(b)) for a, b in payload.get(key, default))

        return cls(windows("forecast_windows", WINDOWS), windows("forecast_total_windows", ()))


DEFAULT_READING = Reading()
"""The four windows of four hours per bus: what the shipped actor reads."""
