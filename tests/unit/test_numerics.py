"""Identification's and the model's numerics against independent computations.

Each routine is checked against two references computed here: a plain-Python one (the loops the
project first had: the register, the AR filter, the ARX simulation, a Levenberg-Marquardt
loop) and scipy's (``max_len_seq``, ``lfilter``, ``least_squares``, ``cont2discrete``), and
for the zero-order hold an exact 60-digit computation. Deterministic data only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from decimal import Decimal, localcontext

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter, lfiltic, max_len_seq

from pam_control.identify import design_excitation, fit_arx, run_excitation, simulate_arx
from pam_control.identify import estimators as est
from pam_control.identify import excitation as exc
from pam_control.model import PAPER_MODEL, zoh
from pam_control.plants.registry import make_plant

F = NDArray[np.float64]


# -- plain-Python references ---------------------------------------------------------------------
def _lfsr_reference(nreg: int, length: int, state: int) -> F:
    """Fibonacci LFSR: output bit 0, shift right, XOR of bits ``nreg - t`` in at the top."""
    taps = exc._LFSR_TAPS[nreg]
    out = np.empty(length)
    s = state
    for i in range(length):
        out[i] = s & 1
        fb = 0
        for t in taps:
            fb ^= (s >> (nreg - t)) & 1
        s = (s >> 1) | (fb << (nreg - 1))
    return out


def _ar_filter_reference(a: F, x: F) -> F:
    """``w_k = x_k - sum_i a_i w_{k-i}``, zero initial state."""
    w = [0.0] * x.size
    for k, xk in enumerate(x.tolist()):
        acc = xk
        for i in range(1, min(a.size, k) + 1):
            acc -= float(a[i - 1]) * w[k - i]
        w[k] = acc
    return np.asarray(w)


def _simulate_arx_reference(a: F, b: F, u: F, y_init: F, offset: float) -> F:
    """``y_k = -sum a_i y_{k-i} + sum b_j u_{k-j} + offset`` from the first max(na, nb) outputs."""
    n0 = max(a.size, b.size)
    y = [0.0] * u.size
    y[:n0] = [float(v) for v in y_init[:n0]]
    for k in range(n0, u.size):
        acc = offset
        for i in range(a.size):
            acc -= float(a[i]) * y[k - 1 - i]
        for j in range(b.size):
            acc += float(b[j]) * float(u[k - 1 - j])
        y[k] = acc
    return np.asarray(y)


def _levenberg_marquardt_reference(prob: est._OE, theta: F, max_iter: int = 60) -> F:
    """Damped Gauss-Newton with diagonal scaling; a step to an unstable A(q) is refused."""
    na = prob.na
    r, J = prob.residual_jac(theta)
    cost = float(r @ r)
    lam, rel = 1e-3, 1.0
    for _ in range(max_iter):
        JTJ, g = J.T @ J, J.T @ r
        scale2 = np.maximum(np.diag(JTJ), 1e-300)
        improved = False
        for _ in range(12):
            try:
                step = np.linalg.solve(JTJ + lam * np.diag(scale2), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            cand = theta + step
            if not est._stable(cand[:na]):
                lam *= 10.0
                continue
            rc = prob.y - prob.simulate(cand)
            c_cost = float(rc @ rc)
            if c_cost < cost:
                rel = (cost - c_cost) / max(cost, 1e-300)
                theta, cost = cand, c_cost
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < 1e-10:
            break
        r, J = prob.residual_jac(theta)
    return theta


def _least_squares_scipy(prob: est._OE, theta: F) -> F:
    """The same output error minimised by MINPACK's Levenberg-Marquardt (scipy)."""

    def fun(th: F) -> F:
        if not est._stable(th[: prob.na]):
            return np.full(prob.y.size, 1e10)
        return prob.simulate(th) - prob.y

    res = least_squares(
        fun,
        theta,
        jac=lambda th: prob.residual_jac(th)[1],
        method="lm",
        x_scale="jac",
        ftol=1e-10,
        xtol=1e-10,
        gtol=1e-10,
    )
    return np.asarray(res.x, dtype=np.float64)


def _oe_fit_with(
    refine: Callable[[est._OE, F], F], y: F, u: F, na: int, nb: int
) -> tuple[F, float]:
    """``fit_arx``'s output-error search (starts, best three refined) with another refinement."""
    prob = est._OE(y, u, na, nb)
    starts = est._starts(na, 0.005)
    ls_a = est._fit_ls(y, u, na, nb)[0][:na]
    if est._stable(ls_a):
        starts.append(ls_a)
    scored = []
    for a in starts:
        th = prob.linear_given_a(a)
        r = y - prob.simulate(th)
        scored.append((float(r @ r), th))
    scored.sort(key=lambda t: t[0])
    best, best_cost = scored[0][1], math.inf
    for _, th in scored[:3]:
        th2 = refine(prob, th)
        r = y - prob.simulate(th2)
        if float(r @ r) < best_cost:
            best, best_cost = th2, float(r @ r)
    return best, best_cost


# -- the register --------------------------------------------------------------------------------
def test_mls_is_the_lfsr_and_scipys_max_len_seq() -> None:
    rng = np.random.default_rng(0)
    for nreg, taps in exc._LFSR_TAPS.items():
        offsets = [nreg - t for t in taps if t != nreg]
        for state in (1, 2**nreg - 1, int(rng.integers(1, 2**nreg))):
            n = min(2**nreg + 37, 3000)
            bits = [(state >> i) & 1 for i in range(nreg)]
            sp, _ = max_len_seq(nreg, state=bits, length=n, taps=offsets)
            ref = _lfsr_reference(nreg, n, state)
            np.testing.assert_array_equal(sp, ref)
            np.testing.assert_array_equal(exc._mls(nreg, n, state), ref)


@pytest.mark.parametrize("nreg", [5, 9, 12])
def test_mls_has_full_period(nreg: int) -> None:
    period = 2**nreg - 1
    seq = exc._mls(nreg, 2 * period, 1)
    np.testing.assert_array_equal(seq[:period], seq[period:])
    assert int(seq[:period].sum()) == 2 ** (nreg - 1)  # one more 1 than 0s
    starts = {tuple(seq[k : k + nreg]) for k in range(period)}  # every non-zero state once
    assert len(starts) == period


# -- the filters ---------------------------------------------------------------------------------
AR_CASES = [
    np.array([-0.9]),
    np.array(PAPER_MODEL.a),
    np.array([-2.85461, 2.71454, -0.85983]),  # the twin's ARX(3, 3) poles
]


@pytest.mark.parametrize("a", AR_CASES, ids=["na1", "table1", "na3"])
def test_ar_filter_is_lfilter(a: F) -> None:
    x = np.random.default_rng(3).standard_normal(3000)
    ref = _ar_filter_reference(a, x)
    tol = 1e-9 * float(np.max(np.abs(ref)))
    np.testing.assert_allclose(lfilter([1.0], np.concatenate(([1.0], a)), x), ref, rtol=0, atol=tol)
    np.testing.assert_allclose(est._filter_ar(a, x), ref, rtol=0, atol=tol)


@pytest.mark.parametrize(
    ("a", "b", "y0", "offset"),
    [
        (PAPER_MODEL.a, PAPER_MODEL.b, (0.3, -0.2), 0.001),
        ((-0.98,), (0.6, -2.6, 2.4), (1.0, 2.0, 3.0), -0.01),
        ((-2.85461, 2.71454, -0.85983), (0.01277, 0.00066, -0.01084), (0.1, 0.2, 0.3), 0.0),
        ((-1.9, 0.95), (0.5,), (1.0, 2.0), 0.0),
    ],
    ids=["table1", "na1-nb3", "na3-nb3", "na2-nb1"],
)
def test_simulate_arx_is_the_recursion_and_lfilter(
    a: tuple[float, ...], b: tuple[float, ...], y0: tuple[float, ...], offset: float
) -> None:
    u = 0.3 * np.random.default_rng(4).standard_normal(3000)
    aa, bb, yi = np.array(a), np.array(b), np.array(y0)
    ref = _simulate_arx_reference(aa, bb, u, yi, offset)
    # scipy: the forced part B(q) u + offset, then 1/A(q) from the given initial outputs
    n0 = max(aa.size, bb.size)
    x = lfilter(np.concatenate(([0.0], bb)), [1.0], u)[n0:] + offset
    A = np.concatenate(([1.0], aa))
    zi = lfiltic([1.0], A, yi[n0 - 1 :: -1][: aa.size])
    sp = np.concatenate((yi[:n0], lfilter([1.0], A, x, zi=zi)[0]))
    tol = 1e-9 * float(np.max(np.abs(ref)))
    np.testing.assert_allclose(sp, ref, rtol=0, atol=tol)
    np.testing.assert_allclose(simulate_arx(a, b, u, y0, offset), ref, rtol=0, atol=tol)


# -- output-error minimisation -------------------------------------------------------------------
def _id_data(plant: str, excitation: str, seconds: float) -> tuple[F, F]:
    kw = {"noise_std_deg": 0.05} if plant == "arx" else {}
    p = make_plant(plant, seed=0, **kw)
    n = round(seconds / p.Ts)
    tr = run_excitation(p, design_excitation(excitation, n, 0.3, seed=0))
    return np.asarray(tr["theta"], dtype=np.float64), np.asarray(tr["u"], dtype=np.float64)


@pytest.mark.parametrize(
    ("plant", "excitation"),
    [("arx", "prbs"), ("twin", "prbs"), ("twin", "multisine")],
)
def test_output_error_fit_agrees_with_both_minimisers(plant: str, excitation: str) -> None:
    y, u = _id_data(plant, excitation, 20.0)
    fit = fit_arx(y, u, holdout_fraction=0.0)
    std = np.array(fit.a_std + fit.b_std)
    got = np.array(fit.a + fit.b)
    for refine in (_levenberg_marquardt_reference, _least_squares_scipy):
        theta, _ = _oe_fit_with(refine, y, u, 2, 2)
        # the same minimum: far inside one standard error
        assert np.max(np.abs(got - theta[:4]) / std) < 1e-3, refine.__name__


@pytest.mark.slow
def test_output_error_fit_of_an_ill_conditioned_model_is_at_least_as_good() -> None:
    # ARX(3, 3) of the twin: a near pole-zero cancellation, a long flat valley in the cost.
    y, u = _id_data("twin", "prbs", 20.0)
    fit = fit_arx(y, u, na=3, nb=3, holdout_fraction=0.0)
    prob = est._OE(y, u, 3, 3)
    _, ref_cost = _oe_fit_with(_levenberg_marquardt_reference, y, u, 3, 3)
    n_dof = y.size - 7 - prob.n0
    assert fit.sigma_deg**2 * n_dof <= ref_cost * (1.0 + 1e-9)


# -- the zero-order hold -------------------------------------------------------------------------
def _zoh_exact(K: float, wn: float, zeta: float, Ts: float) -> tuple[list[float], list[float]]:
    """ZOH of K wn^2 / (s^2 + 2 zeta wn s + wn^2) in 60-digit decimals.

    With sigma = zeta wn, d^2 = wn^2 (zeta^2 - 1), C = cosh(d Ts) and S = sinh(d Ts) / d (cos and
    sin / wd when underdamped; both power series in d^2): a1 = -2 e^{-sigma Ts} C,
    a2 = e^{-2 sigma Ts}, b1 = K (1 - e^{-sigma Ts} (C + sigma S)), b2 = K (1 + a1 + a2) - b1.
    """
    with localcontext() as ctx:
        ctx.prec = 60
        k, w, z, t = Decimal(K), Decimal(wn), Decimal(zeta), Decimal(Ts)
        q = w * w * (z * z - 1) * t * t
        C, S, tc, ts, i = Decimal(0), Decimal(0), Decimal(1), Decimal(1), 0
        while abs(tc) > Decimal(10) ** -58 or abs(ts) > Decimal(10) ** -58:
            C, S = C + tc, S + ts
            i += 1
            tc = tc * q / ((2 * i - 1) * (2 * i))
            ts = ts * q / ((2 * i) * (2 * i + 1))
        E = (-z * w * t).exp()
        a1, a2 = -2 * E * C, E * E
        b1 = k * (1 - E * (C + z * w * t * S))
        b2 = k * (1 + a1 + a2) - b1
        return [float(a1), float(a2)], [float(b1), float(b2)]


ZOH_GRID = [
    (K, wn, zeta, Ts)
    for K in (0.5, 27.8)
    for wn in (0.3, 6.06, 60.0, 600.0)
    for zeta in (0.05, 0.714, 0.999999, 1.0, 1.000001, 1.5, 8.0)
    for Ts in (0.001, 0.005, 0.02)
    if wn * Ts >= 1e-3 and wn * Ts <= 12.0
]


@pytest.mark.parametrize(("K", "wn", "zeta", "Ts"), ZOH_GRID)
def test_zoh_is_cont2discrete_and_exact(K: float, wn: float, zeta: float, Ts: float) -> None:
    m = zoh(K, wn, zeta, Ts)
    num, den, _ = cont2discrete(([K * wn * wn], [1.0, 2.0 * zeta * wn, wn * wn]), Ts, method="zoh")
    num = np.ravel(num)
    a_x, b_x = _zoh_exact(K, wn, zeta, Ts)
    scale = max(abs(v) for v in b_x)
    assert abs(num[0]) <= 1e-12 * scale  # strictly proper: no direct feed-through
    for ref_a, ref_b in ((den[1:], num[1:]), (a_x, b_x)):
        np.testing.assert_allclose(m.a, ref_a, rtol=0, atol=1e-9)
        np.testing.assert_allclose(m.b, ref_b, rtol=0, atol=1e-9 * scale)
