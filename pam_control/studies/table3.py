"""Table III: the paper's grid of references and loads, run and scored, and the paper's numbers.

Pure sine at 0.1 / 0.5 / 0.8 Hz and mixed sine at 0.05 / 0.25 / 0.4 Hz, amplitude 20 deg,
without load and with 5 kg (present from the start), ASMC and SMC with Table II gains. Each cell
runs for ``duration_s`` (default: three periods of the reference's fundamental, at least 20 s)
and is scored over the steady-state window of :func:`pam_control.metrics.steady_state_start_s`
(after the first period, or half the run if shorter).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..controllers import (
    TABLE2_GAINS,
    ConfigBase,
    make_controller,
)
from ..metrics import error_split, steady_state_start_s, window_mask
from ..plants.base import Plant
from ..plants.registry import make_plant
from ..references import Reference
from ..simulate import simulate

__all__ = [
    "PAPER_TABLE3",
    "TABLE3_CELLS",
    "default_duration_s",
    "paper_lag_fit",
    "plant_noise_deg",
    "run_table3",
]


#: (signal, freq_hz) rows of Table III.
TABLE3_CELLS: tuple[tuple[str, float], ...] = (
    ("pure_sine", 0.1),
    ("pure_sine", 0.5),
    ("pure_sine", 0.8),
    ("mixed_sine", 0.05),
    ("mixed_sine", 0.25),
    ("mixed_sine", 0.4),
)

#: The paper's RMSE (deg), keyed by (signal, freq_hz, load_kg, controller).
PAPER_TABLE3: dict[tuple[str, float, float, str], float] = {}
for (_sig, _f), (_a0, _s0, _a5, _s5) in zip(
    TABLE3_CELLS,
    [
        (0.7, 1.8, 0.8, 2.5),
        (2.8, 3.5, 3.3, 3.9),
        (3.9, 5.0, 4.1, 5.2),
        (0.9, 1.9, 0.9, 2.0),
        (5.0, 5.9, 5.5, 6.4),
        (6.6, 7.1, 6.7, 7.3),
    ],
    strict=True,
):
    PAPER_TABLE3[(_sig, _f, 0.0, "asmc")] = _a0
    PAPER_TABLE3[(_sig, _f, 0.0, "smc")] = _s0
    PAPER_TABLE3[(_sig, _f, 5.0, "asmc")] = _a5
    PAPER_TABLE3[(_sig, _f, 5.0, "smc")] = _s5


def default_duration_s(reference: Reference) -> float:
    """Three periods of the reference's fundamental, at least 20 s."""
    return max(20.0, 3.0 * reference.period_s)


def run_table3(
    plant: str = "arx",
    mode: str = "paper",
    duration_s: float | None = None,
    seed: int | None = 0,
    plant_factory: Callable[[float], Plant] | None = None,
    noise_std_deg: float | None = None,
    boundary_layer: float | None = None,
    cells: Sequence[tuple[str, float]] = TABLE3_CELLS,
    controller: ConfigBase | None = None,
    preset: str | None = None,
) -> list[dict[str, Any]]:
    """Run the 24 cells of Table III (or the rows in ``cells``), or 12 with one ``controller``.

    Parameters
    ----------
    plant : {"arx", "twin", "twin-itv"}
        The simulated rig.
    mode : {"paper", "safe"}
        Controller mode for both controllers (Table II gains).
    duration_s : float or None
        Run length per cell (s); None for :func:`default_duration_s`.
    seed : int or None
        Noise seed (the same for every cell).
    plant_factory : callable, optional
        ``load_kg -> Plant``, overriding ``plant``.
    noise_std_deg : float or None
        Potentiometer noise (deg, 1 sigma) of the named ``plant``; None: the plant's default
        (:data:`~pam_control.plants.registry.PLANT_NOISE_DEG`, 0.05 deg for every plant). Not
        with ``plant_factory`` (the factory's plants have their own).
    boundary_layer : float or None
        Boundary-layer width (deg) added to Table II's gains; acts in safe mode only.
    cells : sequence of (signal, freq_hz)
        The rows to run, each with and without load, ASMC and SMC; all of Table III by default.
    controller : ConfigBase, optional
        Run this controller (any kind) instead of Table II's ASMC and SMC: 12 signal x load
        cells; ``mode`` and ``boundary_layer`` must then be left at their defaults. Each record's
        ``paper_rmse_deg`` is the paper's ASMC value for the cell.
    preset : str, optional
        The preset name ``controller`` came from, recorded as ``preset``.

    Returns
    -------
    list of dict
        Flat records ``signal, freq_hz, load_kg, controller, mode, plant, plant_noise_deg,
        rmse_deg,
        max_abs_e_deg, paper_rmse_deg, iae_deg_s, effort_v, chattering_v, du_sign_flips_per_s,
        saturated_fraction, window_start_s, duration_s, diverged``, ``settings`` (the controller's
        body) and ``preset``, and the error split of
        :func:`pam_control.metrics.error_split` at the reference's frequencies: ``offset_deg``,
        ``tracking_rms_deg``, ``residual_rms_deg`` and ``lag_ms`` (the pure delay that would give
        that tracking part: ``tracking_rms / rms(dr/dt)``); None for a diverged run.
    """
    if controller is not None and (mode != "paper" or boundary_layer is not None):
        raise ValueError("mode and boundary_layer apply to Table II's gains, not to a controller")
    if plant_factory is not None and noise_std_deg is not None:
        raise ValueError("noise_std_deg applies to a named plant, not to a plant_factory")
    records: list[dict[str, Any]] = []
    for signal, f in cells:
        ref = Reference(signal, 20.0, f)
        dur = duration_s if duration_s is not None else default_duration_s(ref)
        start = steady_state_start_s(dur, ref.period_s)
        for load in (0.0, 5.0):
            configs: list[ConfigBase] = (
                [controller]
                if controller is not None
                else [
                    dataclasses.replace(
                        TABLE2_GAINS[kind],
                        mode=mode,  # type: ignore[arg-type]
                        boundary_layer=boundary_layer,
                    )
                    for kind in ("asmc", "smc")
                ]
            )
            for cfg in configs:
                kind = cfg.kind
                if plant_factory is not None:
                    p = plant_factory(load)
                else:
                    p = make_plant(plant, load_kg=load, seed=seed, noise_std_deg=noise_std_deg)
                tr = simulate(p, make_controller(cfg), ref, dur)
                u_max = float(cfg.u_max)  # type: ignore[attr-defined]
                with np.errstate(all="ignore"):
                    m = tr.metrics(start, u_max)
                diverged = not math.isfinite(m["rmse_deg"]) or bool(
                    np.any(np.abs(tr.theta) > 180.0)
                )
                split = _split(tr.columns, start, ref, diverged)
                records.append(
                    {
                        "signal": signal,
                        "freq_hz": f,
                        "load_kg": load,
                        "controller": kind,
                        "mode": getattr(cfg, "mode", None),
                        "boundary_layer": boundary_layer,
                        "preset": preset,
                        "plant": p.name,
                        "plant_noise_deg": plant_noise_deg(p),
                        **m,
                        **split,
                        "paper_rmse_deg": PAPER_TABLE3[
                            (signal, f, load, kind if kind in ("asmc", "smc") else "asmc")
                        ],
                        "settings": cfg.to_dict(),
                        "duration_s": dur,
                        "diverged": diverged,
                    }
                )
    return records


def plant_noise_deg(plant: Plant) -> float | None:
    """The potentiometer noise a simulated plant adds (deg, 1 sigma); None if it does not say."""
    nz = getattr(plant, "noise_std_deg", None)
    if nz is None:
        inner = getattr(plant, "plant", None)  # a wrapper (InputGain) around a plant
        return plant_noise_deg(inner) if inner is not None else None
    return float(nz)


def _split(
    columns: dict[str, Any], start_s: float, ref: Reference, diverged: bool
) -> dict[str, float | None]:
    keys = ("offset_deg", "tracking_rms_deg", "residual_rms_deg", "lag_ms")
    if diverged:
        return dict.fromkeys(keys)
    m = window_mask(columns["t"], start_s)
    t = np.asarray(columns["t"], dtype=float)[m]
    freqs = [ref.freq_hz, ref.freq_hz / 2.0] if ref.kind == "mixed_sine" else [ref.freq_hz]
    sp = error_split(np.asarray(columns["e"], dtype=float)[m], t, freqs)
    r = np.asarray(columns["ref"], dtype=float)[m]
    rdot_rms = float(np.sqrt(np.mean(np.diff(r) ** 2))) / float(t[1] - t[0])
    return {
        "offset_deg": sp.offset_deg,
        "tracking_rms_deg": sp.tracking_rms_deg,
        "residual_rms_deg": sp.residual_rms_deg,
        "lag_ms": 1000.0 * sp.tracking_rms_deg / rdot_rms,
    }


def paper_lag_fit(controller: str = "smc", load_kg: float = 0.0) -> tuple[float, float]:
    """Fit the paper's pure-sine RMSE by a floor plus a pure lag: ``e**2 = c**2 + (T rdot)**2``.

    For a reference ``A sin(2 pi f t)`` the RMS rate is ``rdot = 2 pi f A / sqrt(2)`` (deg/s);
    the three rows (0.1, 0.5, 0.8 Hz) of Table III are fitted by linear least squares in
    ``(c**2, T**2)``. For SMC without load: c = 1.70 deg, T = 66 ms — the paper's error grows as
    if the rig followed the reference 66 ms late on top of a 1.7 deg floor.

    Parameters
    ----------
    controller : {"smc", "asmc"}
        Which column.
    load_kg : {0.0, 5.0}
        Which load.

    Returns
    -------
    (c_deg, T_s) : tuple of float
        The floor (deg) and the lag (s).
    """
    rows = [(f, PAPER_TABLE3[("pure_sine", f, load_kg, controller)]) for f in (0.1, 0.5, 0.8)]
    x = np.array([(2.0 * math.pi * f * 20.0) ** 2 / 2.0 for f, _ in rows])
    y = np.array([e * e for _, e in rows])
    (c2, t2), *_ = np.linalg.lstsq(np.column_stack([np.ones_like(x), x]), y, rcond=None)
    return math.sqrt(max(float(c2), 0.0)), math.sqrt(max(float(t2), 0.0))
