"""The agent's decision as functions of their inputs: which feed a step uses (and so its mode), the inputs of
eq. (14), and the setpoints of a step (the policy, the shield, or the safe fallback's flat charging).

Fallback when the feed is late or missing (the step never waits longer than ``feed_timeout_s`` for it):
  - ``stale_feed``: the last feed is at most ``max_feed_age_steps`` old; the policy acts on it with the fleet's
    current state and time (loads and prices change slowly over an hour);
  - ``safe_fallback``: no usable feed; every EV charges at the flat rate that reaches its departure target
    exactly (no V2G), the least grid impact that still keeps every user's target.
  - ``grid_safe``: the DSO's topology changed at runtime (a switching operation), so the policy's feeder is not
    the grid any more; the safe fallback's flat charging until the topology is the policy's again or a policy
    for the new one is loaded (restart with it).
Setpoints are always clipped to charger and battery limits by the same code as the environment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch

from cpo_agent.algorithms.departure_floor import Floor, raised_in_band
from cpo_agent.algorithms.policies import ForecastPolicy, Policy
from cpo_agent.algorithms.shield import VoltageShield
from cpo_agent.algorithms.site_limit import SiteLimit
from services.schemas import FeedForecast, FeedStep, FleetTelemetry, Mode
from simulator.physics.dynamics import ChargingPhysics, Exogenous, exogenous_values
from simulator.physics.feeders import Feeder
from simulator.physics.fleet import EVParameters
from simulator.physics.forecast import Forecast
from simulator.physics.layout import ObservationLayout

__all__ = [
    "Observed", "PhysicsCache", "act", "choose_feed", "exogenous", "forecast_of", "observe", "power_kw", "setpoints_kw",
]  # fmt: skip


def choose_feed(
    fleet: FleetTelemetry,
    feed: FeedStep | None,
    last_feed: FeedStep | None,
    *,
    max_feed_age_steps: int,
    topology_change: str | None,
) -> tuple[FeedStep | None, Mode]:
    """The feed a step decides on and the mode that says why (``feed``: the step's own, None when not in)."""
    if topology_change is not None:
        return None, "grid_safe"
    if feed is not None:
        return feed, "normal"
    usable = (
        last_feed is not None
        and last_feed.epoch == fleet.epoch
        and 0 <= fleet.step - last_feed.step <= max_feed_age_steps
    )
    return (last_feed, "stale_feed") if usable else (None, "safe_fallback")


def forecast_of(message: FeedForecast) -> Forecast:
    """The DSO feed's forecast message as the policies read it (bus arrays [horizon, n_buses])."""
    return Forecast(
        load_kw=message.rows("load_kw"),
        load_kvar=message.rows("load_kvar"),
        pv_kw=message.rows("pv_kw"),
        price_charge_eur_mwh=np.asarray(message.price_charge_eur_mwh),
        price_discharge_eur_mwh=np.asarray(message.price_discharge_eur_mwh),
    )


class PhysicsCache:
    """One `ChargingPhysics` per EV type and step length the telemetry announces (built once, then reused)."""

    def __init__(self, feeder: Feeder, charger_bus: np.ndarray) -> None:
        self.feeder, self.charger_bus = feeder, charger_bus
        self._physics: dict[tuple[EVParameters, int], ChargingPhysics] = {}

    def of(self, fleet: FleetTelemetry) -> ChargingPhysics:
        ev = EVParameters(**{field.name: getattr(fleet, field.name) for field in fields(EVParameters)})
        key = (ev, fleet.step_minutes)
        if key not in self._physics:
            self._physics[key] = ChargingPhysics(self.feeder, self.charger_bus, ev=ev, step_minutes=fleet.step_minutes)
        return self._physics[key]


@dataclass
class Observed:
    """A step's inputs to the policy (the first half of a decision): the fleet's energy, the inputs of eq. (14)
    and, when a feed is in, the observation (None: the safe fallback's flat charging, no policy)."""

    energy: torch.Tensor
    exo: Exogenous
    observation: torch.Tensor | None
    forecast: Forecast | None = None
    """The DSO's forecast for a `ForecastPolicy` (None: it plans on persistence)."""
    site_limits: list[SiteLimit | None] | None = None
    """The DSO's limits at the grid connection for this step and the ones after (OpenADR 3 beside the feed), for a
    policy that plans with them (the MPC's LP: a row per step)."""


def observe(
    fleet: FleetTelemetry, feed: FeedStep | None, *, physics: ChargingPhysics, forecast: FeedForecast | None = None,
    policy: Policy | None = None,
) -> Observed:  # fmt: skip
    """What the policy acts on at this step (batch of one); no observation without a feed. The forecast is cut to
    the steps ``policy`` reads (a `ForecastPolicy`'s horizon): a feed that publishes further changes neither the
    policy's input nor how far its shield looks ahead (the look-ahead was chosen on the steps the policy reads)."""
    energy = torch.as_tensor(fleet.energy_kwh, dtype=torch.float64)[None, :]
    exo = exogenous(fleet, feed, physics.feeder.n_buses)
    if feed is None:
        return Observed(energy, exo, None)
    steps = policy.forecast_horizon if isinstance(policy, ForecastPolicy) else None
    return Observed(energy, exo, physics.observe(energy, exo),
                    forecast_of(forecast).first(steps) if forecast is not None else None)  # fmt: skip


def act(policy: Policy, observed: Sequence[Observed]) -> list[torch.Tensor]:
    """The policy's actions for several observations of the same feeder and fleet size in one forward pass (a
    `ForecastPolicy` handed each row's forecast first)."""
    if isinstance(policy, ForecastPolicy):
        policy.take_forecasts([o.forecast for o in observed])
    take_site_limits = getattr(policy, "take_site_limits", None)
    if take_site_limits is not None:
        take_site_limits([o.site_limits for o in observed])
    batch = torch.cat([o.observation for o in observed if o.observation is not None])
    return list(policy.act(batch).split(1))


def power_kw(
    observed: Observed,
    action: torch.Tensor | None,
    *,
    physics: ChargingPhysics,
    shield: VoltageShield | None = None,
    site_limit: SiteLimit | None = None,
    floor_margin_steps: float | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The second half of a decision: the setpoints [kW] of the policy's action (clipped to the limits, then
    projected by the shield when one is given, looking ahead on the forecast the policy read) and the exact |V|
    [p.u.] the shield solved (else None); without an action, flat charging to each EV's departure target (no V2G).
    With the shield and ``floor_margin_steps``, the action is raised to the departure floor of that margin where
    those setpoints keep the step's band (`floored_in_band`)."""
    energy, exo = observed.energy, observed.exo
    if action is None:
        ev = physics.ev
        steps = exo.steps_left.clamp(min=1.0)
        share = ev.desired_energy_kwh / ev.capacity_kwh
        desired = share * (exo.capacity_kwh if exo.capacity_kwh is not None else ev.capacity_kwh)
        flat = (desired - energy).clamp(min=0.0) / (ev.efficiency * physics.dt_h * steps)
        power, _ = physics.apply_setpoints(energy, flat, exo)
        return power[0].numpy(), None
    power, _ = physics.apply_action(energy, action.clamp(-1.0, 1.0), exo)
    if shield is None:
        return power[0].numpy(), None
    if floor_margin_steps is not None and site_limit is None:
        held = floored_in_band(observed, action, physics, shield, floor_margin_steps)
        if held is not None:
            return held
    power = shield.project(energy, power, exo, site_limits=None if site_limit is None else [site_limit],
                           forecasts=[observed.forecast])  # fmt: skip
    assert shield.last_vm_pu is not None
    return power[0].numpy(), shield.last_vm_pu[0]


def floored_in_band(
    observed: Observed, action: torch.Tensor, physics: ChargingPhysics, shield: VoltageShield, margin_steps: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The setpoints of ``action`` raised to the departure floor (`cpo_agent.algorithms.departure_floor`) and their
    |V| [p.u.], where the floor binds and those setpoints keep every bus of the step in the band; None: the policy's
    own action goes to the shield. As `evaluate --departure-floor all --departure-floor-in-band` decides offline
    (the shield's own check of such setpoints is this power flow, and finds nothing to correct); not for a fleet of
    several battery sizes (the floor reads one) nor under a DSO's site limit (chosen without one)."""
    if observed.observation is None or observed.exo.capacity_kwh is not None:
        return None
    layout = ObservationLayout(physics.feeder.n_buses, observed.energy.shape[1])
    rule = Floor(layout, physics.ev, step_minutes=round(physics.dt_h * 60), margin_steps=margin_steps)
    least = rule.floor(observed.observation)
    if bool((least.to(action.dtype) <= action).all()):
        return None  # the floor does not bind: the policy's own setpoints, as before
    _, raised, inside, vm = raised_in_band(action, least, physics, observed.energy, observed.exo)
    if not bool(inside[0]):
        return None
    shield.checked(vm)
    return raised[0].numpy(), vm[0]


def setpoints_kw(
    fleet: FleetTelemetry,
    feed: FeedStep | None,
    *,
    physics: ChargingPhysics,
    policy: Policy,
    shield: VoltageShield | None = None,
    forecast: FeedForecast | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One site's whole decision (`observe`, `act`, `power_kw`): the step's setpoints [kW] and, with the shield,
    the exact |V| [p.u.] of them it solved (else None).

    Without a feed: flat charging to each EV's departure target (no V2G); with one: the policy's action on the
    observation of eq. (14) (a `ForecastPolicy` handed the step's forecast first, None when it did not come),
    clipped to the limits, then projected by the shield when one is given."""
    observed = observe(fleet, feed, physics=physics, forecast=forecast, policy=policy)
    action = act(policy, [observed])[0] if observed.observation is not None else None
    return power_kw(observed, action, physics=physics, shield=shield)


def exogenous(fleet: FleetTelemetry, feed: FeedStep | None, n_buses: int) -> Exogenous:
    """The inputs of eq. (14) for a batch of one, by the environment's own definition
    (`simulator.physics.dynamics.exogenous_values`); without a feed, no load and no price."""
    zeros = np.zeros((1, n_buses))
    per_ev = {}
    if fleet.ev_capacity_kwh is not None:  # a mixed fleet: each EV's battery and limits, as the environment's
        assert fleet.ev_max_charge_kw is not None and fleet.ev_max_discharge_kw is not None
        per_ev = {"capacity_kwh": fleet.ev_capacity_kwh[None, :], "max_charge_kw": fleet.ev_max_charge_kw[None, :],
                  "max_discharge_kw": fleet.ev_max_discharge_kw[None, :]}  # fmt: skip
    values = exogenous_values(
        hours=np.array([fleet.time.hour + fleet.time.minute / 60.0]),
        price_charge_eur_mwh=np.array([feed.price_charge_eur_mwh if feed else 0.0]),
        price_discharge_eur_mwh=np.array([feed.price_discharge_eur_mwh if feed else 0.0]),
        net_load_kw=(feed.load_kw - feed.pv_kw)[None, :] if feed else zeros,
        load_kvar=feed.load_kvar[None, :] if feed else zeros,
        present=fleet.present[None, :],
        steps_left=fleet.steps_left[None, :],
        arriving=np.zeros((1, fleet.present.size)),
        arrival_energy=np.zeros((1, fleet.present.size)),
        **per_ev,
    )
    return Exogenous(**{name: torch.as_tensor(value, dtype=torch.float64) for name, value in values.items()})
