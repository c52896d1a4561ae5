"""Dependency aliases shared by the routers (``Annotated`` types for FastAPI's injection)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from server.loop.hub import Hub
from server.port.port import LoopPort
from server.settings import Settings

__all__ = ["HubDep", "PortDep", "SettingsDep"]


def get_port(request: Request) -> LoopPort:
    """The app's loop port (created by the lifespan): the loop here or in its own process."""
    port: LoopPort = request.app.state.service
    return port


def get_hub(request: Request) -> Hub:
    """The app's WebSocket hub."""
    hub: Hub = request.app.state.hub
    return hub


def get_settings(request: Request) -> Settings:
    """The app's settings."""
    settings: Settings = request.app.state.settings
    return settings


PortDep = Annotated[LoopPort, Depends(get_port)]
HubDep = Annotated[Hub, Depends(get_hub)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
