"""The robustness study: one controller, design model unchanged, on twins with noise, dead time,
gain and load.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..controllers import (
    ConfigBase,
)
from ..plants.base import Plant
from .table3 import run_table3

__all__ = [
    "ROBUST_CELLS",
    "ROBUST_VARIANTS",
    "robustness_study",
]


#: The cells of a robustness study: Table III's pure-sine rows and the fastest mixed sine.
ROBUST_CELLS: tuple[tuple[str, float], ...] = (
    ("pure_sine", 0.1),
    ("pure_sine", 0.5),
    ("pure_sine", 0.8),
    ("mixed_sine", 0.4),
)

#: One factor at a time from the twin, then corners: ``(label, twin changes, input gain, kg)``.
ROBUST_VARIANTS: tuple[tuple[str, dict[str, Any], float, float], ...] = (
    ("twin as designed", {}, 1.0, 0.0),
    ("noise 0.005 deg", {"noise_std_deg": 0.005}, 1.0, 0.0),
    ("noise 0.02 deg", {"noise_std_deg": 0.02}, 1.0, 0.0),
    ("noise 0.1 deg", {"noise_std_deg": 0.1}, 1.0, 0.0),
    ("dead time 5 ms", {"dead_time_s": 0.005}, 1.0, 0.0),
    ("dead time 10 ms", {"dead_time_s": 0.010}, 1.0, 0.0),
    ("dead time 20 ms", {"dead_time_s": 0.020}, 1.0, 0.0),
    ("dead time 25 ms", {"dead_time_s": 0.025}, 1.0, 0.0),
    ("input gain -30 %", {}, 0.7, 0.0),
    ("input gain +30 %", {}, 1.3, 0.0),
    ("load 5 kg", {}, 1.0, 5.0),
    ("load 10 kg", {}, 1.0, 10.0),
    ("25 ms, +30 %, 10 kg, 0.1 deg", {"dead_time_s": 0.025, "noise_std_deg": 0.1}, 1.3, 10.0),
    ("25 ms, -30 %, 10 kg, 0.1 deg", {"dead_time_s": 0.025, "noise_std_deg": 0.1}, 0.7, 10.0),
    ("0 ms, +30 %, 0 kg, 0.1 deg", {"noise_std_deg": 0.1}, 1.3, 0.0),
)


def robustness_study(
    controller: ConfigBase,
    variants: Sequence[tuple[str, dict[str, Any], float, float]] = ROBUST_VARIANTS,
    cells: Sequence[tuple[str, float]] = ROBUST_CELLS,
    duration_s: float | None = None,
    seed: int | None = 0,
    noise_std_deg: float | None = None,
) -> list[dict[str, Any]]:
    """One controller, its design model unchanged, on twins it was not designed on.

    Each variant changes the twin's parameters (noise, valve dead time), its actuator gain
    (:class:`~pam_control.plants.wrappers.InputGain`) and the load; each runs ``cells`` (20 deg
    references, Table III's protocol). The design model stays Table I. ``noise_std_deg`` (deg)
    replaces the twin's potentiometer noise in every variant that does not set its own (None:
    the twin's default, :data:`~pam_control.plants.registry.PLANT_NOISE_DEG`); each record's
    ``plant_noise_deg`` is the noise it ran with.

    Returns
    -------
    list of dict
        Per variant: ``variant, plant_noise_deg, worst_rmse_deg, worst_ratio`` (RMSE over the
        paper's ASMC value for the cell, worst cell), ``max_saturated_fraction,
        max_chattering_v, mean_flips_per_s, diverged`` and per-cell ``rmse_deg`` as ``cells``.
    """
    from ..plants.twin import DEFAULT_PARAMS, TwinPlant
    from ..plants.wrappers import InputGain

    out: list[dict[str, Any]] = []
    for label, changes, gain, load in variants:
        nz = {} if noise_std_deg is None else {"noise_std_deg": float(noise_std_deg)}
        params = dataclasses.replace(DEFAULT_PARAMS, **{**nz, **changes})

        def factory(
            _load: float, params: Any = params, gain: float = gain, load: float = load
        ) -> Plant:
            p: Plant = TwinPlant(load_kg=load, seed=seed, params=params)
            return InputGain(p, gain) if gain != 1.0 else p

        recs = [
            r
            for r in run_table3(
                plant_factory=factory,
                controller=controller,
                cells=cells,
                duration_s=duration_s,
                seed=seed,
            )
            if r["load_kg"] == 0.0  # the factory sets the variant's load itself
        ]
        ratios = [
            r["rmse_deg"] / r["paper_rmse_deg"] if not r["diverged"] else math.inf for r in recs
        ]
        out.append(
            {
                "variant": label,
                "load_kg": load,
                "input_gain": gain,
                **changes,
                "plant_noise_deg": params.noise_std_deg,
                "worst_rmse_deg": max(r["rmse_deg"] for r in recs),
                "worst_ratio": max(ratios),
                "max_saturated_fraction": max(r["saturated_fraction"] for r in recs),
                "max_chattering_v": max(r["chattering_v"] for r in recs),
                "mean_flips_per_s": float(np.mean([r["du_sign_flips_per_s"] for r in recs])),
                "diverged": any(r["diverged"] for r in recs),
                "cells": {
                    f"{r['signal'].replace('_sine', '')} {r['freq_hz']:g} Hz": r["rmse_deg"]
                    for r in recs
                },
            }
        )
    return out
