"""Rigs behind one interface: the ARX model plant, the physics twin, the UDP link to hardware."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import attach

if TYPE_CHECKING:
    from .arx import LOAD_V_PER_KG, ArxPlant
    from .base import ABILITIES, LOAD_MAX_KG, LinkStats, Plant, PlantBase, check_load

__all__ = [
    "ABILITIES",
    "LOAD_MAX_KG",
    "LOAD_V_PER_KG",
    "ArxPlant",
    "LinkStats",
    "Plant",
    "PlantBase",
    "check_load",
]

#: Each re-exported name and its submodule: imported on first use (:mod:`pam_control.lazy`).
_HOME: dict[str, str] = {
    "LOAD_V_PER_KG": "arx",
    "ArxPlant": "arx",
    "ABILITIES": "base",
    "LOAD_MAX_KG": "base",
    "LinkStats": "base",
    "Plant": "base",
    "PlantBase": "base",
    "check_load": "base",
}

__getattr__, __dir__ = attach(__name__, _HOME, __all__)
