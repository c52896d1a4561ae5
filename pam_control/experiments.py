"""The paper's experimental protocol: the Table III grid, and gain sweeps.

Table III: pure sine at 0.1 / 0.5 / 0.8 Hz and mixed sine at 0.05 / 0.25 / 0.4 Hz, amplitude
20 deg, without load and with 5 kg (present from the start), ASMC and SMC with Table II gains.
Each cell runs for ``duration_s`` (default: three periods of the reference's fundamental, at least
20 s) and is scored over the steady-state window of :func:`pam_control.metrics.steady_state_start_s`
(after the first period, or half the run if shorter).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .controllers import (
    TABLE2_GAINS,
    ConfigBase,
    ControllerConfig,
    HardwareASMC,
    HardwareConfig,
    make_controller,
    patch_config,
    spec,
)
from .executors import Executor, LocalExecutor
from .metrics import error_split, steady_state_start_s, window_mask
from .model import PAPER_MODEL, TABLE1_K_WN_ZETA
from .plants.base import Plant
from .plants.registry import PLANTS, default_noise_deg, make_plant
from .references import Reference
from .simulate import simulate, simulate_batch

__all__ = [
    "PAPER_TABLE3",
    "PLANTS",
    "SWEEP_COSTS",
    "TABLE3_CELLS",
    "TREND_VARIANTS",
    "ablation_study",
    "default_duration_s",
    "format_ablation",
    "format_error_split",
    "format_preset_table3",
    "format_robustness",
    "format_table3",
    "format_trend_study",
    "make_plant",
    "paper_lag_fit",
    "plant_noise_deg",
    "robustness_study",
    "run_table3",
    "sweep",
    "sweep_cost",
    "sweep_edges",
    "sweep_figures",
    "trend_study",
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


def format_error_split(records: Sequence[dict[str, Any]]) -> str:
    """Per cell: the tracking part / the rest (deg) and the equivalent lag (ms), and the paper's.

    The tracking part is the error at the reference's frequencies (what a gain or phase error, or
    a lag, gives); the rest is chattering and noise. Beside them, the paper's SMC and ASMC rows fit
    as a floor plus a lag (:func:`paper_lag_fit`).
    """
    by = {(r["signal"], r["freq_hz"], r["load_kg"], r["controller"]): r for r in records}
    kinds = list(dict.fromkeys(r["controller"] for r in records)) or ["asmc", "smc"]
    cols = [f"{k.upper()} {load:g}kg" for load in (0.0, 5.0) for k in kinds]
    lines = [
        "Error split: tracking part (at the reference's frequencies) / the rest, RMS deg; "
        "[equivalent lag ms]",
        f"{'signal':<11}{'f Hz':>6}  " + "".join(f"{c:>22}" for c in cols),
    ]
    for signal, f in TABLE3_CELLS:
        cells = []
        for load in (0.0, 5.0):
            for kind in kinds:
                r = by.get((signal, f, load, kind))
                if r is None or r.get("tracking_rms_deg") is None:
                    cells.append(f"{'-':>22}")
                    continue
                txt = f"{r['tracking_rms_deg']:.2f}/{r['residual_rms_deg']:.2f} [{r['lag_ms']:.1f}]"
                cells.append(f"{txt:>22}")
        lines.append(f"{signal:<11}{f:>6.2f}  " + "".join(cells))
    fits = []
    for kind in ("asmc", "smc"):
        for load in (0.0, 5.0):
            c, T = paper_lag_fit(kind, load)
            fits.append(f"{kind.upper()} {load:g} kg floor {c:.2f} deg + lag {1000 * T:.0f} ms")
    lines.append("Paper, pure sine, fitted as floor + lag: " + "; ".join(fits))
    return "\n".join(lines)


def format_preset_table3(records: Sequence[dict[str, Any]]) -> str:
    """One controller's 12 cells: RMSE beside the paper's ASMC, the ratio, and what the valves see.

    Per cell: ours / paper's ASMC RMSE (deg), their ratio, the saturated fraction (%), the mean
    |du| per tick (V) and the sign reversals of du per second.
    """
    if not records:
        return "(no records)"
    r0 = records[0]
    name = r0.get("preset") or r0["controller"]
    lines = [
        f"Table III cells, plant={r0['plant']}, controller={name} ({r0['controller']}): "
        "RMSE ours vs the paper's ASMC (deg), ratio; saturated %, mean |du| V/tick, du "
        "reversals /s",
        f"{'signal':<11}{'f Hz':>6}{'kg':>4}  {'ours':>7} {'paper':>6} {'ratio':>6}  "
        f"{'sat %':>6} {'|du| V':>7} {'rev/s':>6}",
    ]
    worst = 0.0
    for r in records:
        rm = r["rmse_deg"]
        ratio = rm / r["paper_rmse_deg"] if rm is not None and math.isfinite(rm) else math.inf
        worst = max(worst, ratio)
        lines.append(
            f"{r['signal']:<11}{r['freq_hz']:>6.2f}{r['load_kg']:>4.0f}  {rm:>7.3f} "
            f"{r['paper_rmse_deg']:>6.1f} {ratio:>6.3f}  {100 * r['saturated_fraction']:>6.2f} "
            f"{r['chattering_v']:>7.4f} {r['du_sign_flips_per_s']:>6.1f}"
        )
    sat = max(r["saturated_fraction"] for r in records)
    du = max(r["chattering_v"] for r in records)
    lines.append(
        f"worst: ratio {worst:.3f}, saturated {100 * sat:.2f} %, mean |du| {du:.4f} V/tick"
    )
    return "\n".join(lines)


def format_table3(records: Sequence[dict[str, Any]]) -> str:
    """Table III layout: per row, ours (RMSE / max |e|) beside the paper's RMSE, in degrees."""
    by = {(r["signal"], r["freq_hz"], r["load_kg"], r["controller"]): r for r in records}
    mode = records[0]["mode"] if records else "?"
    plant = records[0]["plant"] if records else "?"
    bl = records[0].get("boundary_layer") if records else None
    extra = f", boundary layer {bl:g} deg" if bl else ""
    head = (
        f"Table III, plant={plant}, mode={mode}{extra}: RMSE / max|e| in deg, ours vs paper RMSE "
        "(steady-state window)"
    )
    cols = ["ASMC 0kg", "SMC 0kg", "ASMC 5kg", "SMC 5kg"]
    lines = [head, f"{'signal':<11}{'f Hz':>6}  " + "".join(f"{c:>24}" for c in cols)]
    for signal, f in TABLE3_CELLS:
        cells = []
        for load in (0.0, 5.0):
            for kind in ("asmc", "smc"):
                r = by.get((signal, f, load, kind))
                if r is None:
                    cells.append(f"{'-':>24}")
                    continue
                ours = f"{r['rmse_deg']:.2f}/{r['max_abs_e_deg']:.2f}"
                cells.append(f"{ours + ' vs ' + format(r['paper_rmse_deg'], '.1f'):>24}")
        lines.append(f"{signal:<11}{f:>6.2f}  " + "".join(cells))
    return "\n".join(lines)


#: The costs :func:`sweep` ranks by.
SWEEP_COSTS: tuple[str, ...] = ("rmse", "rmse+effort")

#: Default weights of the ``rmse+effort`` cost: 1 deg for a command saturated on every tick, and
#: 10 deg per V of mean |du| per tick (a relay between the +/-2 V limits, 4 V a tick, costs 40 deg).
SWEEP_W_SAT_DEG: float = 1.0
SWEEP_W_DU_DEG_PER_V: float = 10.0


def sweep_cost(
    rmse_deg: float | None,
    saturated_fraction: float | None,
    chattering_v: float | None,
    cost: str = "rmse",
    w_sat_deg: float = SWEEP_W_SAT_DEG,
    w_du_deg_per_v: float = SWEEP_W_DU_DEG_PER_V,
) -> float | None:
    """One grid cell's cost (deg): the RMSE, or the RMSE plus a saturation and chatter penalty.

    ``rmse+effort`` = RMSE + ``w_sat_deg`` x saturated fraction + ``w_du_deg_per_v`` x mean |du|.

    Parameters
    ----------
    rmse_deg : float or None
        Steady-state RMSE (deg); None for a diverged run.
    saturated_fraction : float or None
        Fraction of ticks with the unclipped command beyond u_max.
    chattering_v : float or None
        Mean |u_k - u_{k-1}| (V per tick).
    cost : {"rmse", "rmse+effort"}
        Which cost.
    w_sat_deg, w_du_deg_per_v : float
        The penalty weights (deg; deg/V), >= 0.

    Returns
    -------
    float or None
        The cost in deg; None when a figure it needs is missing (a diverged run).

    Examples
    --------
    >>> sweep_cost(0.5, 0.2, 0.01, "rmse+effort", 1.0, 10.0)
    0.8
    """
    if cost not in SWEEP_COSTS:
        raise ValueError(f"cost must be one of {', '.join(SWEEP_COSTS)} (got {cost!r})")
    if rmse_deg is None or not math.isfinite(rmse_deg):
        return None
    if cost == "rmse":
        return float(rmse_deg)
    if saturated_fraction is None or chattering_v is None or not math.isfinite(chattering_v):
        return None
    return float(rmse_deg + w_sat_deg * saturated_fraction + w_du_deg_per_v * chattering_v)


def sweep_edges(
    records: Sequence[dict[str, Any]], grid: Mapping[str, Sequence[float]]
) -> list[str]:
    """The grid's fields whose best value (``records[0]``) is the first or last of its axis.

    A best on the grid's edge says the optimum may lie outside it: widen that axis.
    """
    if not records or records[0].get("cost") is None:
        return []
    best = records[0]
    out = []
    for name, vals in grid.items():
        if len(vals) < 2:
            continue
        v = best.get(name)
        if v is not None and (v == min(vals) or v == max(vals)):
            out.append(name)
    return out


def sweep(
    kind: str,
    reference: Reference,
    k_sw: Sequence[float] = (),
    alpha: Sequence[float] = (),
    phi: Sequence[float] = (),
    duration_s: float = 20.0,
    mode: str = "paper",
    plant: str = "arx",
    load_kg: float = 0.0,
    load_at_s: float | None = None,
    noise_std_deg: float | None = None,
    seed: int | None = 0,
    window_start_s: float | None = None,
    base: ConfigBase | None = None,
    grid: Mapping[str, Sequence[float]] | None = None,
    cost: str = "rmse",
    w_sat_deg: float = SWEEP_W_SAT_DEG,
    w_du_deg_per_v: float = SWEEP_W_DU_DEG_PER_V,
    executor: Executor | None = None,
    chunk_size: int | None = None,
) -> list[dict[str, Any]]:
    """A gain grid over any controller kind; records ranked by ``cost``, best first.

    The grid is every combination of ``k_sw x alpha x phi`` (the paper's kinds), or of the fields
    in ``grid`` (any kind's fields), applied to ``base`` (a preset's settings; Table II's gains in
    ``mode`` by default). Kinds the batch runner vectorises (``asmc``, ``smc``) advance together
    in :func:`~pam_control.simulate.simulate_batch` on the ARX plant; every other kind or plant
    runs one by one through the tick function. Each record says which (``batched``); both paths
    give the same figures.

    Parameters
    ----------
    noise_std_deg : float or None
        The plant's potentiometer noise (deg, 1 sigma); None: the plant's default
        (:data:`~pam_control.plants.registry.PLANT_NOISE_DEG`).
    cost : {"rmse", "rmse+effort"}
        What the ranking minimises (:func:`sweep_cost`).
    w_sat_deg, w_du_deg_per_v : float
        The ``rmse+effort`` weights (deg per saturated fraction; deg per V of mean |du|).
    executor : Executor, optional
        Where the grid's chunks run (:mod:`pam_control.executors`: in process by default, or a
        Dask cluster); the records are the same wherever they run.
    chunk_size : int, optional
        Grid points per task (>= 1); None: the whole grid in one task (one batch).

    Returns
    -------
    list of dict
        The settings' fields (``type``, ``k_sw``, ``alpha``, ``phi`` ... with ``phi`` None for
        SMC), ``rmse_deg, max_abs_e_deg, saturated_fraction, chattering_v`` (mean |du| per tick,
        V), ``cost`` (deg), ``diverged, batched``, sorted by (diverged, cost).

    Raises
    ------
    GainError
        For a field that is not the kind's, or a value out of bounds.
    ValueError
        For an unknown ``cost`` or a negative weight.
    """
    if cost not in SWEEP_COSTS:
        raise ValueError(f"cost must be one of {', '.join(SWEEP_COSTS)} (got {cost!r})")
    if not (w_sat_deg >= 0.0 and w_du_deg_per_v >= 0.0):
        raise ValueError("the cost's weights must be >= 0")
    if base is None:
        base = patch_config(TABLE2_GAINS["asmc"], {"type": kind})
        if isinstance(base, ControllerConfig):
            base = base.with_changes(mode=mode)
    elif base.kind != kind:
        base = patch_config(base, {"type": kind})
    axes: dict[str, Sequence[float]] = dict(grid or {})
    if not axes:
        axes = {"k_sw": k_sw, "alpha": alpha}
        if kind == "asmc":
            axes["phi"] = phi
    axes = {name: list(vals) for name, vals in axes.items() if len(vals) > 0}
    combos: list[dict[str, float]] = [{}]
    for name, vals in axes.items():
        combos = [{**c, name: v} for c in combos for v in vals]
    configs = [patch_config(base, c) for c in combos]
    start = (
        window_start_s
        if window_start_s is not None
        else steady_state_start_s(duration_s, reference.period_s)
    )
    noise = default_noise_deg(plant) if noise_std_deg is None else float(noise_std_deg)
    batched = plant == "arx" and spec(kind).batched
    # One task per chunk of the grid, gathered in order: the figures do not depend on how the
    # grid was cut (a batched run's arithmetic is per run) nor on where the chunks ran.
    n = len(configs)
    size = max(1, n) if chunk_size is None else max(1, int(chunk_size))
    tasks = [
        (
            configs[i : i + size],
            reference,
            duration_s,
            plant,
            load_kg,
            load_at_s,
            noise,
            seed,
            start,
        )
        for i in range(0, n, size)
    ]
    parts = (executor if executor is not None else LocalExecutor()).map(sweep_figures, tasks)
    rm, mx, dv, sat, chat = (np.concatenate([p[j] for p in parts]) for j in range(5))
    out = []
    for i, c in enumerate(configs):
        rec: dict[str, Any] = dict(c.to_dict())
        if c.kind == "smc":
            rec["phi"] = None
        rmse_i = float(rm[i]) if math.isfinite(rm[i]) and not dv[i] else None
        sat_i = float(sat[i]) if math.isfinite(sat[i]) else None
        chat_i = float(chat[i]) if math.isfinite(chat[i]) else None
        rec.update(
            {
                "rmse_deg": rmse_i,
                "max_abs_e_deg": float(mx[i]) if math.isfinite(mx[i]) else None,
                "saturated_fraction": sat_i,
                "chattering_v": chat_i,
                "cost": sweep_cost(rmse_i, sat_i, chat_i, cost, w_sat_deg, w_du_deg_per_v),
                "diverged": bool(dv[i]),
                "batched": batched,
            }
        )
        out.append(rec)
    out.sort(key=lambda r: (r["diverged"], r["cost"] if r["cost"] is not None else 1e300))
    return out


def sweep_figures(
    configs: Sequence[ConfigBase],
    reference: Reference,
    duration_s: float,
    plant: str,
    load_kg: float,
    load_at_s: float | None,
    noise_std_deg: float,
    seed: int | None,
    window_start_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One task of :func:`sweep`: a chunk of its grid, run batched or one by one.

    Kinds the batch runner vectorises, on the ARX plant, advance together in
    :func:`~pam_control.simulate.simulate_batch`; any other kind or plant runs one by one
    through the tick function. A pure function of its arguments (a Dask task).

    Returns
    -------
    tuple of ndarray
        Per config: ``rmse_deg, max_abs_e_deg, diverged, saturated_fraction, chattering_v``
        (mean |du| per tick, V).
    """
    if not configs:
        e = np.zeros(0)
        return e, e, np.zeros(0, dtype=bool), e, e
    if plant == "arx" and spec(configs[0].kind).batched:
        res = simulate_batch(
            configs,  # type: ignore[arg-type]
            reference,
            duration_s,
            plant_models=PAPER_MODEL,
            load_kg=load_kg,
            load_at_s=load_at_s,
            noise_std_deg=noise_std_deg,
            seeds=[seed] * len(configs),
            window_start_s=window_start_s,
        )
        return (
            np.asarray(res.rmse_deg),
            np.asarray(res.max_abs_e_deg),
            np.asarray(res.diverged),
            np.asarray(res.saturated_fraction),
            np.asarray(res.chattering_v),
        )
    rm_l, mx_l, dv_l, sat_l, chat_l = [], [], [], [], []
    events = [] if load_at_s is None else [(load_at_s, load_kg)]
    for c in configs:
        p = make_plant(
            plant,
            load_kg=load_kg if load_at_s is None else 0.0,
            seed=seed,
            noise_std_deg=noise_std_deg,
        )
        tr = simulate(p, make_controller(c), reference, duration_s, events)
        with np.errstate(all="ignore"):
            m = tr.metrics(window_start_s, float(c.u_max))  # type: ignore[attr-defined]
        rm_l.append(m["rmse_deg"])
        mx_l.append(m["max_abs_e_deg"])
        sat_l.append(m["saturated_fraction"])
        chat_l.append(m["chattering_v"])
        dv_l.append(not math.isfinite(m["rmse_deg"]) or bool(np.any(np.abs(tr.theta) > 180)))
    return (
        np.array(rm_l, dtype=float),
        np.array(mx_l, dtype=float),
        np.array(dv_l, dtype=bool),
        np.array(sat_l, dtype=float),
        np.array(chat_l, dtype=float),
    )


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
    from .identify import identify_plant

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


def format_trend_study(records: Sequence[dict[str, Any]]) -> str:
    """One line per variant: identified (K, wn, zeta), SMC RMSE per frequency and load, ratios.

    The ratios are RMSE(0.8 Hz) / RMSE(0.1 Hz) per load (how much the error grows with
    frequency) and the mean over the three frequencies of RMSE(5 kg) / RMSE(0 kg); the paper's
    are on the last line.
    """

    def row(v: Sequence[float]) -> str:
        return "/".join(f"{x:.2f}" for x in v)

    def ratios(s0: Sequence[float], s5: Sequence[float]) -> str:
        f0, f5 = s0[2] / s0[0], s5[2] / s5[0]
        ld = sum(b / a for a, b in zip(s0, s5, strict=True)) / len(s0)
        return f"{f0:5.2f} {f5:5.2f} {ld:6.2f}"

    lines = [
        "SMC RMSE (deg) at 0.1/0.5/0.8 Hz pure sine, Table II gains; each variant identified as "
        "Table I was",
        f"{'variant':<32}{'K':>6}{'wn':>6}{'zeta':>6}{'fit%':>6}  {'SMC 0 kg':>15}"
        f"{'SMC 5 kg':>16}   0.8/0.1 Hz  5/0 kg",
    ]
    for r in records:
        k = f"{r['K']:.1f}" if r["K"] is not None else "-"
        wn = f"{r['wn']:.2f}" if r["wn"] is not None else "-"
        z = f"{r['zeta']:.2f}" if r["zeta"] is not None else "-"
        mark = "" if r["table1_within_10pct"] else " *"
        lines.append(
            f"{r['label']:<32}{k:>6}{wn:>6}{z:>6}{r['fit_percent']:>6.1f}  "
            f"{row(r['smc_0kg']):>15}{row(r['smc_5kg']):>16}   "
            f"{ratios(r['smc_0kg'], r['smc_5kg'])}{mark}"
        )
    p0 = [PAPER_TABLE3[("pure_sine", f, 0.0, "smc")] for f in (0.1, 0.5, 0.8)]
    p5 = [PAPER_TABLE3[("pure_sine", f, 5.0, "smc")] for f in (0.1, 0.5, 0.8)]
    K1, wn1, z1 = TABLE1_K_WN_ZETA
    lines.append(
        f"{'paper (Table III, Table I)':<32}{K1:>6.1f}{wn1:>6.2f}{z1:>6.2f}{'':>6}  "
        f"{row(p0):>15}{row(p5):>16}   {ratios(p0, p5)}"
    )
    lines.append(
        f"* identified (K, wn, zeta) more than 10 % from Table I's ({K1:g}, {wn1:g}, {z1:g})"
    )
    return "\n".join(lines)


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
    from .plants.twin import DEFAULT_PARAMS, TwinPlant
    from .plants.wrappers import InputGain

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


def format_robustness(records: Sequence[dict[str, Any]]) -> str:
    """The robustness table: one row per variant."""
    if not records:
        return "(no records)"
    names = list(records[0]["cells"])
    head = f"{'variant':<30}" + "".join(f"{n:>16}" for n in names)
    head += f"{'worst/paper':>12}{'sat %':>7}{'|du| V':>8}{'rev/s':>7}"
    lines = ["RMSE (deg) per cell; worst ratio to the paper's ASMC; what the valves see", head]
    for r in records:
        row = f"{r['variant']:<30}" + "".join(f"{r['cells'][n]:>16.3f}" for n in names)
        row += (
            f"{r['worst_ratio']:>12.3f}{100 * r['max_saturated_fraction']:>7.2f}"
            f"{r['max_chattering_v']:>8.4f}{r['mean_flips_per_s']:>7.1f}"
        )
        lines.append(row)
    return "\n".join(lines)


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
) -> list[dict[str, Any]]:
    """The hardware ASMC with one part removed at a time: does each part earn its place?

    For each ablation and plant: Table III's 12 cells (worst RMSE ratio to the paper's ASMC,
    worst saturated fraction and mean |du|, mean reversals/s), and the saturating square wave
    (:data:`SATURATING_REFERENCE`, 10 kg, 20 s): its RMSE and the largest overshoot beyond the
    square's level after the edges settle (deg).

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
    for label, changes, switches in ablations:
        cfg = base.with_changes(**changes)
        cls = _variant(**switches) if switches else HardwareASMC
        for plant in plants:
            recs = []
            for signal, fr in TABLE3_CELLS:
                ref = Reference(signal, 20.0, fr)
                dur = default_duration_s(ref)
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
            tr = simulate(p, cls(cfg), sq, 20.0)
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


def format_ablation(records: Sequence[dict[str, Any]]) -> str:
    """The ablation table: one row per (ablation, plant)."""
    lines = [
        "Ablation of the hardware ASMC: Table III's 12 cells (worst RMSE / paper's ASMC, worst "
        "saturated %, worst mean |du|, mean reversals/s) and a saturating 40 deg square at 10 kg",
        f"{'ablation':<40}{'plant':<10}{'worst/paper':>12}{'sat %':>7}{'|du| V':>8}{'rev/s':>7}"
        f"{'sq RMSE':>9}{'sq over':>9}",
    ]
    for r in records:
        lines.append(
            f"{r['ablation']:<40}{r['plant']:<10}{r['worst_ratio']:>12.3f}"
            f"{100 * r['max_saturated_fraction']:>7.2f}{r['max_chattering_v']:>8.4f}"
            f"{r['mean_flips_per_s']:>7.1f}{r['square_rmse_deg']:>9.2f}"
            f"{r['square_overshoot_deg']:>9.2f}"
        )
    return "\n".join(lines)
