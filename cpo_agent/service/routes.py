"""The status API, read-only: /health, /status, /setpoints/latest (OpenAPI docs at /docs)."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, FastAPI, HTTPException

from services.schemas import Setpoints

from .controller import Controller
from .models import Health, PolicyInfo, Status


def build_app(controller: Controller, policy_info: dict[str, Any]) -> FastAPI:
    """The agent's HTTP app over its controller."""
    app = FastAPI(title="CPO agent", description="PI-TD3 setpoints for a V2G charging site", version="1")
    router = APIRouter()
    policy = PolicyInfo(**policy_info)

    @router.get("/health")
    def health() -> Health:
        return Health(status="ok")

    @router.get("/status")
    def status() -> Status:
        return Status(
            site=controller.keys.site,
            feeder=controller.feeder.name,
            policy=policy,
            **controller.status(time.monotonic()),
        )

    @router.get("/setpoints/latest", responses={404: {"description": "No setpoints decided yet."}})
    def latest_setpoints() -> Setpoints:
        with controller.lock:
            latest = controller.latest
        if latest is None:
            raise HTTPException(status_code=404, detail="no setpoints decided yet: the first step has not arrived")
        return latest

    app.include_router(router)
    return app
