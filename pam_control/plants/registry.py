"""The simulated plants by name: the one list of plant names and the one factory.

Everything that builds a simulated rig from a name -- the ``pam-control`` commands,
the studies, identification, the live server and the rig emulator -- goes through
:func:`make_plant`, and every list of choices of a simulated plant is :data:`PLANTS`.
"""

from __future__ import annotations

from typing import Any

from .. import names
from .arx import ArxPlant
from .base import Plant
from .twin import DEFAULT_PARAMS, ITV2030_PARAMS, TwinPlant

__all__ = ["PLANTS", "PLANT_NOISE_DEG", "default_noise_deg", "make_plant"]

#: Names of the simulated plants, in the order the commands list them (written in
#: :mod:`pam_control.names`, which the command line reads without importing the plants).
PLANTS: tuple[str, ...] = names.PLANTS

#: Each simulated plant's potentiometer noise by default (deg, 1 sigma): the one default every
#: command and the server use (``--plant-noise-deg`` overrides it). The twin's is its parameter
#: set's (0.05 deg, a 12-bit potentiometer reading); the ARX plant, Table I with a rig's
#: disturbances, has the same, because Table III was measured on a rig with a real sensor: a run
#: without noise is an idealisation to ask for (``--plant-noise-deg 0``), not the default.
PLANT_NOISE_DEG: dict[str, float] = {
    "arx": DEFAULT_PARAMS.noise_std_deg,
    "twin": DEFAULT_PARAMS.noise_std_deg,
    "twin-itv": ITV2030_PARAMS.noise_std_deg,
}


def default_noise_deg(name: str) -> float:
    """The potentiometer noise (deg, 1 sigma) plant ``name`` has unless told otherwise.

    Raises
    ------
    ValueError
        For an unknown name (the message lists :data:`PLANTS`).

    Examples
    --------
    >>> default_noise_deg("arx")
    0.05
    """
    if name not in PLANT_NOISE_DEG:
        raise ValueError(f"plant must be one of {', '.join(PLANTS)} (got {name!r})")
    return PLANT_NOISE_DEG[name]


def make_plant(
    name: str,
    load_kg: float = 0.0,
    seed: int | None = None,
    noise_std_deg: float | None = None,
    **kwargs: Any,
) -> Plant:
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
    noise_std_deg : float or None
        Potentiometer noise (deg, 1 sigma); None: the plant's default, :data:`PLANT_NOISE_DEG`
        (for a twin given its own ``params``, those parameters' noise).
    **kwargs
        Passed to the plant's constructor (e.g. ``params`` for a twin, ``mismatch`` for arx).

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
        nz = PLANT_NOISE_DEG["arx"] if noise_std_deg is None else noise_std_deg
        return ArxPlant(load_kg=load_kg, seed=seed, noise_std_deg=nz, **kwargs)
    if name == "twin":
        return TwinPlant(load_kg=load_kg, seed=seed, noise_std_deg=noise_std_deg, **kwargs)
    if name == "twin-itv":
        kwargs.setdefault("params", ITV2030_PARAMS)
        return TwinPlant(
            load_kg=load_kg, seed=seed, name="twin-itv", noise_std_deg=noise_std_deg, **kwargs
        )
    raise ValueError(f"plant must be one of {', '.join(PLANTS)} (got {name!r})")
