"""Step-response and load-recovery figures of a sampled trace.

A step of the reference (r_initial to r_final at t_step) is judged by the classical figures: the
10-90 % rise time, the overshoot, the 2 % settling time, the steady-state error and the peak. A
step of the load (the reference held) is judged by how far the error strays and how long it
takes to come back into a band. Crossing times are interpolated linearly between samples, so on
a finely sampled response they are good to well within one sample period.

The dashboard computes the same figures in JS (``web/js/analysis/step.js``); the browser test
checks the two against each other on the same samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "LoadRecovery",
    "StepMetrics",
    "find_ref_steps",
    "load_recovery",
    "run_steps",
    "step_metrics",
]

#: The settling band: +-2 % of the step's size.
SETTLING_BAND = 0.02
#: The rise-time thresholds: 10 % and 90 % of the step's size.
RISE_LOW, RISE_HIGH = 0.1, 0.9
#: The steady-state error is the mean error over this last fraction of the window.
STEADY_TAIL = 0.1


@dataclass(frozen=True)
class StepMetrics:
    """The classical figures of one step response (times from the step, in s).

    Attributes
    ----------
    rise_time_s : float
        From the first 10 % crossing to the first 90 % crossing of the step's size (s); NaN
        when the response never reaches 90 %.
    overshoot_pct : float
        ``100 (peak - r_final) / (r_final - r_initial)`` (%), 0 when the response never passes
        r_final.
    settling_time_s : float
        From the step to the last entry into the +-2 % band about r_final, after which the
        response stays inside (s); 0 when it never leaves, inf when it ends outside.
    steady_state_error : float
        ``r_final`` minus the mean of y over the last 10 % of the window (y's unit, deg).
    peak : float
        The value of y furthest past r_initial in the step's direction (y's unit, deg).
    peak_time_s : float
        When the peak occurs, from the step (s).
    """

    rise_time_s: float
    overshoot_pct: float
    settling_time_s: float
    steady_state_error: float
    peak: float
    peak_time_s: float


@dataclass(frozen=True)
class LoadRecovery:
    """How a regulated error answers a load step.

    Attributes
    ----------
    recovery_time_s : float
        From the load step to the last entry into ``|e| <= band_deg`` (s); 0 when |e| never
        leaves the band, inf when the trace ends outside it.
    peak_dev_deg : float
        The largest |e| after the step (deg).
    """

    recovery_time_s: float
    peak_dev_deg: float


def _after(t: ArrayLike, y: ArrayLike, t_step: float) -> tuple[NDArray[np.float64], ...]:
    ta = np.asarray(t, dtype=float)
    ya = np.asarray(y, dtype=float)
    if ta.ndim != 1 or ta.shape != ya.shape:
        raise ValueError(f"t and the signal must be 1-D of one length (got {ta.shape}, {ya.shape})")
    if ta.size >= 2 and not np.all(np.diff(ta) > 0):
        raise ValueError("t must increase strictly")
    m = ta >= t_step - 1e-12
    if int(np.count_nonzero(m)) < 2:
        raise ValueError(f"fewer than 2 samples at or after t_step={t_step} s")
    return ta[m] - t_step, ya[m]


def _cross(t: NDArray[np.float64], x: NDArray[np.float64], i: int, level: float) -> float:
    """Time at which x passes ``level`` between samples i-1 and i (linear interpolation)."""
    if i == 0:
        return float(t[0])
    x0, x1 = float(x[i - 1]), float(x[i])
    if x1 == x0:
        return float(t[i])
    f = (level - x0) / (x1 - x0)
    return float(t[i - 1] + f * (t[i] - t[i - 1]))


def _last_entry(t: NDArray[np.float64], dev: NDArray[np.float64], band: float) -> float:
    """Time of the last entry of ``dev`` (>= 0) into ``[0, band]``: 0, a crossing, or inf."""
    out = np.nonzero(dev > band)[0]
    if out.size == 0:
        return 0.0
    j = int(out[-1])
    if j == dev.size - 1:
        return math.inf
    return _cross(t, dev, j + 1, band)


def step_metrics(
    t: ArrayLike, y: ArrayLike, r_final: float, r_initial: float = 0.0, t_step: float = 0.0
) -> StepMetrics:
    """The step-response figures of ``y`` for a reference step r_initial -> r_final at t_step.

    Parameters
    ----------
    t : array_like
        Sample times (s), strictly increasing.
    y : array_like
        The response (deg, or any unit: the figures' units follow), one per sample.
    r_final, r_initial : float
        The reference after and before the step (y's unit); they must differ.
    t_step : float
        When the step happens (s). Samples before it are ignored.

    Returns
    -------
    StepMetrics

    Raises
    ------
    ValueError
        For ``r_final == r_initial``, mismatched or non-increasing arrays, or fewer than two
        samples from t_step on.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0.0, 5.0, 5001)
    >>> m = step_metrics(t, 1.0 - np.exp(-t), r_final=1.0)
    >>> round(m.rise_time_s, 3)  # ln 9 for a first-order lag of 1 s
    2.197
    """
    size = float(r_final) - float(r_initial)
    if not math.isfinite(size) or size == 0.0:
        raise ValueError(f"r_final must differ from r_initial (got {r_initial} -> {r_final})")
    ts, ya = _after(t, y, t_step)
    x = (ya - r_initial) / size  # 0 before, 1 after, whatever the step's sign
    lo = np.nonzero(x >= RISE_LOW)[0]
    hi = np.nonzero(x >= RISE_HIGH)[0]
    if hi.size:
        t_lo = _cross(ts, x, int(lo[0]), RISE_LOW)
        t_hi = _cross(ts, x, int(hi[0]), RISE_HIGH)
        rise = t_hi - t_lo
    else:
        rise = math.nan
    ip = int(np.argmax(x))
    overshoot = max(0.0, 100.0 * (float(x[ip]) - 1.0))
    settle = _last_entry(ts, np.abs(x - 1.0), SETTLING_BAND)
    n_tail = max(1, math.ceil(STEADY_TAIL * ya.size))
    sse = float(r_final) - float(np.mean(ya[-n_tail:]))
    return StepMetrics(
        rise_time_s=float(rise),
        overshoot_pct=overshoot,
        settling_time_s=settle,
        steady_state_error=sse,
        peak=float(ya[ip]),
        peak_time_s=float(ts[ip]),
    )


def load_recovery(t: ArrayLike, e: ArrayLike, t_step: float, band_deg: float) -> LoadRecovery:
    """How far the error ``e`` strays after a load step at t_step and how soon it is back.

    Parameters
    ----------
    t : array_like
        Sample times (s), strictly increasing.
    e : array_like
        Tracking error (deg), one per sample.
    t_step : float
        When the load changed (s).
    band_deg : float
        Half-width of the band |e| must come back into (deg, > 0).

    Returns
    -------
    LoadRecovery

    Raises
    ------
    ValueError
        For ``band_deg <= 0``, mismatched or non-increasing arrays, or fewer than two samples
        from t_step on.
    """
    if not (math.isfinite(band_deg) and band_deg > 0.0):
        raise ValueError(f"band_deg must be > 0 deg (got {band_deg})")
    ts, ea = _after(t, e, t_step)
    dev = np.abs(ea)
    return LoadRecovery(
        recovery_time_s=_last_entry(ts, dev, float(band_deg)),
        peak_dev_deg=float(np.max(dev)),
    )


#: A reference step must hold its new value this long to be judged (s).
STEP_MIN_HOLD_S = 0.2
#: A load step's band: this many times the RMS of e over :data:`LOAD_BAND_WINDOW_S` before it,
#: but at least :data:`LOAD_BAND_MIN_DEG`.
LOAD_BAND_FACTOR = 3.0
LOAD_BAND_WINDOW_S = 1.0
LOAD_BAND_MIN_DEG = 0.1
#: Most steps :func:`run_steps` reports (the first ones).
MAX_STEPS = 100


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def find_ref_steps(ref: ArrayLike, min_hold: int, min_before: int = 2) -> list[int]:
    """Indices j at which ``ref`` jumps to a new value it then holds.

    A step at j: ``ref[j] != ref[j - 1]``, ``ref`` equal to ``ref[j]`` on ``[j, j + min_hold)``
    and equal to ``ref[j - 1]`` on the ``min_before`` samples before j (a piecewise constant
    reference: a step, a square wave, a table; a sine or a ramp has none).

    Parameters
    ----------
    ref : array_like
        The reference, one per sample (deg).
    min_hold : int
        Samples the new value must hold (>= 1).
    min_before : int
        Samples the old value must have held (>= 1).

    Returns
    -------
    list of int
    """
    r = np.asarray(ref, dtype=float)
    n = r.size
    if n < 2:
        return []
    change = np.nonzero(np.diff(r) != 0.0)[0] + 1  # r[j] != r[j-1]
    out: list[int] = []
    bounds = np.concatenate([change, [n]])
    for i, jj in enumerate(change):
        j = int(jj)
        nxt = int(bounds[i + 1])
        prev = int(change[i - 1]) if i > 0 else 0
        if nxt - j >= min_hold and j - prev >= min_before and np.isfinite(r[j - 1 : j + 1]).all():
            out.append(j)
    return out


def run_steps(
    t: ArrayLike,
    ref: ArrayLike,
    theta: ArrayLike,
    e: ArrayLike,
    k: ArrayLike,
    loads: list[tuple[int, float, float]],
    Ts: float,
) -> list[dict[str, object]]:
    """The step metrics of every reference step and load step of a run, in time order.

    A reference step (:func:`find_ref_steps`, held :data:`STEP_MIN_HOLD_S`) is judged by
    :func:`step_metrics` of theta over the samples from the step to the next step or load step
    (or the run's end). A load step is judged by :func:`load_recovery` of e up to the next step,
    in a band of :data:`LOAD_BAND_FACTOR` times the RMS of e over the
    :data:`LOAD_BAND_WINDOW_S` before it (at least :data:`LOAD_BAND_MIN_DEG`): back to the
    tracking it had.

    Parameters
    ----------
    t, ref, theta, e : array_like
        The run's samples: time (s), reference, angle and error (deg).
    k : array_like
        Their ticks.
    loads : list of (int, float, float)
        The load events: ``(k, previous_kg, mass_kg)``.
    Ts : float
        The sample time (s).

    Returns
    -------
    list of dict
        Each with ``kind`` ("reference" or "load"), ``k``, ``t_s`` (run time), ``window_s`` and
        the figures (None where not finite: never reached), at most :data:`MAX_STEPS`.
    """
    ta = np.asarray(t, dtype=float)
    ra, tha, ea = (np.asarray(x, dtype=float) for x in (ref, theta, e))
    ka = np.asarray(k, dtype=np.int64)
    n = ta.size
    if n < 3:
        return []
    hold = max(1, round(STEP_MIN_HOLD_S / Ts))
    marks: list[tuple[int, str, tuple[float, float]]] = [
        (j, "reference", (float(ra[j - 1]), float(ra[j]))) for j in find_ref_steps(ra, hold)
    ]
    for kl, before, after in loads:
        j = int(np.searchsorted(ka, kl, "left"))
        if 0 < j < n - 1 and before != after:
            marks.append((j, "load", (float(before), float(after))))
    marks.sort(key=lambda m: m[0])
    out: list[dict[str, object]] = []
    for i, (j, kind, (a, b)) in enumerate(marks[:MAX_STEPS]):
        end = marks[i + 1][0] if i + 1 < len(marks) else n
        if end - j < 2:
            continue
        tt = ta[j:end]
        entry: dict[str, object] = {
            "kind": kind,
            "k": int(ka[j]),
            "t_s": float(ta[j]),
            "window_s": float(tt[-1] - tt[0]),
        }
        if kind == "reference":
            m = step_metrics(tt, tha[j:end], r_final=b, r_initial=a, t_step=float(ta[j]))
            entry.update(r_initial=a, r_final=b)
            entry.update(
                {f: _finite_or_none(getattr(m, f)) for f in StepMetrics.__dataclass_fields__}
            )
        else:
            w = max(1, round(LOAD_BAND_WINDOW_S / Ts))
            pre = ea[max(0, j - w) : j]
            pre = pre[np.isfinite(pre)]
            rms = float(np.sqrt(np.mean(pre**2))) if pre.size else 0.0
            band = max(LOAD_BAND_MIN_DEG, LOAD_BAND_FACTOR * rms)
            ee = ea[j:end]
            ok = np.isfinite(ee)
            if int(np.count_nonzero(ok)) < 2:
                continue
            lr = load_recovery(tt[ok], ee[ok], float(ta[j]), band)
            entry.update(previous_kg=a, mass_kg=b, band_deg=band, pre_rms_deg=rms)
            entry.update(
                recovery_time_s=_finite_or_none(lr.recovery_time_s),
                recovered=math.isfinite(lr.recovery_time_s),
                peak_dev_deg=lr.peak_dev_deg,
            )
        out.append(entry)
    return out
