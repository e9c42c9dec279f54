"""The status API: /health, /status, /setpoints/latest (OpenAPI docs at /docs)."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, FastAPI, HTTPException

from services.schemas import Setpoints

from .controller import Controller


def build_app(controller: Controller, policy_info: dict[str, Any]) -> FastAPI:
    app = FastAPI(title="CPO agent", description="PI-TD3 setpoints for a V2G charging site", version="1")
    router = APIRouter()

    @router.get("/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    @router.get("/status")
    def status() -> dict[str, Any]:
        return {"site": controller.keys.site, "feeder": controller.feeder.name, "policy": policy_info,
                **controller.status(time.monotonic())}  # fmt: skip

    @router.get("/setpoints/latest")
    def latest_setpoints() -> Setpoints:
        with controller.lock:
            latest = controller.latest
        if latest is None:
            raise HTTPException(status_code=404, detail="no setpoints decided yet")
        return latest

    app.include_router(router)
    return app
