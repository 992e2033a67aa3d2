"""Dependencies as named types."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.sessions import SessionManager
from service.settings import Settings


def get_manager(request: Request) -> SessionManager:
    manager: SessionManager = request.app.state.manager
    return manager


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


ManagerDep = Annotated[SessionManager, Depends(get_manager)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
