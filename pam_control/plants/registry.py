"""The simulated plants by name: the one list of plant names and the one factory.

Everything that builds a simulated rig from a name -- the ``pam-control`` commands, the
experiments, identification, the live server and the rig emulator -- goes through
:func:`make_plant`, and every list of choices of a simulated plant is :data:`PLANTS`.
"""

from __future__ import annotations

from typing import Any

from .arx import ArxPlant
from .base import Plant
from .twin import ITV2030_PARAMS, TwinPlant

__all__ = ["PLANTS", "make_plant"]

#: Names of the simulated plants, in the order the commands list them.
PLANTS: tuple[str, ...] = ("arx", "twin", "twin-itv")


def make_plant(name: str, load_kg: float = 0.0, seed: int | None = None, **kwargs: Any) -> Plant:
    """A simulated plant by name: ``arx`` (Table I), ``twin`` (the physics rig) or ``twin-itv``.

    ``twin-itv`` is the twin with the ITV2030 datasheet's valve response
    (:data:`pam_control.plants.twin.ITV2030_PARAMS`: 20 ms dead time, 25-58 ms pressure lag).

    Parameters
    ----------
    name : {"arx", "twin", "twin-itv"}
        Which plant (one of :data:`PLANTS`).
    load_kg : float
        Load present from the start (kg).
    seed : int or None
        Seed for noise (and mismatch, for ``arx`` with ``mismatch`` > 0).
    **kwargs
        Passed to the plant's constructor (e.g. ``noise_std_deg`` in deg).

    Returns
    -------
    Plant
        A new plant at rest (angle 0 deg, both muscles at P0).

    Raises
    ------
    ValueError
        For an unknown name (the message lists :data:`PLANTS`).

    Examples
    --------
    >>> make_plant("twin-itv", seed=0).name
    'twin-itv'
    """
    if name == "arx":
        return ArxPlant(load_kg=load_kg, seed=seed, **kwargs)
    if name == "twin":
        return TwinPlant(load_kg=load_kg, seed=seed, **kwargs)
    if name == "twin-itv":
        kwargs.setdefault("params", ITV2030_PARAMS)
        return TwinPlant(load_kg=load_kg, seed=seed, name="twin-itv", **kwargs)
    raise ValueError(f"plant must be one of {', '.join(PLANTS)} (got {name!r})")
