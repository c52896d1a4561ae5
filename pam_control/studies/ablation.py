"""The ablation study: the hardware ASMC with one part removed at a time."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..controllers import (
    HardwareASMC,
    HardwareConfig,
)
from ..metrics import steady_state_start_s
from ..plants.registry import make_plant
from ..references import Reference
from ..simulate import simulate
from .table3 import PAPER_TABLE3, TABLE3_CELLS, default_duration_s

__all__ = [
    "ABLATIONS",
    "SATURATING_REFERENCE",
    "ablation_study",
]


def _variant(**switches: Any) -> type[HardwareASMC]:
    return type("HardwareASMCAblated", (HardwareASMC,), dict(switches))


#: What the ablation removes, one part at a time: ``(label, settings changes, class switches)``.
ABLATIONS: tuple[tuple[str, dict[str, Any], dict[str, Any]], ...] = (
    ("hardware preset (all parts)", {}, {}),
    ("no observer (raw reading, difference)", {}, {"_RAW": True}),
    ("observer, d_hat not used", {}, {"_DIST_GAIN": 0.0}),
    ("no delay compensation", {"delay_ticks": 0}, {}),
    ("no feedforward", {}, {"_FF_GAIN": 0.0}),
    ("feedforward not shifted half a tick", {}, {"_FF_SHIFT": 0.0}),
    ("with switching term (eta 5, Phi 2)", {"eta": 5.0, "boundary_layer": 2.0}, {}),
    ("no slew limit", {"slew_v_per_s": None}, {}),
    ("fast reaching law (lam = k_s = 40)", {"lam": 40.0, "k_s": 40.0}, {}),
    ("observer fed u_raw (no anti-windup)", {}, {"_AW": False}),
)

#: The saturating test of the ablation: a 40 deg square wave at 0.2 Hz with 10 kg, which needs
#: more than the valves' +/- 2 V at each edge (anti-windup and slew limit matter here).
SATURATING_REFERENCE = ("square", 40.0, 0.2)


def ablation_study(
    plants: Sequence[str] = ("twin", "twin-itv"),
    ablations: Sequence[tuple[str, dict[str, Any], dict[str, Any]]] = ABLATIONS,
    base: HardwareConfig | None = None,
    seed: int | None = 0,
    duration_s: float | None = None,
) -> list[dict[str, Any]]:
    """The hardware ASMC with one part removed at a time: does each part earn its place?

    For each ablation and plant: Table III's 12 cells (worst RMSE ratio to the paper's ASMC,
    worst saturated fraction and mean |du|, mean reversals/s), and the saturating square wave
    (:data:`SATURATING_REFERENCE`, 10 kg, 20 s): its RMSE and the largest overshoot beyond the
    square's level after the edges settle (deg).
    ``duration_s`` shortens the runs (s; None: the study as published): each Table III cell's
    length (default :func:`default_duration_s`, three periods and at least 20 s) and the square
    wave's (default 20 s; at least 5 s, its score starts at 2.5 s).

    Returns
    -------
    list of dict
        ``ablation, plant, worst_ratio, worst_cell, max_saturated_fraction, max_chattering_v,
        mean_flips_per_s, square_rmse_deg, square_overshoot_deg, diverged``.
    """
    base = base if base is not None else HardwareConfig()
    out: list[dict[str, Any]] = []
    kind, amp, f = SATURATING_REFERENCE
    sq = Reference(kind, amp, f)
    sq_s = 20.0 if duration_s is None else max(duration_s, 5.0)
    for label, changes, switches in ablations:
        cfg = base.with_changes(**changes)
        cls = _variant(**switches) if switches else HardwareASMC
        for plant in plants:
            recs = []
            for signal, fr in TABLE3_CELLS:
                ref = Reference(signal, 20.0, fr)
                dur = default_duration_s(ref) if duration_s is None else duration_s
                start = steady_state_start_s(dur, ref.period_s)
                for load in (0.0, 5.0):
                    p = make_plant(plant, load_kg=load, seed=seed)
                    tr = simulate(p, cls(cfg), ref, dur)
                    with np.errstate(all="ignore"):
                        m = tr.metrics(start, cfg.u_max)
                    bad = not math.isfinite(m["rmse_deg"]) or bool(np.any(np.abs(tr.theta) > 90))
                    ratio = m["rmse_deg"] / PAPER_TABLE3[(signal, fr, load, "asmc")]
                    recs.append((math.inf if bad else ratio, f"{signal} {fr:g} Hz {load:g} kg", m))
            worst = max(recs, key=lambda r: r[0])
            p = make_plant(plant, load_kg=10.0, seed=seed)
            tr = simulate(p, cls(cfg), sq, sq_s)
            m_sq = tr.metrics(2.5, cfg.u_max)
            th = np.asarray(tr.theta)
            r = np.asarray(tr.ref)
            t = np.asarray(tr.t)
            # Overshoot: beyond the level, measured after each edge (from 2.5 s on).
            late = t >= 2.5
            over = float(np.max(np.where(r[late] > 0, th[late] - r[late], r[late] - th[late])))
            out.append(
                {
                    "ablation": label,
                    "plant": plant,
                    "worst_ratio": worst[0],
                    "worst_cell": worst[1],
                    "max_saturated_fraction": max(x[2]["saturated_fraction"] for x in recs),
                    "max_chattering_v": max(x[2]["chattering_v"] for x in recs),
                    "mean_flips_per_s": float(np.mean([x[2]["du_sign_flips_per_s"] for x in recs])),
                    "square_rmse_deg": m_sq["rmse_deg"],
                    "square_overshoot_deg": max(over, 0.0),
                    "diverged": any(not math.isfinite(x[0]) for x in recs),
                }
            )
    return out
