"""Tracking and effort metrics over a time window.

The paper reports steady-state errors. Our steady-state window, unless a caller says otherwise,
starts after the first period of the reference's fundamental, or halfway through the run if that
is earlier (:func:`steady_state_start_s`); it runs to the end of the trace.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "ErrorSplit",
    "chattering_index",
    "control_effort",
    "error_split",
    "iae",
    "max_abs",
    "rmse",
    "saturated_fraction",
    "steady_state_start_s",
    "summary",
    "window_mask",
]


def steady_state_start_s(duration_s: float, period_s: float) -> float:
    """Start of the steady-state window (s): ``min(period_s, duration_s / 2)``."""
    return min(period_s, duration_s / 2.0)


def window_mask(t: ArrayLike, start_s: float = 0.0, stop_s: float = math.inf) -> NDArray[np.bool_]:
    """Boolean mask of ``start_s <= t < stop_s`` (s)."""
    ta = np.asarray(t, dtype=float)
    return (ta >= start_s - 1e-12) & (ta < stop_s)


def _arr(x: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        raise ValueError("metric of an empty window")
    return a


def rmse(e: ArrayLike) -> float:
    """Root-mean-square of the error samples (deg)."""
    a = _arr(e)
    return float(np.sqrt(np.mean(a * a)))


def max_abs(e: ArrayLike) -> float:
    """Largest |e| (deg)."""
    return float(np.max(np.abs(_arr(e))))


def iae(e: ArrayLike, Ts: float) -> float:
    """Integral of |e| dt (deg s), rectangle rule with step Ts (s)."""
    return float(np.sum(np.abs(_arr(e))) * Ts)


def control_effort(u: ArrayLike) -> float:
    """RMS of the applied command (V)."""
    a = _arr(u)
    return float(np.sqrt(np.mean(a * a)))


def chattering_index(u: ArrayLike) -> float:
    """Mean |u_k - u_{k-1}| (V per tick); 0 for a single sample."""
    a = _arr(u)
    if a.size < 2:
        return 0.0
    return float(np.mean(np.abs(np.diff(a))))


def saturated_fraction(u_raw: ArrayLike, u_max: float) -> float:
    """Fraction of ticks whose unclipped command exceeded ``u_max`` (V) in magnitude."""
    a = _arr(u_raw)
    return float(np.mean(np.abs(a) > u_max))


def summary(
    columns: Mapping[str, ArrayLike], Ts: float, start_s: float, u_max: float
) -> dict[str, float]:
    """All metrics of a trace's columns (``t``, ``e``, ``u``, ``u_raw``) from ``start_s`` on.

    Returns
    -------
    dict
        ``rmse_deg, max_abs_e_deg, iae_deg_s, effort_v, chattering_v, saturated_fraction,
        window_start_s``.
    """
    m = window_mask(columns["t"], start_s)
    e = np.asarray(columns["e"], dtype=float)[m]
    u = np.asarray(columns["u"], dtype=float)[m]
    ur = np.asarray(columns["u_raw"], dtype=float)[m]
    return {
        "rmse_deg": rmse(e),
        "max_abs_e_deg": max_abs(e),
        "iae_deg_s": iae(e, Ts),
        "effort_v": control_effort(u),
        "chattering_v": chattering_index(u),
        "saturated_fraction": saturated_fraction(ur, u_max),
        "window_start_s": float(start_s),
    }


@dataclass(frozen=True)
class ErrorSplit:
    """A tracking error split into offset, the reference's frequencies, and the rest (deg).

    Attributes
    ----------
    offset_deg : float
        Mean of e over the window (deg): a static error, e.g. an uncompensated load.
    tracking_rms_deg : float
        RMS about its mean of the least-squares fit of e by a constant and sines and cosines at
        the reference's frequencies (deg): the part of the error that follows the reference
        (gain and phase error, a lag, hysteresis at the reversals).
    residual_rms_deg : float
        RMS of what is left (deg): chattering, noise, limit cycles, harmonics.
    """

    offset_deg: float
    tracking_rms_deg: float
    residual_rms_deg: float


def error_split(e: ArrayLike, t: ArrayLike, freqs_hz: Sequence[float]) -> ErrorSplit:
    """Split the error ``e`` (deg) at times ``t`` (s) by least squares.

    e is fitted by ``c0 + sum_i (a_i sin(2 pi f_i t) + b_i cos(2 pi f_i t))``. The offset is the
    mean of e (which is the fit's mean: the residual has zero mean), the tracking part the RMS of
    the fit about its mean, the residual the RMS of e minus the fit. The residual is orthogonal to
    the fit, so ``rmse(e)**2 = offset**2 + tracking**2 + residual**2`` exactly, over any window.

    Parameters
    ----------
    e, t : array_like
        Error (deg) and time (s) over the window, same length (at least ``2 len(freqs) + 2``).
    freqs_hz : sequence of float
        The reference's frequencies (Hz), each > 0.

    Raises
    ------
    ValueError
        For mismatched lengths, too few samples or a frequency that is not > 0.
    """
    ea = _arr(e)
    ta = np.asarray(t, dtype=float)
    if ta.shape != ea.shape:
        raise ValueError(f"e and t must have the same length (got {ea.size} and {ta.size})")
    fs = [float(f) for f in freqs_hz]
    if not fs or not all(math.isfinite(f) and f > 0.0 for f in fs):
        raise ValueError(f"freqs_hz must be frequencies > 0 Hz (got {list(freqs_hz)!r})")
    if ea.size < 2 * len(fs) + 2:
        raise ValueError(f"error_split needs at least {2 * len(fs) + 2} samples (got {ea.size})")
    cols = [np.ones_like(ta)]
    for f in fs:
        w = 2.0 * math.pi * f * ta
        cols += [np.sin(w), np.cos(w)]
    X = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(X, ea, rcond=None)
    fit = X @ coef
    resid = ea - fit
    mean = float(np.mean(ea))
    var = float(np.mean((fit - mean) ** 2))
    return ErrorSplit(
        offset_deg=mean,
        tracking_rms_deg=math.sqrt(var),
        residual_rms_deg=float(np.sqrt(np.mean(resid * resid))),
    )
