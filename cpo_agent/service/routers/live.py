"""The site's live state: /setpoints/latest, /chargers, /chargers/{id}, /voltages/latest, /feed/latest."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from services.schemas import Setpoints

from ..auth import DSO, OPERATOR
from ..controller import Controller
from ..deps import SiteDep
from ..models import ChargerState, FeedLatest, VoltagesLatest

router = APIRouter()


@router.get(
    "/setpoints/latest", dependencies=[DSO], responses={404: {"description": "No setpoints decided yet, or not here."}}
)
def latest_setpoints(controller: SiteDep) -> Setpoints:
    latest = controller.live().latest
    if latest is None:
        raise HTTPException(status_code=404, detail="no setpoints decided yet: the first step has not arrived")
    return latest


def charger_states(controller: Controller) -> list[ChargerState]:
    live = controller.live()
    telemetry, latest = live.fleet, live.latest
    if telemetry is None:
        raise HTTPException(status_code=404, detail="no fleet telemetry received yet from the simulator")
    power = dict(zip(latest.charger_ids, latest.power_kw, strict=True)) if latest is not None else {}
    return [
        ChargerState(
            id=int(cid),
            bus=int(telemetry.charger_bus[k]),
            present=bool(telemetry.present[k]),
            energy_kwh=float(telemetry.energy_kwh[k]),
            steps_left=int(telemetry.steps_left[k]),
            last_setpoint_kw=power.get(int(cid)),
            mode=latest.mode if latest is not None else None,
            step=telemetry.step,
        )
        for k, cid in enumerate(telemetry.charger_ids.tolist())
    ]


@router.get(
    "/chargers",
    dependencies=[OPERATOR],
    responses={404: {"description": "No fleet telemetry yet."}},
)
def chargers(controller: SiteDep) -> list[ChargerState]:
    return charger_states(controller)


@router.get(
    "/chargers/{charger_id}",
    dependencies=[OPERATOR],
    responses={404: {"description": "Unknown charger, or no telemetry yet."}},
)
def charger(charger_id: int, controller: SiteDep) -> ChargerState:
    for state in charger_states(controller):
        if state.id == charger_id:
            return state
    raise HTTPException(
        status_code=404, detail=f"charger {charger_id} is not at this site (ids 0..{controller.n_chargers - 1})"
    )


@router.get(
    "/voltages/latest",
    dependencies=[DSO],
    responses={404: {"description": "No voltages measured yet."}},
)
def latest_voltages(controller: SiteDep) -> VoltagesLatest:
    voltages = controller.live().voltages
    if voltages is None:
        raise HTTPException(status_code=404, detail="no voltages measured yet: no step has been applied")
    return VoltagesLatest(
        step=voltages.step, time=voltages.time.isoformat(), vm_pu=voltages.vm_pu.tolist(),
        min_pu=float(voltages.vm_pu.min()), max_pu=float(voltages.vm_pu.max()), violation_pu=voltages.violation_pu,
        setpoints_source=voltages.setpoints_source,
    )  # fmt: skip


@router.get(
    "/feed/latest",
    dependencies=[DSO],
    responses={404: {"description": "No DSO feed yet."}},
)
def latest_feed(controller: SiteDep) -> FeedLatest:
    feed = controller.live().feed
    if feed is None:
        raise HTTPException(status_code=404, detail="no DSO feed received yet")
    return FeedLatest(
        step=feed.step, time=feed.time.isoformat(), price_charge_eur_mwh=feed.price_charge_eur_mwh,
        price_discharge_eur_mwh=feed.price_discharge_eur_mwh, load_kw=feed.load_kw.tolist(),
        load_kvar=feed.load_kvar.tolist(), pv_kw=feed.pv_kw.tolist(),
    )  # fmt: skip
