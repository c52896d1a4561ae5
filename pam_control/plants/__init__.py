"""Rigs behind one interface: the ARX model plant, the physics twin, the UDP link to hardware."""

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
