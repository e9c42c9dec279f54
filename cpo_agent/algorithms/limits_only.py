"""What a CPO can do when the DSO keeps its network to itself and sends limits (OpenADR 3 / Grid-Aware Charging):
every connected EV charges at the flat rate that reaches its departure target exactly (no V2G: without the network
the CPO cannot tell where discharging helps), cut to the site's import limit at its grid connection
(`cpo_agent.algorithms.site_limit`). The online agent decides so with ``CPO_AGENT_DSO_INTERFACE=openadr3``
(mode ``dso_limits``); this policy is the same decision offline, so that the evaluation can price the DSO's secrecy
against the full-information policies on the same days.

The limits are the DSO's: at each step, the largest site import that keeps every bus in the band under the DSO's
own forecast of that step (`simulator.physics.hosting.site_limits`, the DSO's power flow; the forecast's row 0, the
present as the DSO's network state knows it), as a DSO that republishes its limits whenever its forecast changes
would send them. The policy sees the limit only, never the network's loads.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from simulator.physics.feeders import Feeder
from simulator.physics.fleet import EVParameters
from simulator.physics.forecast import DEFAULT_FORECAST_ERROR, Forecast
from simulator.physics.hosting import site_limits
from simulator.physics.layout import ObservationLayout

from .site_limit import SiteLimit, cap_site_kw

__all__ = ["LimitsOnlyPolicy", "flat_to_target_kw"]

STEP_HOURS = 0.25


def flat_to_target_kw(
    soc: np.ndarray, steps_left: np.ndarray, ev: EVParameters, *, step_hours: float = STEP_HOURS
) -> np.ndarray:
    """[B, N] the charging power [kW] that brings each connected EV to its target exactly by its departure."""
    energy = soc * ev.capacity_kwh
    present = steps_left > 0
    needed = np.clip(ev.desired_energy_kwh - energy, 0.0, None)
    flat = needed / (ev.efficiency * step_hours * np.maximum(steps_left, 1.0))
    return np.where(present, np.minimum(flat, ev.max_charge_kw), 0.0)


class LimitsOnlyPolicy:
    """See the module doc (a `ForecastPolicy`: the evaluation hands it the DSO's forecast, from which the DSO's
    limits are computed; the policy acts on the limit and on its own EVs alone)."""

    name = "limits_only"
    forecast_horizon = 1
    forecast_error = DEFAULT_FORECAST_ERROR

    def __init__(self, feeder: Feeder, n_chargers: int, ev: EVParameters | None = None) -> None:
        self.feeder, self.n_chargers, self.ev = feeder, n_chargers, ev or EVParameters()
        self.layout = ObservationLayout(feeder.n_buses, n_chargers)
        self._forecasts: list[Forecast | None] = []
        self.limits_kw: list[float] = []
        """Every import limit the DSO sent, in order (what the evaluation's note reports)."""

    def take_forecasts(self, forecasts: Sequence[Forecast | None]) -> None:
        """The DSO's forecast made at the coming step, per row (its limits are computed from it in `act`)."""
        self._forecasts = list(forecasts)

    def dso_limits(self, site_buses: np.ndarray) -> list[SiteLimit | None]:
        """The DSO's import limit per row of the batch (None where no forecast came: no limit known)."""
        known = [k for k, f in enumerate(self._forecasts) if f is not None]
        limits: list[SiteLimit | None] = [None] * len(self._forecasts)
        if not known:
            return limits
        rows = [self._forecasts[k] for k in known]
        load_kw = np.stack([f.load_kw[0] - f.pv_kw[0] for f in rows if f is not None])
        load_kvar = np.stack([f.load_kvar[0] for f in rows if f is not None])
        found = site_limits(self.feeder, load_kw, load_kvar, site_buses,
                            max_kw=self.n_chargers * self.ev.max_charge_kw)  # fmt: skip
        for k, import_kw in zip(known, found.import_kw, strict=True):
            limits[k] = SiteLimit(float(import_kw))
            self.limits_kw.append(float(import_kw))
        return limits

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Flat charging to each target, cut to the DSO's limit of the row's step."""
        obs = observation.detach().cpu().numpy().astype(float)
        soc = obs[:, self.layout.block("soc")]
        steps_left = np.rint(obs[:, self.layout.block("steps_left")] * 96.0)
        buses = np.rint(obs[0, self.layout.block("bus")] * self.feeder.n_buses).astype(int)
        power = flat_to_target_kw(soc, steps_left, self.ev)
        limits = self.dso_limits(buses) if self._forecasts else [None] * len(obs)
        capped = np.stack([cap_site_kw(power[k], limits[k]) for k in range(len(obs))])
        return torch.as_tensor(capped / self.ev.max_charge_kw, dtype=observation.dtype).clamp(0.0, 1.0)
