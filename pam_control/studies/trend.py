"""The trend study: does the SMC error rise with frequency and load on variants of the twin?"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from ..model import TABLE1_K_WN_ZETA
from ..plants.base import Plant
from ..plants.registry import make_plant
from .table3 import TABLE3_CELLS, run_table3

__all__ = [
    "TREND_VARIANTS",
    "trend_study",
]


#: Variants of the rig for :func:`trend_study`: ``(label, plant, twin parameter changes, boundary
#: layer)``. One factor at a time from the calibrated twin (not re-calibrated: the identified
#: (K, wn, zeta) of each variant is reported beside it), and the two presets.
TREND_VARIANTS: tuple[tuple[str, str, dict[str, Any], float | None], ...] = (
    ("Table I (ARX plant)", "arx", {}, None),
    ("twin", "twin", {}, None),
    ("twin, hysteresis x3", "twin", {"hyst_weights": (0.18, 0.18, 0.18)}, None),
    ("twin, Coulomb 0.3 N m", "twin", {"coulomb_nm": 0.3}, None),
    ("twin, valve dead time 5 ms", "twin", {"dead_time_s": 0.005}, None),
    ("twin, valve flow / 30", "twin", {"fill_rate_mpa_s": 5.0}, None),
    ("twin-itv (datasheet valves)", "twin-itv", {}, None),
    ("twin-itv, boundary layer 5 deg", "twin-itv", {}, 5.0),
    ("twin, boundary layer 1 deg", "twin", {}, 1.0),
    ("twin, damping x2", "twin", {"viscous_nms": 2.4}, None),
    ("twin, damping x4", "twin", {"viscous_nms": 4.8}, None),
)


def trend_study(
    variants: Sequence[tuple[str, str, dict[str, Any], float | None]] = TREND_VARIANTS,
    duration_s: float | None = None,
    seed: int | None = 0,
    mode: str = "safe",
) -> list[dict[str, Any]]:
    """Does the SMC error rise with frequency and with load, as in Table III? Per variant.

    For each variant: the pure-sine rows of Table III (0.1, 0.5, 0.8 Hz; 0 and 5 kg; SMC and
    ASMC, Table II gains, ``mode``), and the variant identified as the paper's Table I was
    (:func:`pam_control.identify.identify_plant`, PRBS, ``seed``), so that each trend is shown
    beside how far that plant is from Table I.

    Parameters
    ----------
    variants : sequence of (label, plant, twin parameter changes, boundary layer)
        ``plant`` is a :func:`make_plant` name; the changes are :class:`TwinParams` fields
        replaced on the plant's own parameters (twin plants only); the boundary layer (deg) acts
        in safe mode.
    duration_s : float or None
        Run length per cell (s); None: :func:`default_duration_s`.
    seed : int or None
        Noise and excitation seed.
    mode : {"safe", "paper"}
        Controller mode.

    Returns
    -------
    list of dict
        Per variant: ``label, plant, K, wn, zeta, fit_percent, table1_within_10pct``,
        ``smc_0kg, smc_5kg, asmc_0kg, asmc_5kg`` (RMSE in deg at 0.1, 0.5, 0.8 Hz),
        ``smc_rises_with_frequency`` (strictly, both loads), ``smc_rises_with_load`` (5 kg above
        0 kg at every frequency).
    """
    from ..identify import identify_plant

    rows = [cell for cell in TABLE3_CELLS if cell[0] == "pure_sine"]
    out: list[dict[str, Any]] = []
    for label, name, changes, bl in variants:
        kwargs: dict[str, Any] = {}
        if changes:
            base = make_plant(name, seed=seed)
            params = getattr(base, "params", None)
            if params is None:
                raise ValueError(f"{label}: parameter changes need a twin plant")
            kwargs["params"] = dataclasses.replace(params, **changes)

        def factory(load: float, name: str = name, kwargs: dict[str, Any] = kwargs) -> Plant:
            return make_plant(name, load_kg=load, seed=seed, **kwargs)

        fit, _ = identify_plant(factory(0.0), "prbs", seed=seed)
        recs = run_table3(
            mode=mode,
            duration_s=duration_s,
            plant_factory=factory,
            boundary_layer=bl if mode == "safe" else None,
            cells=rows,
        )
        rmse: dict[str, list[float]] = {}
        for r in recs:  # in row order: 0.1, 0.5, 0.8 Hz
            rmse.setdefault(f"{r['controller']}_{r['load_kg']:g}kg", []).append(r["rmse_deg"])
        within = (
            fit.K is not None
            and fit.wn is not None
            and fit.zeta is not None
            and fit.a[1] > 0.0
            and all(
                abs(v / t - 1.0) <= 0.1
                for v, t in zip((fit.K, fit.wn, fit.zeta), TABLE1_K_WN_ZETA, strict=True)
            )
        )
        s0, s5 = rmse["smc_0kg"], rmse["smc_5kg"]
        out.append(
            {
                "label": label,
                "plant": name,
                "changes": dict(changes),
                "boundary_layer": bl,
                "K": fit.K,
                "wn": fit.wn,
                "zeta": fit.zeta,
                "fit_percent": fit.fit_percent,
                "table1_within_10pct": bool(within),
                **rmse,
                # NaN (a diverged run) compares False: no rise claimed
                "smc_rises_with_frequency": all(r[0] < r[1] < r[2] for r in (s0, s5)),
                "smc_rises_with_load": all(b > a for a, b in zip(s0, s5, strict=True)),
            }
        )
    return out
