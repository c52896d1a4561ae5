"""The design stage's robust tuner: the designed law's gains tuned on variants of the rig's model.

Commissioning designs the ``hardware`` law on the model it identified (its dead time, its
noise). That model is one fit of one day: its gain, frequency and damping are known to a few
per cent, the dead time to a tick, the load changes. :func:`robust_design` hands the designed
settings to the auto-tuner (:func:`pam_control.tune.tune`) as its start and scores every
candidate on variants drawn around the identified model
(:func:`~pam_control.tune.draw_model_variants`) rather than on a twin, with the tuner's own
cost (RMSE over the paper's, saturation, mean |du| per tick, on Table III rows; the worst
variant counts). The tuner keeps the start unless a candidate beats it on that cost, so what
comes out is never worse than the design on those plants. Bounded by its budget: the number
of candidates scored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..controllers import ConfigBase
from ..model import zoh
from ..tune import DEFAULT_VARIANTS, draw_model_variants, tune

__all__ = ["RobustSettings", "robust_design"]


@dataclass(frozen=True)
class RobustSettings:
    """How far the design stage's tuner searches.

    Parameters
    ----------
    budget : int
        Candidates scored at most, the designed start included (>= 1; 0 is refused: turn the
        tuner off by not calling it).
    n_variants : int
        Drawn variants beside the model at 0 and 5 kg (>= 0).
    cells : tuple of (signal, freq_hz)
        Table III rows each candidate runs (the tuner's cost is relative to the paper's RMSE
        for the row, so only Table III's rows are possible).
    duration_s : float
        Run length of each cell (s).
    seed : int
        Seeds the variants and their noise.
    """

    budget: int = 16
    n_variants: int = DEFAULT_VARIANTS
    cells: tuple[tuple[str, float], ...] = (("pure_sine", 0.5), ("mixed_sine", 0.25))
    duration_s: float = 12.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.budget, int) and 1 <= self.budget <= 400):
            raise ValueError(f"budget must be an integer in [1, 400] (got {self.budget!r})")
        if not (isinstance(self.n_variants, int) and 0 <= self.n_variants <= 50):
            raise ValueError(f"n_variants must be an integer in [0, 50] (got {self.n_variants!r})")
        if not (4.0 <= self.duration_s <= 120.0):
            raise ValueError(f"duration_s must be in [4, 120] s (got {self.duration_s!r})")


def robust_design(
    start: ConfigBase,
    K: float,
    wn: float,
    zeta: float,
    nk: int,
    noise_deg: float,
    Ts: float = 0.005,
    settings: RobustSettings | None = None,
) -> tuple[ConfigBase, dict[str, Any]]:
    """Tune ``start`` on variants of the identified model; the better settings and the figures.

    Parameters
    ----------
    start : ConfigBase
        The designed settings (the tuner's start; a kind with a tuning space).
    K, wn, zeta : float
        The identified model (deg/V, rad/s, -): the design model and the variants' centre.
    nk : int
        The measured dead time (ticks).
    noise_deg : float
        The sensor noise measured at rest (deg, 1 sigma).
    Ts : float
        Sample period (s).
    settings : RobustSettings or None
        The search's bounds; None: the defaults.

    Returns
    -------
    (ConfigBase, dict)
        The settings to verify (the tuner's best: ``start`` itself when nothing beat it) and
        the figures: ``chosen`` (``"tuned"`` or ``"designed"``), ``start_cost``, ``cost``,
        ``n_evaluations``, ``budget``, ``variants`` (labels), ``cells``, ``changed`` (each
        tuned field that moved: ``[designed, tuned]``), ``worst_variant`` of each.
    """
    cfg = settings if settings is not None else RobustSettings()
    variants = draw_model_variants(K, wn, zeta, nk, noise_deg, Ts, cfg.n_variants, cfg.seed)
    res = tune(
        start=start,
        preset_name="designed",
        model=zoh(K, wn, zeta, Ts),
        variants=variants,
        cells=cfg.cells,
        duration_s=cfg.duration_s,
        budget=cfg.budget,
        seed=cfg.seed,
    )
    tuned = res.cost < res.start_cost
    best = res.controller if tuned else start
    d_start, d_best = start.to_dict(), best.to_dict()
    changed = {k: [d_start[k], v] for k, v in d_best.items() if k in d_start and d_start[k] != v}
    figures: dict[str, Any] = {
        "chosen": "tuned" if tuned else "designed",
        "start_cost": res.start_cost,
        "cost": res.cost,
        "n_evaluations": len(res.evaluations),
        "budget": cfg.budget,
        "variants": [v.label for v in variants],
        "cells": [list(c) for c in cfg.cells],
        "duration_s": cfg.duration_s,
        "changed": changed,
        "worst_variant": {
            "designed": variants[
                max(range(len(variants)), key=lambda i: res.start_variant_scores[i])
            ].label,
            "tuned": variants[max(range(len(variants)), key=lambda i: res.variant_scores[i])].label,
        },
    }
    return best, figures
