"""One day of the physical world behind the messages: the environment's own step, fed by setpoints in kW."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import asdict

import numpy as np
import pandas as pd
import torch

from services import codec
from services.fencing import DeciderFence
from services.schemas import Clock, FleetTelemetry, Setpoints, SetpointsSource, SiteEvs, Voltages
from simulator.physics.env import ChargingEnv
from simulator.physics.scenario import Scenario

log = logging.getLogger("simulator")


def first_row(values: torch.Tensor | None) -> np.ndarray | None:
    """The single scenario's row of a per-EV field, or None."""
    return None if values is None else values[0].numpy()


class SiteDay:
    """A batch-of-one `ChargingEnv` on one scenario, its clock offset, and the setpoints' bookkeeping."""

    def __init__(self, env: ChargingEnv, scenario: Scenario, *, site: str, first_step: int, epoch: str) -> None:
        self.env, self.scenario, self.site, self.first_step, self.epoch = env, scenario, site, first_step, epoch
        self.fence = DeciderFence()
        """One decider per site: setpoints of an agent whose lease was taken over are refused (stale_decider)."""
        env.reset([scenario])
        self.charger_ids = np.arange(scenario.n_chargers)
        self.applied: list[np.ndarray] = []
        self.vm_pu: list[np.ndarray] = []

    @property
    def step(self) -> int:
        return self.first_step + self.env.t

    @property
    def done(self) -> bool:
        return self.env.t >= self.env.n_steps

    @property
    def time(self) -> pd.Timestamp:
        return pd.Timestamp(self.scenario.timestamps[self.env.t])

    def clock(self) -> Clock:
        return Clock(
            epoch=self.epoch,
            step=self.step,
            time=self.time.to_pydatetime(),
            site=self.site,
            n_steps=self.env.n_steps,
            step_minutes=self.scenario.step_minutes,
            ev=SiteEvs(**asdict(self.scenario.ev)),
        )

    def telemetry(self) -> FleetTelemetry:
        exo, series, t = self.env.exo_now, self.env.exogenous, self.env.t
        assert series is not None
        present = exo.present[0].numpy().astype(bool)
        arriving = exo.arriving[0].numpy().astype(bool)
        before = series.present[0, t - 1].numpy().astype(bool) if t > 0 else np.zeros_like(present)
        departed = before & ~(present & ~arriving)  # gone, or replaced by a new arrival at the same port
        return FleetTelemetry(
            epoch=self.epoch,
            step=self.step,
            time=self.time.to_pydatetime(),
            site=self.site,
            charger_ids=self.charger_ids,
            charger_bus=self.scenario.charger_bus,
            present=present.astype(np.int64),
            energy_kwh=self.env.energy[0].numpy(),
            steps_left=exo.steps_left[0].numpy().astype(np.int64),
            arrivals=self.charger_ids[arriving].tolist(),
            departures=self.charger_ids[departed].tolist(),
            step_minutes=self.scenario.step_minutes,
            **asdict(self.scenario.ev),
            # A mixed fleet's per-charger battery and limits (None for the homogeneous one).
            ev_capacity_kwh=first_row(exo.capacity_kwh),
            ev_max_charge_kw=first_row(exo.max_charge_kw),
            ev_max_discharge_kw=first_row(exo.max_discharge_kw),
        )

    def check_setpoints(self, payload: bytes, rejected: Counter[str]) -> Setpoints | None:
        """The setpoints for the current step, or None (counted and logged) for anything else."""
        try:
            message = codec.decode(payload, Setpoints)
        except codec.MessageError as exc:
            rejected[exc.reason] += 1
            log.warning("rejected setpoints: %s", exc)
            return None
        # What the message is about (site, chargers) before when it is for: a message naming chargers that are
        # not this site's is unknown_charger whatever step it names, however late it is read.
        problem = None
        if message.site != self.site:
            problem = "wrong_site", f"site {message.site!r}"
        elif sorted(message.charger_ids) != self.charger_ids.tolist():
            unknown = sorted(set(message.charger_ids) - set(self.charger_ids.tolist()))
            missing = len(set(self.charger_ids.tolist()) - set(message.charger_ids))
            problem = "unknown_charger", f"unknown charger ids {unknown[:5]}, {missing} chargers missing"
        elif not self.fence.admits(message.decider):
            problem = "stale_decider", f"lease epoch {message.decider}; epoch {self.fence.highest} decides"
        elif message.epoch != self.epoch:
            problem = "wrong_epoch", f"setpoints of replay {message.epoch!r}, this replay is {self.epoch!r}"
        elif message.step != self.step:
            reason = "out_of_order" if message.step > self.step else "stale_step"
            problem = reason, f"step {message.step} while the world is at step {self.step}"
        if problem is not None:
            rejected[problem[0]] += 1
            log.warning("rejected setpoints: %s", problem[1])
            return None
        return message

    def apply(self, setpoints: Setpoints | None) -> Voltages:
        """Step the world with the setpoints (chargers idle at 0 kW without any), clipped to every limit."""
        power = np.zeros(self.scenario.n_chargers)
        if setpoints is not None:
            power[np.asarray(setpoints.charger_ids)] = setpoints.power_kw
        return self.apply_power(power, source="agent" if setpoints is not None else "idle_fallback")

    def apply_power(
        self,
        power_kw: np.ndarray,
        *,
        source: SetpointsSource,
        external_kw: Mapping[int, float] | None = None,
    ) -> Voltages:
        """Step the world with a power command per charger [kW], clipped to every limit. ``external_kw``: the power
        real charge points reported at their ports (no scenario EV there), taken as load on their bus."""
        step = self.step
        external = dict(external_kw or {})
        if external:
            assert self.env.exogenous is not None
            for charger, kw in external.items():
                self.env.exogenous.net_load_kw[0, self.env.t, int(self.scenario.charger_bus[charger])] += kw
        result = self.env.step_setpoints(torch.as_tensor(power_kw[None, :]))
        applied = result.info["power_kw"][0].numpy().copy()
        for charger, kw in external.items():
            applied[charger] = kw
        self.applied.append(applied)
        self.vm_pu.append(result.info["vm_pu"][0].numpy().copy())
        return Voltages(
            epoch=self.epoch,
            step=step,
            time=pd.Timestamp(self.scenario.timestamps[self.env.t - 1]).to_pydatetime(),
            site=self.site,
            vm_pu=result.info["vm_pu"][0].numpy(),
            violation_pu=float(result.info["violation_pu"][0]),
            setpoints_source=source,
            import_kw=float(applied.sum()),
        )


def without_ports(scenario: Scenario, chargers: Iterable[int]) -> Scenario:
    """The scenario with no EV sessions at ``chargers`` (ports left to external charge points)."""
    drop = np.isin(scenario.session_charger, list(chargers))
    return scenario.with_sessions([s for s, gone in zip(scenario.sessions(), drop, strict=True) if not gone])
