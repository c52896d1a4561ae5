"""The identification run: excite a plant open loop and fit, or fit a recorded trace.

(Called ``experiment`` before issue 20; "experiment" now means only the declarative runs of
:mod:`pam_control.scenario`.)
"""

from __future__ import annotations

import math

from ..plants.base import Plant
from ..simulate import Trace
from .estimators import ArxFit, fit_arx
from .excitation import design_excitation, run_excitation

__all__ = ["identify_plant", "identify_trace"]


def identify_trace(
    trace: Trace,
    na: int = 2,
    nb: int = 2,
    holdout_fraction: float = 0.25,
    method: str = "oe",
) -> ArxFit:
    """Fit a trace: its ``u`` column as input, ``theta`` as output, its ``Ts``.

    Rows with a non-finite ``u`` or ``theta`` are not allowed (the fit needs a contiguous record).
    Closed-loop data (a controller in the loop) bias both methods when the noise feeds back.
    """
    return fit_arx(
        trace["theta"],
        trace["u"],
        na,
        nb,
        trace.Ts,
        holdout_fraction=holdout_fraction,
        method=method,
    )


def identify_plant(
    plant: Plant,
    excitation: str = "prbs",
    duration_s: float = 60.0,
    amplitude_v: float = 0.3,
    seed: int | None = 0,
    na: int = 2,
    nb: int = 2,
    holdout_fraction: float = 0.25,
    method: str = "oe",
    settle_s: float = 1.0,
) -> tuple[ArxFit, Trace]:
    """Reset ``plant``, hold it ``settle_s`` at P0, excite it open loop and fit.

    Returns
    -------
    (ArxFit, Trace)
        The fit and the excitation run (without the settling ticks).
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be > 0 s (got {duration_s})")
    if not (math.isfinite(settle_s) and settle_s >= 0.0):
        raise ValueError(f"settle_s must be >= 0 s (got {settle_s})")
    plant.reset()
    for _ in range(round(settle_s / plant.Ts)):
        plant.read()
        plant.hold()
    n = round(duration_s / plant.Ts)
    u = design_excitation(excitation, n, amplitude_v, seed, plant.Ts)
    trace = run_excitation(plant, u)
    fit = identify_trace(trace, na, nb, holdout_fraction, method)
    fit.extra.update({"excitation": excitation, "amplitude_v": amplitude_v, "plant": plant.name})
    return fit, trace
