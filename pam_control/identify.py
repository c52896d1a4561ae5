"""System identification: excitation design and ARX(na, nb) least squares with standard errors.

This module turns input/output data of a rig -- run here on a simulated plant with a small
excitation around P0, or any :class:`~pam_control.simulate.Trace` (a trace CSV or a recorded run,
which the command ``pam-control identify`` in :mod:`pam_control.cli` reads) -- into the model the
controller is designed on (eq. 3 without p), with the paper's Table I presentation: coefficients
with +/- one standard error, the fit on held-out data, and the continuous equivalent (K, wn,
zeta). It raises ``ValueError`` for bad arguments or data and imports nothing above it.

Two least-squares criteria fit the same model ``A(q) y = B(q) u + c``:

``"ls"`` -- equation error (classical ARX, what the paper's reference [17] names): linear least
    squares of ``y_k`` on ``(-y_{k-1} .. -y_{k-na}, u_{k-1} .. u_{k-nb}, 1)``. Exact and with
    correct standard errors when the noise enters as white equation error (the ARX noise model).
    With white *measurement* noise (a potentiometer) the regressors are noisy and the estimate is
    biased -- at Ts = 5 ms badly, because ``y_k - 2 y_{k-1} + y_{k-2}`` of a slow joint is far
    below the pot's noise.
``"oe"`` -- output error (the default): least squares of ``y_k`` on the model's *simulated*
    output, which is the maximum-likelihood criterion for white measurement noise; minimised by
    Levenberg-Marquardt (MINPACK's, through :func:`scipy.optimize.least_squares`, with the exact
    Jacobian) from the best of a small grid of stable starts, standard errors from the
    Gauss-Newton information ``sigma^2 (J^T J)^-1``. The simulations and the Jacobian's
    sensitivities are linear filters (:func:`scipy.signal.lfilter`).

The +/- are conditional on the model structure: when the rig is not exactly ARX(na, nb) (the
physics twin is not: it has hysteresis, friction and flow-limited valves) the residual is coloured
and the stated uncertainty understates the real one. The split of the input weight between b1
and b2 needs a broadband input (the default PRBS): with a smooth multisine, u_{k-1} and u_{k-2}
are nearly collinear and rate-independent hysteresis, a phase lag at every frequency, is fitted
as a zero (b1 < 0 on the twin). b1 multiplies ``u_{k-1}`` in the regression
(the command applied during [k-1, k) Ts), i.e. ``u_k`` in the paper's one-step form.
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.signal import lfilter, lfiltic, max_len_seq

from .controllers.design import design_problems
from .model import ArxModel, continuous, zoh
from .plants.base import Plant
from .simulate import Trace
from .valves import U_MAX_V, valve_voltages

__all__ = [
    "EXCITATIONS",
    "METHODS",
    "ArxFit",
    "design_excitation",
    "fit_arx",
    "identify_plant",
    "identify_trace",
    "law_candidates",
    "run_excitation",
    "simulate_arx",
    "zoh_b_std",
]

EXCITATIONS = ("prbs", "multisine")
METHODS = ("oe", "ls")

#: Feedback taps (1-based) of maximum-length LFSRs, by register length.
_LFSR_TAPS: dict[int, tuple[int, ...]] = {
    5: (5, 3),
    6: (6, 5),
    7: (7, 6),
    8: (8, 6, 5, 4),
    9: (9, 5),
    10: (10, 7),
    11: (11, 9),
    12: (12, 11, 10, 4),
    13: (13, 12, 11, 8),
    14: (14, 13, 12, 2),
    15: (15, 14),
    16: (16, 15, 13, 4),
    17: (17, 14),
    18: (18, 11),
}


# -- excitation ----------------------------------------------------------------------------------
def design_excitation(
    kind: str,
    n: int,
    amplitude_v: float,
    seed: int | None = 0,
    Ts: float = 0.005,
    clock_s: float = 0.05,
    band_hz: tuple[float, float] = (0.05, 4.0),
) -> NDArray[np.float64]:
    """An input signal for identification around P0 (zero mean, ``|u| <= amplitude_v``).

    Parameters
    ----------
    kind : {"prbs", "multisine"}
        ``prbs``: a maximum-length pseudo-random binary sequence of +/- ``amplitude_v``, each bit
        held ``clock_s`` (rounded to whole ticks), its register started from a state drawn from
        ``seed``. ``multisine``: the sum of equal-amplitude sines on the harmonics of
        ``1 / (n Ts)`` within ``band_hz``, random phases from ``seed`` (best crest factor of 20
        draws), scaled to a peak of ``amplitude_v``.
    n : int
        Number of ticks (>= 16).
    amplitude_v : float
        Peak command (V), in (0, 2]; keep it small so the valves stay linear.
    seed : int or None
        Seed of the register state / phases.
    Ts : float
        Sample time (s).
    clock_s : float
        PRBS bit time (s), >= Ts. A bit time of several ticks puts the power where a slow joint
        responds (below ~0.44 / clock_s Hz).
    band_hz : tuple of float
        Multisine band (Hz).

    Returns
    -------
    ndarray
        ``n`` commands in volts.

    Raises
    ------
    ValueError
        For an unknown kind or an out-of-range argument (the message names it).
    """
    if kind not in EXCITATIONS:
        raise ValueError(f"excitation must be one of {', '.join(EXCITATIONS)} (got {kind!r})")
    if not (isinstance(n, int) and n >= 16):
        raise ValueError(f"n must be an integer >= 16 ticks (got {n!r})")
    if not (math.isfinite(amplitude_v) and 0.0 < amplitude_v <= U_MAX_V):
        raise ValueError(f"amplitude_v must be in (0, {U_MAX_V}] V (got {amplitude_v})")
    if not (math.isfinite(Ts) and Ts > 0.0):
        raise ValueError(f"Ts must be > 0 s (got {Ts})")
    rng = np.random.default_rng(seed)
    if kind == "prbs":
        if not (math.isfinite(clock_s) and clock_s >= Ts):
            raise ValueError(f"clock_s must be >= Ts = {Ts} s (got {clock_s})")
        clock = max(1, round(clock_s / Ts))
        n_bits = -(-n // clock)
        nreg = min(max(5, math.ceil(math.log2(n_bits + 1))), max(_LFSR_TAPS))
        bits = _mls(nreg, n_bits, int(rng.integers(1, 2**nreg)))
        u = np.repeat(2.0 * bits - 1.0, clock)[:n]
        return amplitude_v * u
    lo, hi = band_hz
    f0 = 1.0 / (n * Ts)
    if not (0.0 < lo < hi and hi < 0.5 / Ts):
        raise ValueError(f"band_hz must satisfy 0 < lo < hi < {0.5 / Ts} Hz (got {band_hz})")
    harmonics = np.arange(max(1, math.ceil(lo / f0)), math.floor(hi / f0) + 1)
    if harmonics.size == 0:
        raise ValueError(f"no harmonic of {f0:.4g} Hz within band_hz {band_hz}: run longer")
    t = np.arange(n) * Ts
    best: NDArray[np.float64] | None = None
    best_crest = math.inf
    for _ in range(20):
        ph = rng.uniform(0.0, 2.0 * math.pi, harmonics.size)
        x = np.sin(2.0 * math.pi * f0 * np.outer(t, harmonics) + ph).sum(axis=1)
        crest = float(np.max(np.abs(x)) / np.sqrt(np.mean(x * x)))
        if crest < best_crest:
            best, best_crest = x, crest
    assert best is not None
    return amplitude_v * best / float(np.max(np.abs(best)))


def _mls(nreg: int, length: int, state: int) -> NDArray[np.float64]:
    """``length`` bits (0/1) of the maximum-length sequence of an ``nreg``-bit Fibonacci LFSR.

    Bit ``i`` of the register is ``(state >> i) & 1``; each tick outputs bit 0, shifts right and
    puts the XOR of the taps ``t`` of :data:`_LFSR_TAPS` (bit ``nreg - t``) in at the top. That is
    :func:`scipy.signal.max_len_seq` with the taps given as offsets ``nreg - t`` from the output
    bit (tap ``nreg`` is the output bit itself, which scipy always includes).
    """
    offsets = [nreg - t for t in _LFSR_TAPS[nreg] if t != nreg]
    bits = [(state >> i) & 1 for i in range(nreg)]
    seq, _ = max_len_seq(nreg, state=bits, length=length, taps=offsets)
    return seq.astype(np.float64)


def run_excitation(plant: Plant, u: ArrayLike) -> Trace:
    """Apply the open-loop command sequence ``u`` (V) to ``plant``, one value per tick.

    The plant is not reset (reset it first for a run from rest). Returns a trace in the contract's
    columns: ``theta`` the reading, ``u`` and ``u_raw`` the command, ``u1, u2`` eq. (2);
    ``ref, e, s, p_hat`` are NaN (no controller).
    """
    ua = np.asarray(u, dtype=float)
    if ua.ndim != 1 or not np.all(np.isfinite(ua)):
        raise ValueError("u must be a 1-D array of finite volts")
    n = ua.size
    theta = np.empty(n)
    p_true = np.empty(n)
    load = np.empty(n)
    u1 = np.empty(n)
    u2 = np.empty(n)
    for k, uk in enumerate(ua.tolist()):
        theta[k] = plant.read()
        p_true[k] = plant.p_true
        load[k] = plant.load_kg
        plant.write(uk)
        u1[k], u2[k] = valve_voltages(uk)
    Ts = plant.Ts
    nan = np.full(n, np.nan)
    cols: dict[str, NDArray[Any]] = {
        "k": np.arange(n, dtype=np.int64),
        "t": np.arange(n) * Ts,
        "ref": nan,
        "theta": theta,
        "e": nan.copy(),
        "s": nan.copy(),
        "p_hat": nan.copy(),
        "u_raw": ua.copy(),
        "u": ua.copy(),
        "u1": u1,
        "u2": u2,
        "load_kg": load,
        "p_true": p_true,
    }
    return Trace(cols, Ts, {"plant": plant.name, "excitation": "open loop"})


# -- the fit -------------------------------------------------------------------------------------
@dataclass
class ArxFit:
    """An identified ARX(na, nb) model with one-standard-error bounds.

    Attributes
    ----------
    a, b : list of float
        ``(a1..a_na)``, ``(b1..b_nb)`` (b in deg/V).
    a_std, b_std : list of float
        Their standard errors.
    K, wn, zeta : float or None
        Continuous equivalent (deg/V, rad/s, -); None when the model has none (na != 2, or a
        pole on the negative real axis).
    K_std, wn_std, zeta_std : float or None
        First-order (delta-method) standard errors of K, wn, zeta.
    fit_percent : float
        ``100 (1 - |y - y_sim| / |y - mean y|)`` on the held-out data, simulated from the
        measured initial samples; on the estimation data when there is no hold-out.
    Ts : float
        Sample time (s).
    n_samples : int
        Samples used (estimation + hold-out).
    method : str
        ``"oe"`` or ``"ls"``.
    offset_deg : float
        Estimated constant ``c`` of the equation (deg per tick; a load or bias).
    sigma_deg : float
        Residual standard deviation on the estimation data (deg).
    n_estimation : int
        Samples in the estimation part.
    """

    a: list[float]
    b: list[float]
    a_std: list[float]
    b_std: list[float]
    K: float | None
    wn: float | None
    zeta: float | None
    fit_percent: float
    Ts: float
    n_samples: int
    method: str = "oe"
    offset_deg: float = 0.0
    sigma_deg: float = 0.0
    n_estimation: int = 0
    K_std: float | None = None
    wn_std: float | None = None
    zeta_std: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def model(self) -> ArxModel:
        """The identified model as an :class:`~pam_control.model.ArxModel`."""
        return ArxModel(a=tuple(self.a), b=tuple(self.b), Ts=self.Ts)

    @property
    def a2_positive(self) -> bool:
        """True when na >= 2 and a2 > 0 (the sign Table I should have had)."""
        return len(self.a) >= 2 and self.a[1] > 0.0

    def to_dict(self) -> dict[str, Any]:
        """The contract's JSON keys (``a, b, a_std, b_std, K, wn, zeta, fit_percent, Ts,
        n_samples``) followed by the diagnostics."""
        return {
            "a": list(self.a),
            "b": list(self.b),
            "a_std": list(self.a_std),
            "b_std": list(self.b_std),
            "K": self.K,
            "wn": self.wn,
            "zeta": self.zeta,
            "fit_percent": self.fit_percent,
            "Ts": self.Ts,
            "n_samples": self.n_samples,
            "K_std": self.K_std,
            "wn_std": self.wn_std,
            "zeta_std": self.zeta_std,
            "method": self.method,
            "offset_deg": self.offset_deg,
            "sigma_deg": self.sigma_deg,
            "n_estimation": self.n_estimation,
            **self.extra,
        }

    def format(self) -> str:
        """A readable summary, Table I style."""
        lines = [
            f"ARX({len(self.a)}, {len(self.b)}) by {_METHOD_NAMES[self.method]}, "
            f"Ts = {self.Ts:g} s, {self.n_samples} samples "
            f"({self.n_estimation} estimation, {self.n_samples - self.n_estimation} hold-out)"
        ]
        for i, (v, s) in enumerate(zip(self.a, self.a_std, strict=True), start=1):
            lines.append(f"  a{i} = {v:+.5f} ± {s:.5f}")
        for i, (v, s) in enumerate(zip(self.b, self.b_std, strict=True), start=1):
            lines.append(f"  b{i} = {v:+.5f} ± {s:.5f}")
        if self.K is not None and self.wn is not None and self.zeta is not None:
            lines.append(
                f"  K = {self.K:.3f} ± {_fmt_std(self.K_std)} deg/V, "
                f"wn = {self.wn:.3f} ± {_fmt_std(self.wn_std)} rad/s, "
                f"zeta = {self.zeta:.3f} ± {_fmt_std(self.zeta_std)}"
            )
        else:
            dc = self.model.dc_gain()
            lines.append(f"  K = {dc:.3f} deg/V (no continuous second-order equivalent)")
        lines.append(
            f"  fit = {self.fit_percent:.1f} % (simulation, held-out data); "
            f"residual sigma = {self.sigma_deg:.4f} deg; offset = {self.offset_deg:+.5f} deg"
        )
        return "\n".join(lines)


_METHOD_NAMES = {"oe": "output-error least squares", "ls": "equation-error least squares"}


def _fmt_std(v: float | None) -> str:
    return "nan" if v is None or not math.isfinite(v) else f"{v:.3f}"


def simulate_arx(
    a: Sequence[float] | NDArray[np.float64],
    b: Sequence[float] | NDArray[np.float64],
    u: ArrayLike,
    y_init: ArrayLike,
    offset: float = 0.0,
) -> NDArray[np.float64]:
    """Simulate ``y_k = -sum a_i y_{k-i} + sum b_j u_{k-j} + offset`` (deg), free run.

    Parameters
    ----------
    a, b : sequence of float
        Coefficients; ``b1`` multiplies ``u_{k-1}``.
    u : array_like
        Input (V), one per tick.
    y_init : array_like
        The first ``max(na, nb)`` outputs (deg), taken as given.
    offset : float
        Constant term (deg).

    Returns
    -------
    ndarray
        The simulated output, same length as ``u``.
    """
    ua = np.asarray(u, dtype=float)
    A = np.concatenate(([1.0], np.asarray(a, dtype=float)))
    B = np.asarray(b, dtype=float)
    n0 = max(A.size - 1, B.size)
    y = np.empty(ua.size)
    yi = np.asarray(y_init, dtype=float)
    y[:n0] = yi[:n0]
    if ua.size <= n0:
        return y
    # The forced part x_k = sum b_j u_{k-j} + offset, then y = x / A(q) from the given outputs
    # (lfiltic turns the last na of them, newest first, into the filter's state).
    x = lfilter(np.concatenate(([0.0], B)), [1.0], ua)[n0:] + offset
    zi = lfiltic([1.0], A, y[n0 - 1 :: -1][: A.size - 1])
    y[n0:] = lfilter([1.0], A, x, zi=zi)[0]
    return y


def _filter_ar(a: NDArray[np.float64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``w = x / A(q)``: ``w_k = x_k - sum a_i w_{k-i}``, zero initial state."""
    return np.asarray(lfilter([1.0], np.concatenate(([1.0], a)), x), dtype=np.float64)


def _stable(a: NDArray[np.float64], margin: float = 0.9995) -> bool:
    return bool(np.all(np.abs(np.roots(np.concatenate(([1.0], a)))) < margin))


class _OE:
    """Output-error problem on one data segment.

    Parameters are ``theta = (a_1..a_na, b_1..b_nb, c, y_0..y_{n0-1})``: the initial outputs are
    estimated too, since starting the simulation from noisy measured samples puts a transient of
    the size of the noise divided by Ts (a velocity) into the whole record.
    """

    def __init__(self, y: NDArray[np.float64], u: NDArray[np.float64], na: int, nb: int) -> None:
        self.y, self.u, self.na, self.nb = y, u, na, nb
        self.n0 = max(na, nb)
        n = y.size
        self.mask = np.zeros(n)
        self.mask[self.n0 :] = 1.0
        self.ushift = [
            np.concatenate((np.zeros(j + 1), u[: n - j - 1])) * self.mask for j in range(nb)
        ]
        self.zeros = np.zeros(n)

    def simulate(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        na, nb = self.na, self.nb
        return simulate_arx(
            theta[:na], theta[na : na + nb], self.u, theta[na + nb + 1 :], theta[na + nb]
        )

    def residual_jac(
        self, theta: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        na, nb = self.na, self.nb
        a = theta[:na]
        ys = self.simulate(theta)
        r = self.y - ys
        n = ys.size
        # dys/da_i = -(1/A) ys_{k-i}; dys/db_j = (1/A) u_{k-j}; dys/dc = (1/A) 1 (for k >= n0,
        # zero before); dys/dy0_m = the free response to a unit initial value at m.
        cols = []
        for i in range(na):
            x = np.concatenate((np.zeros(i + 1), ys[: n - i - 1])) * self.mask
            cols.append(-_filter_ar(a, x))
        for j in range(nb):
            cols.append(_filter_ar(a, self.ushift[j]))
        cols.append(_filter_ar(a, self.mask))
        cols.extend(self._free(a))
        return r, np.column_stack(cols)

    def _free(self, a: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        out = []
        for m in range(self.n0):
            e = np.zeros(self.n0)
            e[m] = 1.0
            out.append(simulate_arx(a, [0.0], self.zeros, e))
        return out

    def linear_given_a(self, a: NDArray[np.float64]) -> NDArray[np.float64]:
        """Best (b, c, y0) for fixed A (the output is linear in them): linear least squares."""
        cols = [_filter_ar(a, us) for us in self.ushift]
        cols.append(_filter_ar(a, self.mask))
        cols.extend(self._free(a))
        X = np.column_stack(cols)
        rest, *_ = np.linalg.lstsq(X, self.y, rcond=None)
        return np.concatenate((a, rest))


def _starts(na: int, Ts: float) -> list[NDArray[np.float64]]:
    """Stable A polynomials to start from: second-order pairs for na = 2, real poles otherwise."""
    out = []
    if na == 2:
        for wn in (1.0, 3.0, 6.0, 12.0, 30.0):
            for zeta in (0.3, 0.7, 1.2):
                root = cmath.sqrt(zeta * zeta - 1.0)
                z1 = cmath.exp(wn * (-zeta + root) * Ts)
                z2 = cmath.exp(wn * (-zeta - root) * Ts)
                out.append(np.array([-(z1 + z2).real, (z1 * z2).real]))
    else:
        for tau in (0.01, 0.03, 0.1, 0.3, 1.0):
            p = math.exp(-Ts / tau)
            out.append(np.poly(np.full(na, p))[1:].real)
    return out


def _fit_oe(
    y: NDArray[np.float64], u: NDArray[np.float64], na: int, nb: int, Ts: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    prob = _OE(y, u, na, nb)
    starts = _starts(na, Ts)
    ls_a = _fit_ls(y, u, na, nb)[0][:na]
    if _stable(ls_a):
        starts.append(ls_a)
    scored = []
    for a in starts:
        th = prob.linear_given_a(a)
        r = y - prob.simulate(th)
        scored.append((float(r @ r), th))
    scored.sort(key=lambda t: t[0])
    best_th, best_cost = scored[0][1], math.inf
    for _, th in scored[:3]:
        th2, cost = _minimise_oe(prob, th)
        if cost < best_cost:
            best_th, best_cost = th2, cost
    r, J = prob.residual_jac(best_th)
    dof = max(1, r.size - best_th.size)
    sigma2 = float(r @ r) / dof
    cov = np.asarray(sigma2 * np.linalg.pinv(J.T @ J), dtype=np.float64)
    n_model = na + nb + 1
    return best_th[:n_model], cov[:n_model, :n_model], math.sqrt(sigma2)


#: Residual (deg) returned for a trial step whose A(q) is not stable: the minimiser then sees a
#: cost far above any real one and shortens the step, as for any failed step.
_UNSTABLE_RESIDUAL_DEG = 1e10


def _minimise_oe(prob: _OE, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Levenberg-Marquardt on the output error from ``theta``: (the minimum, its cost in deg^2).

    MINPACK's ``lmder`` through :func:`scipy.optimize.least_squares` with the exact Jacobian of
    :meth:`_OE.residual_jac` and its column scaling (``x_scale="jac"``). A step to an unstable
    A(q) (poles beyond radius 0.9995) is refused; the simulation would diverge.
    """
    na = prob.na
    unstable = np.full(prob.y.size, _UNSTABLE_RESIDUAL_DEG)

    def fun(th: NDArray[np.float64]) -> NDArray[np.float64]:
        if not _stable(th[:na]):
            return unstable
        return prob.simulate(th) - prob.y

    def jac(th: NDArray[np.float64]) -> NDArray[np.float64]:
        return prob.residual_jac(th)[1]

    res = least_squares(
        fun, theta, jac=jac, method="lm", x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10
    )
    r = np.asarray(res.fun, dtype=np.float64)
    return np.asarray(res.x, dtype=np.float64), float(r @ r)


def _fit_ls(
    y: NDArray[np.float64], u: NDArray[np.float64], na: int, nb: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    n0 = max(na, nb)
    n = y.size
    cols = [-y[n0 - i : n - i] for i in range(1, na + 1)]
    cols += [u[n0 - j : n - j] for j in range(1, nb + 1)]
    cols.append(np.ones(n - n0))
    Phi = np.column_stack(cols)
    Y = y[n0:]
    theta, *_ = np.linalg.lstsq(Phi, Y, rcond=None)
    r = Y - Phi @ theta
    dof = max(1, r.size - theta.size)
    sigma2 = float(r @ r) / dof
    cov = np.asarray(sigma2 * np.linalg.pinv(Phi.T @ Phi), dtype=np.float64)
    return np.asarray(theta, dtype=np.float64), cov, math.sqrt(sigma2)


def _continuous_with_std(
    a: NDArray[np.float64], b: NDArray[np.float64], cov: NDArray[np.float64], Ts: float
) -> tuple[tuple[float | None, ...], tuple[float | None, ...]]:
    """(K, wn, zeta) and their delta-method standard errors; Nones where undefined."""
    na = a.size

    def cont(th: NDArray[np.float64]) -> NDArray[np.float64]:
        m = ArxModel(a=tuple(th[:na]), b=tuple(th[na:]), Ts=Ts)
        return np.array(continuous(m))

    th = np.concatenate((a, b))
    try:
        if na != 2:
            raise ValueError("na != 2")
        c0 = cont(th)
    except (ValueError, ZeroDivisionError):
        return (None, None, None), (None, None, None)
    if not np.all(np.isfinite(c0)):
        return (None, None, None), (None, None, None)
    G = np.empty((3, th.size))
    for i in range(th.size):
        h = 1e-7 * max(1.0, abs(th[i]))
        tp = th.copy()
        tm = th.copy()
        tp[i] += h
        tm[i] -= h
        try:
            G[:, i] = (cont(tp) - cont(tm)) / (2 * h)
        except (ValueError, ZeroDivisionError):
            G[:, i] = np.nan
    C = G @ cov[: th.size, : th.size] @ G.T
    std = tuple(float(math.sqrt(v)) if math.isfinite(v) and v >= 0 else None for v in np.diag(C))
    return tuple(float(v) for v in c0), std


def fit_arx(
    y: ArrayLike,
    u: ArrayLike,
    na: int = 2,
    nb: int = 2,
    Ts: float = 0.005,
    holdout_fraction: float = 0.25,
    method: str = "oe",
) -> ArxFit:
    """Least-squares ARX(na, nb) fit of output ``y`` (deg) to input ``u`` (V).

    Parameters
    ----------
    y, u : array_like
        Equal-length 1-D arrays: the angle and the command applied during the following tick.
    na, nb : int
        Model orders, in [1, 8].
    Ts : float
        Sample time (s).
    holdout_fraction : float
        Last fraction of the data held out for the fit %, in [0, 0.9].
    method : {"oe", "ls"}
        Output-error (default) or equation-error least squares (see the module docstring).

    Returns
    -------
    ArxFit

    Raises
    ------
    ValueError
        For bad orders, lengths or values (the message names the argument).

    Examples
    --------
    >>> import numpy as np
    >>> from pam_control.model import PAPER_MODEL
    >>> u = design_excitation("prbs", 4000, 0.3, seed=1)
    >>> y = simulate_arx(PAPER_MODEL.a, PAPER_MODEL.b, u, [0.0, 0.0])
    >>> fit = fit_arx(y, u, method="ls")
    >>> round(fit.K, 2), round(fit.wn, 2), round(fit.zeta, 3)  # Table I's rounded coefficients
    (27.78, 6.07, 0.714)
    """
    for name, v in (("na", na), ("nb", nb)):
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 8:
            raise ValueError(f"{name} must be an integer in [1, 8] (got {v!r})")
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)} (got {method!r})")
    if not (math.isfinite(holdout_fraction) and 0.0 <= holdout_fraction <= 0.9):
        raise ValueError(f"holdout_fraction must be in [0, 0.9] (got {holdout_fraction})")
    if not (math.isfinite(Ts) and Ts > 0.0):
        raise ValueError(f"Ts must be > 0 s (got {Ts})")
    ya = np.asarray(y, dtype=float)
    ua = np.asarray(u, dtype=float)
    if ya.ndim != 1 or ua.shape != ya.shape:
        raise ValueError(f"y and u must be 1-D arrays of equal length (got {ya.shape}, {ua.shape})")
    if not (np.all(np.isfinite(ya)) and np.all(np.isfinite(ua))):
        raise ValueError("y and u must be finite (no NaN/inf samples)")
    n = ya.size
    n_est = n - round(holdout_fraction * n)
    n_par = na + nb + 1
    n_hold = n - n_est
    if n_est < 10 * n_par + max(na, nb) or (n_hold > 0 and n_hold < 10 + max(na, nb)):
        raise ValueError(f"too few samples ({n}) for ARX({na}, {nb}) with this hold-out")
    if float(np.ptp(ua[:n_est])) == 0.0:
        raise ValueError("u is constant over the estimation data: nothing to identify")
    y_est, u_est = ya[:n_est], ua[:n_est]
    if method == "ls":
        theta, cov, sigma = _fit_ls(y_est, u_est, na, nb)
    else:
        theta, cov, sigma = _fit_oe(y_est, u_est, na, nb, Ts)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    a = theta[:na]
    b = theta[na : na + nb]
    offset = float(theta[-1])
    (K, wn, zeta), (K_s, wn_s, zeta_s) = _continuous_with_std(a, b, cov, Ts)
    if n - n_est > 0:
        yv, uv = ya[n_est:], ua[n_est:]
    else:
        yv, uv = y_est, u_est
    ysim = _simulate_best_start(a, b, offset, uv, yv)
    err = float(np.linalg.norm(yv - ysim))
    den = float(np.linalg.norm(yv - np.mean(yv)))
    fit = 100.0 * (1.0 - err / den) if den > 0 else float("nan")
    return ArxFit(
        a=[float(v) for v in a],
        b=[float(v) for v in b],
        a_std=[float(v) for v in std[:na]],
        b_std=[float(v) for v in std[na : na + nb]],
        K=K,
        wn=wn,
        zeta=zeta,
        fit_percent=float(fit),
        Ts=float(Ts),
        n_samples=int(n),
        method=method,
        offset_deg=offset,
        sigma_deg=float(sigma),
        n_estimation=int(n_est),
        K_std=K_s,
        wn_std=wn_s,
        zeta_std=zeta_s,
    )


def _simulate_best_start(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    offset: float,
    u: NDArray[np.float64],
    y: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Free-run simulation of the model on ``u`` from the initial outputs that fit ``y`` best."""
    prob = _OE(y, u, a.size, b.size)
    theta = np.concatenate((a, b, [offset], np.zeros(prob.n0)))
    forced = prob.simulate(theta)
    free = np.column_stack(prob._free(a))
    y0, *_ = np.linalg.lstsq(free, y - forced, rcond=None)
    return forced + free @ y0


def identify_trace(
    trace: Trace,
    na: int = 2,
    nb: int = 2,
    holdout_fraction: float = 0.25,
    method: str = "oe",
) -> ArxFit:
    """Fit a trace: its ``u`` column as input, ``theta`` as output, its ``Ts``.

    Rows with a non-finite ``u`` or ``theta`` are not allowed (the fit needs a contiguous record).
    Closed-loop data (a controller in the loop) bias both methods when the noise feeds back.
    """
    return fit_arx(
        trace["theta"],
        trace["u"],
        na,
        nb,
        trace.Ts,
        holdout_fraction=holdout_fraction,
        method=method,
    )


def identify_plant(
    plant: Plant,
    excitation: str = "prbs",
    duration_s: float = 60.0,
    amplitude_v: float = 0.3,
    seed: int | None = 0,
    na: int = 2,
    nb: int = 2,
    holdout_fraction: float = 0.25,
    method: str = "oe",
    settle_s: float = 1.0,
) -> tuple[ArxFit, Trace]:
    """Reset ``plant``, hold it ``settle_s`` at P0, excite it open loop and fit.

    Returns
    -------
    (ArxFit, Trace)
        The fit and the excitation run (without the settling ticks).
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be > 0 s (got {duration_s})")
    if not (math.isfinite(settle_s) and settle_s >= 0.0):
        raise ValueError(f"settle_s must be >= 0 s (got {settle_s})")
    plant.reset()
    for _ in range(round(settle_s / plant.Ts)):
        plant.read()
        plant.hold()
    n = round(duration_s / plant.Ts)
    u = design_excitation(excitation, n, amplitude_v, seed, plant.Ts)
    trace = run_excitation(plant, u)
    fit = identify_trace(trace, na, nb, holdout_fraction, method)
    fit.extra.update({"excitation": excitation, "amplitude_v": amplitude_v, "plant": plant.name})
    return fit, trace


# -- models for the law --------------------------------------------------------------------------
def zoh_b_std(fit: ArxFit) -> list[float] | None:
    """Standard errors of ``zoh(K, wn, zeta).b`` (deg/V), propagated from those of K, wn, zeta.

    First order (central differences), the correlations of K, wn, zeta ignored; None when the
    fit has no standard errors of its continuous equivalent.
    """
    stds = (fit.K_std, fit.wn_std, fit.zeta_std)
    if fit.K is None or fit.wn is None or fit.zeta is None or any(v is None for v in stds):
        return None
    x0 = [fit.K, fit.wn, fit.zeta]
    var = [0.0, 0.0]
    for i, sd in enumerate(stds):
        assert sd is not None
        h = 1e-6 * max(1.0, abs(x0[i]))
        xp, xm = list(x0), list(x0)
        xp[i] += h
        xm[i] -= h
        bp = zoh(xp[0], xp[1], xp[2], fit.Ts).b
        bm = zoh(xm[0], xm[1], xm[2], fit.Ts).b
        for j in range(2):
            var[j] += ((bp[j] - bm[j]) / (2 * h) * sd) ** 2
    return [v**0.5 for v in var]


def law_candidates(fit: ArxFit, run_id: int | None = None) -> list[dict[str, Any]]:
    """The models an identification offers the law, each with ``valid``, ``problems``, ``warnings``.

    ``fit``: the ARX(2, 2) least-squares model as fitted. ``second_order``: ``zoh(K, wn, zeta)``,
    the zero-order-hold model of the fit's continuous equivalent -- the same poles, no dead time,
    Table I's very form. A plant with dead time fits ARX(2, 2) with a zero outside the unit circle
    (b1 < 0 < b2), which the law cannot invert; its second-order model keeps what the fit knows
    well (the poles and the static gain) and is what the law can use. Its b_std is
    :func:`zoh_b_std`. Each is checked by
    :func:`pam_control.controllers.design_problems`.

    Parameters
    ----------
    fit : ArxFit
        The identified model.
    run_id : int, optional
        The recorded run it came from (named in ``source``).

    Returns
    -------
    list of dict
        ``{"name": "fit" | "second_order", "model": {a, b, Ts, source, ...}, "valid",
        "problems", "warnings"}``; the raw fit first.
    """
    src = "identified" if run_id is None else f"identified (run {run_id})"
    na, nb = len(fit.a), len(fit.b)
    if (na, nb) != (2, 2):
        return [
            {
                "name": "fit",
                "model": {"a": fit.a, "b": fit.b, "Ts": fit.Ts, "source": src},
                "valid": False,
                "problems": [f"model: the law needs ARX(2, 2), this fit is ({na}, {nb})"],
                "warnings": [],
            }
        ]
    out: list[dict[str, Any]] = []
    problems, warnings = design_problems(fit.a, fit.b, fit.b_std)
    base = {"K_std": fit.K_std, "wn_std": fit.wn_std, "zeta_std": fit.zeta_std}
    out.append(
        {
            "name": "fit",
            "model": {
                "a": fit.a,
                "b": fit.b,
                "Ts": fit.Ts,
                "source": src,
                "a_std": fit.a_std,
                "b_std": fit.b_std,
                **base,
                "fit_percent": fit.fit_percent,
                "run_id": run_id,
            },
            "valid": not problems,
            "problems": problems,
            "warnings": warnings,
        }
    )
    if fit.K is not None and fit.wn is not None and fit.zeta is not None:
        m2 = zoh(fit.K, fit.wn, fit.zeta, fit.Ts)
        b_std = zoh_b_std(fit)
        p2, w2 = design_problems(list(m2.a), list(m2.b), b_std)
        out.append(
            {
                "name": "second_order",
                "model": {
                    "a": list(m2.a),
                    "b": list(m2.b),
                    "Ts": m2.Ts,
                    "source": src + ", second order",
                    "a_std": fit.a_std,
                    "b_std": b_std,
                    "K": fit.K,
                    "wn": fit.wn,
                    "zeta": fit.zeta,
                    **base,
                    "run_id": run_id,
                },
                "valid": not p2,
                "problems": p2,
                "warnings": w2,
            }
        )
    return out
