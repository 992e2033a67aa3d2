"""The FastAPI application: settings, lifespan (the store opens here, never at import), routers, errors."""

from __future__ import annotations

import logging
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.errors import ServiceError
from service.api.manager import SessionManager
from service.api.routes import frames, health, models, sessions, stream, viewer
from service.api.settings import Settings
from service.api.store import MemoryStore, SessionStore, StoreUnavailableError

__all__ = ["create_app"]

log = logging.getLogger("dfvo.service")


def open_store(settings: Settings) -> SessionStore:
    if settings.redis_url or settings.redis_cluster_nodes:
        from service.api.store.redis_store import RedisStore

        store = RedisStore(settings.redis_url, cluster_nodes=settings.redis_cluster_nodes,
                           wait_replicas=settings.redis_wait_replicas,
                           wait_timeout_ms=settings.redis_wait_timeout_ms)  # fmt: skip
        log.info("session store: Redis at %s (frames acknowledged once %d replicas have them)", store.url,
                 settings.redis_wait_replicas)  # fmt: skip
        try:
            store.migrate()  # sessions of the layout before hash tags (a single server)
        except StoreUnavailableError as exc:
            log.warning("session store: not reachable at start-up (%s); requests answer 503 until it is", exc)
        return store
    log.warning("session store: in-process memory (DFVO_REDIS_URL unset): single process, nothing survives a restart")
    return MemoryStore()


def create_app(settings: Settings | None = None, store: SessionStore | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.settings = settings
        app.state.manager = SessionManager(store or open_store(settings), settings)
        yield
        app.state.manager.close()

    # /docs and /redoc from assets the service serves itself (FastAPI's own pages load them from a CDN)
    app = FastAPIOffline(title="dfvo", version="0.2.0", summary="DF-VO visual odometry as a service",
                         lifespan=lifespan)  # fmt: skip

    @app.exception_handler(ServiceError)
    async def service_error(_: Request, exc: ServiceError) -> JSONResponse:
        headers = {"Retry-After": str(exc.retry_after_s)} if exc.retry_after_s else None
        return JSONResponse({"error": exc.code, "detail": exc.message}, status_code=exc.status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        """Unknown routes and methods answer in the same shape as every other error; a 405's ``Allow``
        names the methods of every route of that path (Starlette names only the first route's)."""
        code = {400: "invalid_body", 404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = ", ".join(_allowed(app, request.url.path))
        return JSONResponse({"error": code, "detail": str(exc.detail)}, status_code=exc.status_code,
                            headers=headers)  # fmt: skip

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", [])), "msg": str(e.get("msg", ""))} for e in exc.errors()]
        return JSONResponse({"error": "invalid_parameters", "detail": errors}, status_code=422)

    app.add_middleware(ReplicaHeader, replica_id=settings.replica_id)
    app.include_router(sessions.router)
    app.include_router(frames.router)
    app.include_router(stream.router)
    app.include_router(models.router)
    app.include_router(health.router)
    app.include_router(viewer.router)
    return app



def _allowed(app: FastAPI, path: str) -> list[str]:
    """The methods the API document gives ``path`` (what a client reads an ``Allow`` against)."""
    for template, item in app.openapi()["paths"].items():
        if re.fullmatch(re.sub(r"\{[^}/]+\}", "[^/]+", template), path):
            return sorted(m.upper() for m in item)
    return []


class ReplicaHeader:
    """``X-Dfvo-Replica`` on every HTTP answer: which replica answered (behind a gateway). Plain ASGI, so it
    costs the frame path nothing measurable and leaves streamed answers streaming."""

    def __init__(self, app: ASGIApp, replica_id: str) -> None:
        self.app, self.header = app, (b"x-dfvo-replica", replica_id.encode())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def tagged(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), self.header]
            await send(message)

        await self.app(scope, receive, tagged)
