"""Gain sweeps: a grid over any controller's fields, each point run and ranked by a cost."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..controllers import (
    TABLE2_GAINS,
    ConfigBase,
    ControllerConfig,
    make_controller,
    patch_config,
    spec,
)
from ..executors import Executor, LocalExecutor
from ..metrics import steady_state_start_s
from ..model import PAPER_MODEL
from ..plants.registry import default_noise_deg, make_plant
from ..references import Reference
from ..simulate import simulate, simulate_batch

__all__ = [
    "SWEEP_COSTS",
    "SWEEP_W_DU_DEG_PER_V",
    "SWEEP_W_SAT_DEG",
    "sweep",
    "sweep_cost",
    "sweep_edges",
    "sweep_figures",
]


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
