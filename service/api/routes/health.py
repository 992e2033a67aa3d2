"""Liveness and readiness."""

from __future__ import annotations

import contextlib
from typing import Any

from anyio import to_thread
from fastapi import APIRouter, Response
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.api.deps import ManagerDep
from service.api.errors import StoreUnavailable

router = APIRouter(tags=["health"])


@router.get("/healthz", operation_id="healthz")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/metrics", operation_id="metrics", response_class=PlainTextResponse)
async def metrics(manager: ManagerDep) -> PlainTextResponse:
    """Prometheus text format."""
    with contextlib.suppress(StoreUnavailable):  # the other metrics stay readable while the store is down
        manager.metrics.sessions.set(await to_thread.run_sync(manager.count))
    return PlainTextResponse(generate_latest(manager.metrics.registry), media_type=CONTENT_TYPE_LATEST)


def describe_precision(precision: str) -> str:
    """Which path and engine the networks run on here, e.g. ``fast → int8 on openvino (…why…)``."""
    from models.contract import ContractError
    from models.runtime import resolve_precision, runs_on

    try:
        resolved, why = resolve_precision(precision)
    except ContractError as exc:
        return f"{precision}: {exc}"
    return f"{precision} → {resolved} on {runs_on(resolved).value} ({why})"


_NOT_READY: dict[int | str, dict[str, Any]] = {503: {"description": "the store or the models are not ready"}}


@router.get("/readyz", operation_id="readyz", responses=_NOT_READY)
async def readyz(manager: ManagerDep, response: Response) -> dict[str, str]:
    store_ok = await to_thread.run_sync(manager.ping)
    models_ok, models = manager.models_ready()
    ok = store_ok and models_ok
    if not ok:
        response.status_code = 503
        response.headers["Retry-After"] = str(StoreUnavailable.retry_after_s)
    return {"status": "ready" if ok else "unavailable", "store": manager.store.backend if store_ok else "down",
            "models": models, "inference": describe_precision(manager.settings.precision)}  # fmt: skip
