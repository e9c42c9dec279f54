"""How the simulator's chargers take the agent's decision, chosen once at start (`link_for`): `DirectLink`, the
agent's setpoints over zenoh straight to the chargers; `OcppLink`, emulated OCPP charge points behind the CSMS
gateway, whose charging profiles are the powers applied."""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from services import codec
from services.charge_points import load_site
from services.keys import ChargersVia, Keys
from services.schemas import MeteredPower, Setpoints, Voltages
from services.zenoh_session import Received, ZenohSession

from . import snapshot
from .chargepoints import EmulatedSite, LoopThread
from .config import SimSettings
from .metrics import Tally
from .site_day import SiteDay

log = logging.getLogger("simulator")

__all__ = ["ChargerLink", "DirectLink", "OcppLink", "await_setpoints", "link_for"]


class ChargerLink(Protocol):
    """The chargers' side of a step: what the simulator publishes, how the decision arrives and which powers
    are applied."""

    peers: tuple[str, ...]
    """The services this link needs up before the first step (liveliness tokens)."""

    def open(self, session: ZenohSession, keys: Keys, *, max_bytes: int) -> None:
        """Subscribe and declare what the link receives and publishes (before the peers are awaited)."""

    def start(self, session: ZenohSession, world: SiteDay, keys: Keys, *, points: dict[str, Any] | None) -> None:
        """Warm the routes and connect the chargers for the replay (``points``: resumed charge points)."""

    def step(self, session: ZenohSession, world: SiteDay, keys: Keys, tally: Tally, stop: threading.Event) -> Voltages:
        """Publish the step's clock and fleet, take the decision, apply the powers; the measured voltages."""

    def points_state(self) -> dict[str, Any]:
        """What the snapshot keeps of the chargers (the charge points' transactions, registers, seqNo)."""

    def transactions(self) -> dict[str, dict[str, Any]] | None:
        """Every transaction the chargers ran with its applied energy; None where chargers have none (direct)."""

    def close(self) -> None:
        """Disconnect the chargers."""


def link_for(settings: SimSettings) -> ChargerLink:
    """The link ``settings.chargers_via`` names (the one place that reads it)."""
    if settings.chargers_via is ChargersVia.OCPP:
        return OcppLink(settings)
    return DirectLink(settings)


class DirectLink:
    """The agent's setpoints over zenoh, straight to the simulator's chargers; the simulator publishes the fleet."""

    peers: tuple[str, ...] = ("dso_feed", "cpo_agent")

    def __init__(self, settings: SimSettings) -> None:
        self.settings = settings

    def open(self, session: ZenohSession, keys: Keys, *, max_bytes: int) -> None:
        session.subscribe(keys.setpoints, max_bytes=max_bytes)
        session.declare(keys.fleet)

    def start(self, session: ZenohSession, world: SiteDay, keys: Keys, *, points: dict[str, Any] | None) -> None:
        session.warm(keys.fleet, size=len(codec.encode(world.telemetry())))

    def step(self, session: ZenohSession, world: SiteDay, keys: Keys, tally: Tally, stop: threading.Event) -> Voltages:
        session.publish(keys.clock, codec.encode(world.clock()))
        session.publish(keys.fleet, codec.encode(world.telemetry()))
        setpoints = await_setpoints(session, world, self.settings.setpoint_timeout_s, tally.rejected, stop)
        if setpoints is None:
            tally.missed_setpoints += 1
            log.warning("no valid setpoints for step %d: chargers idle at 0 kW", world.step)
        return world.apply(setpoints)

    def points_state(self) -> dict[str, Any]:
        return {}

    def transactions(self) -> dict[str, dict[str, Any]] | None:
        return None

    def close(self) -> None:
        pass


class OcppLink:
    """The emulated OCPP charge points of the site, on their own event loop, stepped with the world: they report
    to the CSMS (which publishes the fleet telemetry), and the powers applied are the charging profiles they
    received, plus the power external charge points reported, as load on their bus."""

    peers: tuple[str, ...] = ("dso_feed", "cpo_agent", "csms")

    def __init__(self, settings: SimSettings) -> None:
        if settings.charge_points is None or not settings.charge_points.is_file():
            raise FileNotFoundError(
                f"no charge point credentials at {settings.charge_points}: set SIM_CHARGE_POINTS to the site.json "
                "of python -m services.charge_points (the launcher writes <out>/charge_points/)"
            )
        self.settings = settings
        self.external = sorted(set(settings.external_charge_points))
        self.metered: dict[int, float] = {}
        self.site: EmulatedSite | None = None
        self.loop: LoopThread | None = None

    def open(self, session: ZenohSession, keys: Keys, *, max_bytes: int) -> None:
        session.subscribe(keys.setpoints, max_bytes=max_bytes)
        session.subscribe(keys.csms_metered, max_bytes=max_bytes)

    def start(self, session: ZenohSession, world: SiteDay, keys: Keys, *, points: dict[str, Any] | None) -> None:
        settings = self.settings
        assert settings.charge_points is not None  # checked when the link was made
        # The charge points trust the OCPP CA, which signs the CSMS's wss:// certificate (services.certs).
        ca_file = None if settings.insecure or settings.certs is None else settings.certs / "ocpp_ca.pem"
        self.site = EmulatedSite(
            load_site(settings.charge_points),
            url=settings.csms_url,
            ca_file=ca_file,
            ev=world.scenario.ev,
            step_minutes=world.scenario.step_minutes,
            charging_only=settings.ocpp201_chargers,
            rejects_profiles=settings.ocpp_reject_profiles,
            versions=settings.ocpp_versions,
        )
        for point in self.site.points.values():
            point.replay = world.epoch
        if points:  # resumed: the charge points keep their transactions, registers and seqNo (no reboot)
            snapshot.restore_points(self.site, points)
        self.loop = LoopThread()
        self.loop.run(self.site.connect_all(now=world.time.to_pydatetime()), timeout_s=120)
        gc.freeze()  # connected charge points live all day: keep full collections off them (as the CSMS does)

    def points_state(self) -> dict[str, Any]:
        return snapshot.points_state(self.site) if self.site is not None else {}

    def transactions(self) -> dict[str, dict[str, Any]] | None:
        """Every transaction the emulated stations ran: charge point, kWh charged and discharged as applied."""
        if self.site is None:
            return {}
        return {
            transaction: {
                "charge_point_id": point.credentials.charge_point_id,
                "energy_charged_kwh": charged,
                "energy_discharged_kwh": discharged,
            }
            for point in self.site.points.values()
            for transaction, (charged, discharged) in point.meter.energy_kwh_by_transaction.items()
        }

    def step(self, session: ZenohSession, world: SiteDay, keys: Keys, tally: Tally, stop: threading.Event) -> Voltages:
        """One step through OCPP: reports, clock, the agent's decision, profiles, then the power flow.

        The powers come from the charging profiles alone. The agent's setpoints only pace the day: waiting for
        them keeps the clock in step with the agent when no EV is plugged in and no profile would come (without
        it the clock ran ahead of the fleet telemetry and the agent rejected feed steps as implausible)."""
        assert self.site is not None and self.loop is not None, "start() connects the charge points first"
        telemetry = world.telemetry()
        last = world.applied[-1] if world.env.t > 0 else np.zeros(world.scenario.n_chargers)
        self.loop.run(self.site.report(telemetry, last), timeout_s=60)
        session.publish(keys.clock, codec.encode(world.clock()))
        start = world.time.to_pydatetime()
        timeout_s = self.settings.setpoint_timeout_s

        def take_metered(received: Received) -> bool:
            return self._take_metered(received, world, keys, tally.rejected)

        decided = await_setpoints(session, world, timeout_s, tally.rejected, stop, other=take_metered)
        profiles = self.loop.run(self.site.profiles(start, timeout_s=timeout_s), timeout_s=timeout_s + 30)
        power = np.zeros(world.scenario.n_chargers)
        for charger, kw in profiles.items():
            power[charger] = kw
        expected = int(telemetry.present.sum())
        if decided is None or (expected and not profiles):
            tally.missed_setpoints += 1
            what = "no decision of the agent" if decided is None else "no charging profile"
            log.warning("%s for step %d: chargers without a profile idle at 0 kW", what, world.step)
        while (received := session.next(timeout_s=0.0)) is not None:  # what came in while the profiles did
            if not take_metered(received):
                world.check_setpoints(received.payload, tally.rejected)  # late or repeated: counted, not used
        external = {c: self.metered.get(c, 0.0) for c in self.external}
        return world.apply_power(power, source="agent" if profiles else "idle_fallback", external_kw=external)

    def _take_metered(self, received: Received, world: SiteDay, keys: Keys, rejected: Counter[str]) -> bool:
        """Take in a sample of the CSMS's metered power (the external ports' load); False for the setpoints."""
        if received.key == keys.setpoints:
            return False
        try:
            message = codec.decode(received.payload, MeteredPower)
        except codec.MessageError as exc:
            rejected[exc.reason] += 1
            log.warning("rejected metered power: %s", exc)
            return True
        if message.site != world.site or message.epoch != world.epoch:
            rejected["wrong_epoch" if message.site == world.site else "wrong_site"] += 1
            return True
        self.metered.update(zip(message.charger_ids, message.power_kw, strict=True))
        return True

    def close(self) -> None:
        if self.loop is None or self.site is None:
            return
        try:
            self.loop.run(self.site.close(), timeout_s=30)
        finally:
            self.loop.close()


def await_setpoints(
    session: ZenohSession,
    world: SiteDay,
    timeout_s: float,
    rejected: Counter[str],
    stop: threading.Event,
    *,
    other: Callable[[Received], bool] | None = None,
) -> Setpoints | None:
    """The valid setpoints of the world's step, or None after ``timeout_s``; ``other`` takes the samples of any
    other subscribed key (it returns False for a setpoints sample)."""
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        received = session.next(timeout_s=min(0.2, deadline - time.monotonic()))
        if received is not None and (other is None or not other(received)):
            setpoints = world.check_setpoints(received.payload, rejected)
            if setpoints is not None:
                return setpoints
        if time.monotonic() >= deadline:
            return None
    return None
