"""Dependencies as named types."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection

from service.sessions import SessionManager
from service.settings import Settings


def get_manager(request: HTTPConnection) -> SessionManager:
    manager: SessionManager = request.app.state.manager
    return manager


def get_settings(request: HTTPConnection) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


ManagerDep = Annotated[SessionManager, Depends(get_manager)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
