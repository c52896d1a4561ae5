"""The commissioning stages' estimators: pure functions on arrays of recorded ticks.

Each takes what a stage recorded, one value per tick (theta in deg, the applied command u in V,
times in s), and returns a dict of figures in the units its keys name. None holds a wall clock
or a plant; the stage drivers (:mod:`.drivers`) record, these compute, so the same figures come
from a live run, a recorded run or a simulation.

- :func:`link_figures`: packet rate, loss, jitter and round trip from per-packet arrival times,
  the rig's sequence counter and (optionally) round-trip samples.
- :func:`sensor_figures`: noise sigma, quantisation step and drift at rest; a stuck sensor (no
  change while the command moves).
- :func:`pulse_figures`: the sign of dtheta/du and the static gain from open-loop pulses of both
  signs around the command that holds the joint still (the bias).
- :func:`dead_time_figures`: the input delay in ticks and ms, and the static gain: the delay of
  a second-order joint through a zero-order hold that fits the pulses best.
- :func:`delay_lag_figures`: the transport delay and a first-order lag before the joint
  (delay, tau, K, wn, zeta by output-error least squares on an identification run), which a
  second-order model with a pure delay takes up together as more delay.
- :func:`identify_delayed`: ARX(2, 2) with that delay as the model's own input delay
  (:func:`pam_control.identify.fit_arx` on the input shifted by nk ticks), so b1 is not the delay
  folded into a negative coefficient.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter

from ..identify import ArxFit, fit_arx
from ..model import zoh

__all__ = [
    "dead_time_figures",
    "delay_lag_figures",
    "identify_delayed",
    "link_figures",
    "pulse_figures",
    "pulse_segments",
    "sensor_figures",
]


def _f(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array (got shape {a.shape})")
    return a


def link_figures(
    t_rx_s: ArrayLike, seq: ArrayLike, Ts: float, rtt_s: ArrayLike | None = None
) -> dict[str, Any]:
    """Packet rate, loss, jitter and round trip of a rig link over a stretch of holding.

    Parameters
    ----------
    t_rx_s : array_like
        Arrival time of each measurement packet received (s, any origin, non-decreasing).
    seq : array_like of int
        The rig's sequence counter carried by each packet (one per rig tick), same length.
    Ts : float
        The nominal tick (s).
    rtt_s : array_like or None
        Round-trip samples (s): command sent to its echo received; None when not measured.

    Returns
    -------
    dict
        ``received`` (packets), ``expected`` (the span of the counter), ``lost`` (missing
        counter values), ``loss_fraction``, ``duplicates``, ``out_of_order`` (packets whose
        counter is below the highest seen), ``rate_hz`` (received per second of arrival span),
        ``jitter_ms`` (standard deviation of the inter-arrival time), ``jitter_p99_ms`` (99th
        percentile of |inter-arrival - Ts|), ``rtt_p50_ms``, ``rtt_p99_ms`` (None without
        ``rtt_s``).

    Raises
    ------
    ValueError
        Fewer than 2 packets, or lengths that differ.
    """
    t = _f(t_rx_s, "t_rx_s")
    s = np.asarray(seq, dtype=np.int64)
    if s.shape != t.shape:
        raise ValueError(f"t_rx_s and seq must have the same length ({t.size} != {s.size})")
    if t.size < 2:
        raise ValueError(f"need at least 2 packets (got {t.size})")
    uniq = np.unique(s)
    expected = int(uniq[-1] - uniq[0] + 1)
    lost = expected - int(uniq.size)
    run_max = np.maximum.accumulate(s)
    out_of_order = int(np.sum(s[1:] < run_max[:-1]))
    dt = np.diff(t)
    span = float(t[-1] - t[0])
    out: dict[str, Any] = {
        "received": int(t.size),
        "expected": expected,
        "lost": lost,
        "loss_fraction": lost / expected,
        "duplicates": int(t.size - uniq.size),
        "out_of_order": out_of_order,
        "rate_hz": (t.size - 1) / span if span > 0.0 else math.inf,
        "jitter_ms": float(np.std(dt)) * 1e3,
        "jitter_p99_ms": float(np.percentile(np.abs(dt - Ts), 99)) * 1e3,
        "rtt_p50_ms": None,
        "rtt_p99_ms": None,
    }
    if rtt_s is not None:
        r = _f(rtt_s, "rtt_s")
        r = r[np.isfinite(r)]
        if r.size:
            out["rtt_p50_ms"] = float(np.percentile(r, 50)) * 1e3
            out["rtt_p99_ms"] = float(np.percentile(r, 99)) * 1e3
    return out


def _quantum(theta: NDArray[np.float64]) -> float:
    v = np.unique(theta)
    if v.size < 2:
        return 0.0
    d = np.diff(v)
    d = d[d > 1e-12]
    # The smallest gap between readings; a reading's float rounding makes gaps of one quantum
    # differ in the last digits, so the median of the gaps within 10 % of the smallest.
    m = float(d.min())
    return float(np.median(d[d <= 1.1 * m]))


def sensor_figures(
    theta: ArrayLike, u: ArrayLike, Ts: float, moving_v: float = 0.01
) -> dict[str, Any]:
    """Noise, quantisation and drift at rest, and whether the reading follows a moving command.

    The ticks where the command stays at its first value are the rest; the others (a small
    dither the stage adds) show whether the sensor responds at all.

    Parameters
    ----------
    theta : array_like
        The readings (deg), one per tick.
    u : array_like
        The commands applied (V), same length.
    Ts : float
        Sample time (s).
    moving_v : float
        The command counts as moving once it differs from its first value by this much (V).

    Returns
    -------
    dict
        ``noise_sigma_deg`` (the standard deviation of successive differences at rest over
        sqrt(2), so a slow settling or drift does not count: the noise with the quantisation's
        ``q / sqrt(12)`` in it), ``quant_step_deg`` (the smallest step
        between readings; 0 for a constant reading), ``drift_deg_per_s`` (the line's slope),
        ``distinct_readings``, ``rest_ticks``, ``command_ptp_v``, ``response_ptp_deg`` (the
        readings' peak-to-peak while the command moved) and ``stuck`` (True when the command
        moved by ``moving_v`` or more and the reading changed by no more than one quantum).

    Raises
    ------
    ValueError
        Fewer than 10 rest ticks, or lengths that differ.
    """
    th = _f(theta, "theta")
    ua = _f(u, "u")
    if ua.shape != th.shape:
        raise ValueError(f"theta and u must have the same length ({th.size} != {ua.size})")
    moving = np.abs(ua - ua[0]) >= moving_v
    rest = ~moving
    if int(rest.sum()) < 10:
        raise ValueError(f"need at least 10 ticks at rest (got {int(rest.sum())})")
    tr = np.flatnonzero(rest) * Ts
    yr = th[rest]
    slope = float(np.polyfit(tr, yr, 1)[0])
    # successive differences: a slow settling or drift cancels, white noise has var(diff) = 2 s^2
    dr = np.diff(yr)
    q = _quantum(th)
    ptp_u = float(np.ptp(ua))
    resp = float(np.ptp(th[moving])) if moving.any() else 0.0
    if moving.any():
        # the reading while moving against the rest: a live sensor's spread exceeds a quantum
        resp = max(resp, float(np.max(np.abs(th[moving] - np.mean(yr)))))
    stuck = bool(moving.any() and ptp_u >= moving_v and resp <= max(q, 1e-9) * 1.01)
    return {
        "noise_sigma_deg": float(np.std(dr) / math.sqrt(2.0)),
        "quant_step_deg": q,
        "drift_deg_per_s": slope,
        "distinct_readings": int(np.unique(th).size),
        "rest_ticks": int(rest.sum()),
        "command_ptp_v": ptp_u,
        "response_ptp_deg": resp,
        "stuck": stuck,
    }


def pulse_segments(u: ArrayLike, bias_v: float, tol_v: float = 1e-6) -> list[tuple[int, int]]:
    """The pulses of a command record: ``(start, stop)`` tick ranges where ``u != bias_v``.

    Parameters
    ----------
    u : array_like
        Commands (V), one per tick.
    bias_v : float
        The command between pulses (V).
    tol_v : float
        How far from the bias counts as a pulse (V).

    Returns
    -------
    list of (int, int)
        Half-open ranges, in order.
    """
    ua = _f(u, "u")
    on = np.abs(ua - bias_v) > tol_v
    edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(np.int8), [0]))))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def pulse_figures(
    theta: ArrayLike,
    u: ArrayLike,
    Ts: float,
    bias_v: float,
    base_ticks: int = 40,
    end_fraction: float = 0.25,
) -> dict[str, Any]:
    """Sign of dtheta/du and the static gain from open-loop pulses around the bias.

    For each pulse (:func:`pulse_segments`): the baseline is the mean reading over the
    ``base_ticks`` before it, the response the mean over its last ``end_fraction``; its gain is
    response minus baseline over the pulse's height (deg/V).

    Parameters
    ----------
    theta, u : array_like
        Readings (deg) and commands (V), one per tick.
    Ts : float
        Sample time (s).
    bias_v : float
        The command between pulses (V): the one that holds the joint still.
    base_ticks : int
        Ticks before a pulse averaged for its baseline (>= 1).
    end_fraction : float
        Last fraction of a pulse averaged for its response, in (0, 1].

    Returns
    -------
    dict
        ``sign`` (+1, -1, or 0 when the pulses disagree or none moved the joint),
        ``gains_deg_per_v`` (one per pulse), ``static_gain_deg_per_v`` (the mean of |gain| when
        the sign is clear, else NaN), ``pulses``, ``heights_v``, ``bias_v``,
        ``rest_drift_deg_per_s`` (the slope of the readings over the ticks at the bias before
        the first pulse) and ``consistent`` (every pulse gave the same sign).

    Raises
    ------
    ValueError
        No pulse in the record.
    """
    th = _f(theta, "theta")
    ua = _f(u, "u")
    segs = pulse_segments(ua, bias_v)
    if not segs:
        raise ValueError("no pulse in the record (u never leaves bias_v)")
    gains: list[float] = []
    heights: list[float] = []
    for a, b in segs:
        n = b - a
        lo = max(0, a - base_ticks)
        if a - lo < 1:
            continue
        base = float(np.mean(th[lo:a]))
        m = max(1, round(end_fraction * n))
        resp = float(np.mean(th[b - m : b]))
        h = float(np.mean(ua[a:b]) - bias_v)
        heights.append(h)
        gains.append((resp - base) / h)
    signs = {int(np.sign(g)) for g in gains if g != 0.0}
    consistent = len(signs) == 1
    sign = signs.pop() if consistent else 0
    a0 = segs[0][0]
    if a0 >= 3:
        drift = float(np.polyfit(np.arange(a0) * Ts, th[:a0], 1)[0])
    else:
        drift = math.nan
    return {
        "sign": sign,
        "consistent": consistent,
        "gains_deg_per_v": gains,
        "static_gain_deg_per_v": float(np.mean(np.abs(gains))) if sign else math.nan,
        "pulses": len(gains),
        "heights_v": heights,
        "bias_v": float(bias_v),
        "rest_drift_deg_per_s": drift,
    }


def _delayed(
    theta: NDArray[np.float64], u: NDArray[np.float64], nk: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Align so that ``u'[k]`` is the command that acts at ``y'[k+1]`` through nk dead ticks."""
    if nk == 0:
        return theta, u
    return theta[nk:], u[: u.size - nk]


def _edges(u: NDArray[np.float64], before: int, window: int) -> list[tuple[int, float]]:
    """Ticks where the command steps after ``before`` steady ticks, with ``window`` to follow."""
    out: list[tuple[int, float]] = []
    last = 0
    for a in range(1, u.size):
        du = float(u[a] - u[a - 1])
        if du == 0.0:
            continue
        if a - last >= before and a + 1 + window <= u.size:
            out.append((a, du))
        last = a
    return out


def _unit_step(K: float, wn: float, zeta: float, Ts: float, n: int, nk: int) -> NDArray[np.float64]:
    """theta at 1..n ticks after a unit step of u applied from tick 0, through nk dead ticks."""
    m = zoh(K, wn, zeta, Ts)
    s = np.asarray(lfilter([m.b[0], m.b[1]], [1.0, m.a[0], m.a[1]], np.ones(n)), dtype=float)
    if nk == 0:
        return s
    return np.concatenate((np.zeros(min(nk, n)), s[: max(0, n - nk)]))


def dead_time_figures(
    theta: ArrayLike,
    u: ArrayLike,
    Ts: float,
    max_ticks: int = 30,
    window_ticks: int = 80,
    before_ticks: int = 40,
) -> dict[str, Any]:
    """The input dead time: the delay that fits the start of every step response best.

    Each step of the command after ``before_ticks`` steady ticks is an edge; its response is the
    reading over the following ``window_ticks`` minus the mean over the ``before_ticks`` before
    it. All edges' responses are fitted together by the step response of a second-order joint
    ``K wn^2 / (s^2 + 2 zeta wn s + wn^2)`` through a zero-order hold with the input delayed
    nk ticks, scaled by each edge's height: (K, wn, zeta) by nonlinear least squares for each nk
    in [0, max_ticks]; the dead time is the nk with the smallest residual. Only the start of the
    responses: that is where the delay shows, and a short window keeps out the slow creep a
    muscle's hysteresis adds. Why the continuous form and not a free ARX numerator: a step
    response cannot tell b1 from b2, so a free (b1, b2) takes up the delay as a negative b1 and
    every nk fits alike; the hold's physics fixes the split and leaves the delay to nk.

    Parameters
    ----------
    theta, u : array_like
        Readings (deg) and commands (V), one per tick; ``theta[k]`` read before ``u[k]`` was
        applied.
    Ts : float
        Sample time (s).
    max_ticks : int
        The largest delay tried (ticks, >= 0).
    window_ticks : int
        Ticks of each response fitted (> max_ticks).
    before_ticks : int
        Steady ticks an edge needs before it, averaged for its baseline (>= 1).

    Returns
    -------
    dict
        ``dead_ticks``, ``dead_time_ms`` (``dead_ticks * Ts``), ``edges`` (how many were
        fitted), ``K_onset_deg_per_v``, ``wn_onset_rad_s``, ``zeta_onset`` (the fit at that
        delay: a local description of the responses' start, not the identified model),
        ``residual_deg`` (RMS residual per nk tried) and ``fit_rms_deg`` (at the chosen nk).

    Raises
    ------
    ValueError
        Lengths that differ, bad window settings, or no edge to fit.
    """
    th = _f(theta, "theta")
    ua = _f(u, "u")
    if ua.shape != th.shape:
        raise ValueError(f"theta and u must have the same length ({th.size} != {ua.size})")
    if isinstance(max_ticks, bool) or not (isinstance(max_ticks, int) and max_ticks >= 0):
        raise ValueError(f"max_ticks must be an integer >= 0 (got {max_ticks!r})")
    if not window_ticks > max_ticks:
        raise ValueError(f"window_ticks must be > max_ticks (got {window_ticks!r})")
    if before_ticks < 1:
        raise ValueError(f"before_ticks must be >= 1 (got {before_ticks!r})")
    edges = _edges(ua, before_ticks, window_ticks)
    if not edges:
        raise ValueError("no step of the command with a steady stretch before it to fit")
    W = window_ticks
    Y = np.concatenate(
        [th[a + 1 : a + 1 + W] - float(np.mean(th[a - before_ticks + 1 : a + 1])) for a, _ in edges]
    )
    H = np.array([du for _, du in edges])
    g = 0.0
    for a, du in edges:
        g += float(th[a + W] - np.mean(th[a - before_ticks + 1 : a + 1])) / du
    g = g / len(edges) if g != 0.0 else 25.0

    def fit(nk: int, p0: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        def res(p: NDArray[np.float64]) -> NDArray[np.float64]:
            s = _unit_step(float(p[0]), float(p[1]), float(p[2]), Ts, W, nk)
            return np.asarray(np.outer(H, s).ravel() - Y, dtype=float)

        lo, hi = ([-1e4, 0.2, 0.05], [1e4, 200.0, 5.0])
        sol = least_squares(res, np.clip(p0, lo, hi), bounds=(lo, hi), x_scale="jac")
        return sol.x, float(np.sqrt(np.mean(sol.fun**2)))

    resid: list[float] = []
    params: list[NDArray[np.float64]] = []
    p = np.array([g, 6.0, 0.7])
    for nk in range(max_ticks + 1):
        best = min((fit(nk, p0) for p0 in (p, np.array([g, 6.0, 0.7]))), key=lambda r: r[1])
        params.append(best[0])
        resid.append(best[1])
        p = best[0]
    nk = int(np.argmin(resid))
    K, wn, zeta = (float(v) for v in params[nk])
    return {
        "dead_ticks": nk,
        "dead_time_ms": nk * Ts * 1e3,
        "edges": len(edges),
        "K_onset_deg_per_v": K,
        "wn_onset_rad_s": wn,
        "zeta_onset": zeta,
        "residual_deg": resid,
        "fit_rms_deg": resid[nk],
    }


def _lagged_response(
    p: NDArray[np.float64], nk: int, u: NDArray[np.float64], Ts: float
) -> NDArray[np.float64]:
    """theta of ``K wn^2 / ((s^2 + 2 zeta wn s + wn^2)(tau s + 1))`` through a zero-order hold,
    the input delayed nk ticks, from rest; ``p = (K, wn, zeta, tau)``."""
    K, wn, zeta, tau = (float(v) for v in p)
    den = np.polymul([1.0, 2.0 * zeta * wn, wn * wn], [tau, 1.0])
    bd, ad, _ = cont2discrete(([K * wn * wn], den), Ts, method="zoh")
    x = np.concatenate((np.zeros(nk), u[: u.size - nk])) if nk else u
    return np.asarray(lfilter(np.ravel(bd), ad, x), dtype=float)


def delay_lag_figures(
    theta: ArrayLike,
    u: ArrayLike,
    Ts: float,
    max_ticks: int,
    bias_v: float = 0.0,
    max_lag_s: float = 0.3,
) -> dict[str, Any]:
    """The transport delay and a first-order lag, apart, from an identification run.

    A pressure regulator's lag before the joint shows to a second-order model with a pure
    input delay as more delay (and as a b1 of the wrong sign). Here the run is fitted as the
    output error of ``K wn^2 e^{-nk Ts s} / ((s^2 + 2 zeta wn s + wn^2)(tau s + 1))`` through a
    zero-order hold, simulated from rest on the whole record: (K, wn, zeta, tau) by nonlinear
    least squares for each delay nk in [0, max_ticks], from the largest down, each started
    from the last; the delay is the nk with the smallest residual. The readings' offset and a
    slow drift (a quadratic in time: the rest's drift, a muscle's creep) are projected out of
    the residual, so they do not pull on the dynamics. Why the whole PRBS and not the pulses:
    the lag and the delay differ only in how the response starts (t^3 against t^2), which a
    few pulses with a muscle's hysteresis do not tell apart; thousands of bit edges do.

    Parameters
    ----------
    theta, u : array_like
        Readings (deg) and commands (V), one per tick, starting at rest; ``theta[k]`` read
        before ``u[k]`` was applied.
    Ts : float
        Sample time (s).
    max_ticks : int
        The largest delay tried (ticks, >= 0): e.g. the pure-delay model's delay, which holds
        the transport delay and the lag together.
    bias_v : float
        The command at rest (V), subtracted from ``u``.
    max_lag_s : float
        The lag's upper bound (s, > 0).

    Returns
    -------
    dict
        ``delay_ticks``, ``delay_ms``, ``lag_ms`` (tau), ``K_deg_per_v``, ``wn_rad_s``,
        ``zeta`` (the fit with the lag: its own (wn, zeta), not a pure-delay model's),
        ``fit_rms_deg`` (the RMS residual at the chosen delay) and ``residual_deg`` (per delay
        tried, index = ticks).

    Raises
    ------
    ValueError
        Lengths that differ, a bad ``max_ticks`` or ``max_lag_s``, or a record shorter than
        ten times ``max_ticks + 1``.
    """
    th = _f(theta, "theta")
    ua = _f(u, "u") - bias_v
    if ua.shape != th.shape:
        raise ValueError(f"theta and u must have the same length ({th.size} != {ua.size})")
    if isinstance(max_ticks, bool) or not (isinstance(max_ticks, int) and max_ticks >= 0):
        raise ValueError(f"max_ticks must be an integer >= 0 (got {max_ticks!r})")
    if not max_lag_s > 0.0:
        raise ValueError(f"max_lag_s must be > 0 (got {max_lag_s!r})")
    if th.size < 10 * (max_ticks + 1):
        raise ValueError(f"the record is too short ({th.size} ticks) for {max_ticks} ticks")
    y = th - th[0]
    tt = np.linspace(-1.0, 1.0, y.size)
    Q, _ = np.linalg.qr(np.vstack([np.ones_like(tt), tt, tt * tt]).T)

    def fit(nk: int, p0: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        def res(p: NDArray[np.float64]) -> NDArray[np.float64]:
            e = _lagged_response(p, nk, ua, Ts) - y
            return np.asarray(e - Q @ (Q.T @ e), dtype=float)

        lo, hi = [-1e4, 0.2, 0.05, 1e-4], [1e4, 200.0, 5.0, max_lag_s]
        sol = least_squares(
            res, np.clip(p0, lo, hi), bounds=(lo, hi), x_scale=[10.0, 1.0, 0.1, 0.01]
        )
        return sol.x, float(np.sqrt(np.mean(sol.fun**2)))

    p = np.array([25.0, 6.0, 0.7, 0.002])
    resid: list[float] = [math.nan] * (max_ticks + 1)
    params: list[NDArray[np.float64]] = [p] * (max_ticks + 1)
    for nk in range(max_ticks, -1, -1):
        # less delay leaves more to the lag: start one tick's worth longer
        x, r = fit(nk, p + np.array([0.0, 0.0, 0.0, Ts]))
        resid[nk], params[nk] = r, x
        p = x
    nk = int(np.nanargmin(resid))
    K, wn, zeta, tau = (float(v) for v in params[nk])
    return {
        "delay_ticks": nk,
        "delay_ms": nk * Ts * 1e3,
        "lag_ms": tau * 1e3,
        "K_deg_per_v": K,
        "wn_rad_s": wn,
        "zeta": zeta,
        "fit_rms_deg": resid[nk],
        "residual_deg": resid,
    }


def identify_delayed(
    theta: ArrayLike,
    u: ArrayLike,
    Ts: float,
    nk: int,
    method: str = "oe",
    holdout_fraction: float = 0.25,
) -> ArxFit:
    """ARX(2, 2) with the input delayed ``nk`` ticks: the delay is the model's own parameter.

    Parameters
    ----------
    theta, u : array_like
        Readings (deg) and commands (V) of an identification run, one per tick.
    Ts : float
        Sample time (s).
    nk : int
        The dead time (ticks, >= 0), e.g. :func:`dead_time_figures`'s ``dead_ticks``.
    method : {"oe", "ls"}
        As :func:`pam_control.identify.fit_arx`.
    holdout_fraction : float
        As :func:`pam_control.identify.fit_arx`.

    Returns
    -------
    ArxFit
        The delay-free part (a, b, K, wn, zeta) with ``extra`` holding ``nk`` and
        ``dead_time_ms``.
    """
    if isinstance(nk, bool) or not isinstance(nk, int) or nk < 0:
        raise ValueError(f"nk must be an integer >= 0 (got {nk!r})")
    y, x = _delayed(_f(theta, "theta"), _f(u, "u"), nk)
    fit = fit_arx(y, x, 2, 2, Ts, holdout_fraction=holdout_fraction, method=method)
    fit.extra.update({"nk": nk, "dead_time_ms": nk * Ts * 1e3})
    return fit
