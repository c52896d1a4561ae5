"""Tracking and effort metrics over a time window.

The paper reports steady-state errors. Our steady-state window, unless a caller says otherwise,
starts after the first period of the reference's fundamental, or halfway through the run if that
is earlier (:func:`steady_state_start_s`); it runs to the end of the trace.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "CommandHealth",
    "ErrorSplit",
    "chattering_index",
    "command_metrics",
    "control_effort",
    "du_sign_flips_per_s",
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


#: The regulator's sensitivity: a command change smaller than this moves no valve (V). The
#: ITV2030's is 0.2 % of its 5 V full scale.
VALVE_SENSITIVITY_V = 0.01


def du_sign_flips_per_s(u: ArrayLike, Ts: float, deadband_v: float = VALVE_SENSITIVITY_V) -> float:
    """Reversals of the command's direction per second (1/s), as the valve sees them.

    The command passes through a play (backlash) of half-width ``deadband_v`` -- what a
    regulator with that sensitivity follows -- and every reversal of the played command's
    direction counts. A relay at the Nyquist rate reverses every tick (200/s at 5 ms); dither
    smaller than the regulator's sensitivity, none. With ``deadband_v = 0`` this is the sign
    reversals of du (ticks with du = 0 neither count nor break a run).
    """
    a = _arr(u)
    if a.size < 3:
        return 0.0
    n = _play_reversals(a.tolist(), deadband_v)
    return n / ((a.size - 1) * Ts)


def _play_reversals(u: Sequence[float], h: float) -> int:
    out = u[0]
    direction = 0.0
    flips = 0
    for x in u[1:]:
        if x > out + h:
            nxt = x - h
        elif x < out - h:
            nxt = x + h
        else:
            continue
        if nxt == out:
            continue
        d = 1.0 if nxt > out else -1.0
        if direction != 0.0 and d != direction:
            flips += 1
        direction = d
        out = nxt
    return flips


def saturated_fraction(u_raw: ArrayLike, u_max: float | ArrayLike) -> float:
    """Fraction of ticks whose unclipped command exceeded ``u_max`` (V) in magnitude.

    ``u_max`` is one limit, or one per tick (the limit in force at each).
    """
    a = _arr(u_raw)
    return float(np.mean(np.abs(a) > np.asarray(u_max, dtype=float)))


def command_metrics(
    u: ArrayLike, u_raw: ArrayLike, u_max: float | ArrayLike, Ts: float
) -> dict[str, float]:
    """What the valves saw over a stretch of consecutive ticks: the command-health figures.

    Parameters
    ----------
    u, u_raw : array_like
        Applied and unclipped commands (V), one per tick, same length (>= 1).
    u_max : float or array_like
        The command limit in force (V): one value, or one per tick.
    Ts : float
        Sample time (s).

    Returns
    -------
    dict
        ``saturated_fraction`` (:func:`saturated_fraction`), ``chattering_v`` (mean |du| per
        tick, V: :func:`chattering_index`) and ``du_sign_flips_per_s`` (1/s:
        :func:`du_sign_flips_per_s`), the definitions :func:`summary` and
        :class:`CommandHealth` use.
    """
    ua = _arr(u)
    return {
        "saturated_fraction": saturated_fraction(u_raw, u_max),
        "chattering_v": chattering_index(ua),
        "du_sign_flips_per_s": du_sign_flips_per_s(ua, Ts),
    }


def summary(
    columns: Mapping[str, ArrayLike], Ts: float, start_s: float, u_max: float
) -> dict[str, float]:
    """All metrics of a trace's columns (``t``, ``e``, ``u``, ``u_raw``) from ``start_s`` on.

    Returns
    -------
    dict
        ``rmse_deg, max_abs_e_deg, iae_deg_s, effort_v, chattering_v`` (mean |du| per tick, V),
        ``du_sign_flips_per_s, saturated_fraction, window_start_s``.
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
        "du_sign_flips_per_s": du_sign_flips_per_s(u, Ts),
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


class CommandHealth:
    """What the valves see, over a sliding window of ticks: O(1) per tick, Python floats.

    Per tick :meth:`push` the applied command u (V) and whether it was saturated (the law asked
    for more than u_max). :meth:`snapshot` gives, over the last ``window`` ticks, the saturated
    fraction, the mean |du| per tick (V) and the command's reversals per second as a valve of
    sensitivity ``deadband_v`` sees them -- the definitions of :func:`saturated_fraction`,
    :func:`chattering_index` and :func:`du_sign_flips_per_s` over that window (the play's state
    carries over from before the window) -- and a ``level``: ``ok``, ``amber`` or ``red``
    against the thresholds below.

    Parameters
    ----------
    Ts : float
        Sample time (s).
    window : int
        Window length (ticks, >= 2).
    deadband_v : float
        The regulator's sensitivity (V) for counting reversals.

    Notes
    -----
    Amber from 5 % saturated, 0.1 V mean |du| per tick or 60 reversals per second; red from 25 %,
    0.5 V or 120/s. A proportional regulator such as the ITV2030 follows a few volts per second
    comfortably, and dither of a few tens of millivolts (the hardware preset reverses 10-35
    times per second through the 10 mV dead band on the twin) moves its spool by less than its
    own hysteresis; a 100 Hz relay (1-2 V per tick, every tick) wears it out.
    """

    AMBER: ClassVar[dict[str, float]] = {
        "saturated_fraction": 0.05,
        "mean_abs_du_v": 0.1,
        "du_flips_per_s": 60.0,
    }
    RED: ClassVar[dict[str, float]] = {
        "saturated_fraction": 0.25,
        "mean_abs_du_v": 0.5,
        "du_flips_per_s": 120.0,
    }

    __slots__ = (
        "Ts",
        "_du",
        "_flip",
        "_h",
        "_i",
        "_last_du_sign",
        "_n",
        "_play",
        "_sat",
        "_sum_du",
        "_sum_flip",
        "_sum_sat",
        "_u_prev",
        "window",
    )

    def __init__(
        self, Ts: float = 0.005, window: int = 400, deadband_v: float = VALVE_SENSITIVITY_V
    ) -> None:
        if window < 2:
            raise ValueError(f"window must be >= 2 ticks (got {window})")
        self._h = float(deadband_v)
        self.Ts = float(Ts)
        self.window = int(window)
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new run)."""
        n = self.window
        self._du = [0.0] * n
        self._sat = [0] * n
        self._flip = [0] * n
        self._i = 0
        self._n = 0
        self._sum_du = 0.0
        self._sum_sat = 0
        self._sum_flip = 0
        self._u_prev: float | None = None
        self._play: float | None = None
        self._last_du_sign = 0.0

    def push(self, u: float, saturated: bool) -> None:
        """Record one tick's applied command ``u`` (V)."""
        if not math.isfinite(u):
            u = 0.0
        up = self._u_prev
        du = 0.0 if up is None else u - up
        self._u_prev = u
        flip = 0
        out = self._play
        if out is None:
            self._play = u
        else:
            h = self._h
            nxt = u - h if u > out + h else (u + h if u < out - h else out)
            if nxt != out:
                sg = 1.0 if nxt > out else -1.0
                if self._last_du_sign != 0.0 and sg != self._last_du_sign:
                    flip = 1
                self._last_du_sign = sg
                self._play = nxt
        adu = abs(du)
        i = self._i
        self._sum_du += adu - self._du[i]
        self._sum_sat += int(saturated) - self._sat[i]
        self._sum_flip += flip - self._flip[i]
        self._du[i] = adu
        self._sat[i] = int(saturated)
        self._flip[i] = flip
        self._i = (i + 1) % self.window
        if self._n < self.window:
            self._n += 1

    def snapshot(self) -> dict[str, object]:
        """``window_s, saturated_fraction, mean_abs_du_v, du_flips_per_s, level``."""
        n = self._n
        if n == 0:
            sat = du = fl = 0.0
        else:
            sat = self._sum_sat / n
            du = max(0.0, self._sum_du) / n
            fl = self._sum_flip / (n * self.Ts)
        vals = {"saturated_fraction": sat, "mean_abs_du_v": du, "du_flips_per_s": fl}
        level = "ok"
        if any(vals[k] >= v for k, v in self.RED.items()):
            level = "red"
        elif any(vals[k] >= v for k, v in self.AMBER.items()):
            level = "amber"
        return {"window_s": n * self.Ts, **vals, "level": level}
