"""Dependencies as named types."""

from __future__ import annotations

import hashlib
from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection

from service.api.errors import Unauthorized
from service.api.manager import SessionManager
from service.api.settings import Settings


def get_manager(request: HTTPConnection) -> SessionManager:
    manager: SessionManager = request.app.state.manager
    return manager


def get_settings(request: HTTPConnection) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_owner(request: HTTPConnection) -> str | None:
    """The caller's identity: a digest of its bearer token (None when the service has no API keys).

    The token comes in the ``Authorization`` header, or (for a browser's ``EventSource`` and the viewer
    page, which cannot set headers) as the ``access_token`` query parameter of RFC 6750, §2.3; a URL can
    end up in logs and history, so the header is the way for everything else."""
    keys = get_settings(request).key_set()
    if not keys:
        return None
    header = request.headers.get("authorization", "")
    token = header[7:].strip() if header.lower().startswith("bearer ") else request.query_params.get("access_token", "")
    if token not in keys:
        raise Unauthorized("send a valid API key as 'Authorization: Bearer <key>' (or ?access_token=<key>)")
    return hashlib.sha256(token.encode()).hexdigest()[:16]


# FastAPI runs a plain-function dependency in its thread pool (a thread hop per dependency and
# request, ~0.3 ms each on two busy cores); these do no blocking work, so they run on the event loop
async def _manager(request: HTTPConnection) -> SessionManager:
    return get_manager(request)


async def _owner(request: HTTPConnection) -> str | None:
    return get_owner(request)


async def _settings(request: HTTPConnection) -> Settings:
    return get_settings(request)


ManagerDep = Annotated[SessionManager, Depends(_manager)]
OwnerDep = Annotated[str | None, Depends(_owner)]
SettingsDep = Annotated[Settings, Depends(_settings)]
