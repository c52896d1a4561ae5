"""The plant model the controller is designed on: a second-order ARX model (eq. 3).

``y_{k+1} = -a1 y_k - a2 y_{k-1} + b1 u_k + b2 u_{k-1} + p_{k+1}``, y in degrees, u in volts,
Ts in seconds. Also the zero-order-hold map between the ARX coefficients and the continuous
second-order system ``K wn^2 / (s^2 + 2 zeta wn s + wn^2)``.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

__all__ = [
    "PAPER_MODEL",
    "PAPER_MODEL_STD",
    "TABLE1_K_WN_ZETA",
    "ArxModel",
    "continuous",
    "zoh",
]


@dataclass(frozen=True)
class ArxModel:
    """A discrete ARX model ``A(q) y = B(q) u + p``.

    Parameters
    ----------
    a : tuple of float
        Denominator coefficients ``(a1, ..., an)`` (the leading 1 is implied).
    b : tuple of float
        Numerator coefficients ``(b1, ..., bm)`` in deg/V; ``b1`` multiplies ``u_k``.
    Ts : float
        Sample time in seconds.

    Examples
    --------
    >>> m = ArxModel(a=(-1.9567, 0.9576), b=(0.0126, 0.0124), Ts=0.005)
    >>> round(m.predict((0.0, 0.0), (1.0, 0.0)), 4)
    0.0126
    """

    a: tuple[float, ...]
    b: tuple[float, ...]
    Ts: float = 0.005

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", tuple(float(v) for v in self.a))
        object.__setattr__(self, "b", tuple(float(v) for v in self.b))
        if not self.a or not self.b:
            raise ValueError("a and b must each have at least one coefficient")
        if not all(math.isfinite(v) for v in (*self.a, *self.b, self.Ts)):
            raise ValueError("model coefficients and Ts must be finite")
        if self.Ts <= 0:
            raise ValueError(f"Ts must be > 0 s, got {self.Ts}")

    @property
    def na(self) -> int:
        """Order of the autoregressive part."""
        return len(self.a)

    @property
    def nb(self) -> int:
        """Number of input coefficients."""
        return len(self.b)

    def predict(
        self, y_hist: tuple[float, ...], u_hist: tuple[float, ...], p: float = 0.0
    ) -> float:
        """One-step prediction ``y_{k+1}``.

        Parameters
        ----------
        y_hist : tuple of float
            ``(y_k, y_{k-1}, ...)`` in degrees, newest first, at least ``na`` values.
        u_hist : tuple of float
            ``(u_k, u_{k-1}, ...)`` in volts, newest first, at least ``nb`` values.
        p : float
            Lumped disturbance ``p_{k+1}`` in degrees.

        Returns
        -------
        float
            The predicted angle in degrees.
        """
        acc = p
        for ai, yi in zip(self.a, y_hist, strict=False):
            acc -= ai * yi
        for bi, ui in zip(self.b, u_hist, strict=False):
            acc += bi * ui
        return acc

    def poles(self) -> list[complex]:
        """Roots of ``z^n + a1 z^{n-1} + ... + an``."""
        import numpy as np

        return [complex(r) for r in np.roots([1.0, *self.a])]

    def is_stable(self) -> bool:
        """True when every pole lies strictly inside the unit circle."""
        return all(abs(p) < 1.0 for p in self.poles())

    def dc_gain(self) -> float:
        """Static gain ``sum(b) / (1 + sum(a))`` in deg/V (inf for a pole at z = 1)."""
        den = 1.0 + sum(self.a)
        if den == 0.0:
            return math.inf
        return sum(self.b) / den

    def to_dict(self, source: str = "custom") -> dict[str, object]:
        """The contract's JSON form ``{"a": [...], "b": [...], "Ts": ..., "source": ...}``."""
        return {"a": list(self.a), "b": list(self.b), "Ts": self.Ts, "source": source}


#: Table I of the paper, with a2 = +0.9576. The paper prints a2 = -0.9576, but that plant has
#: poles at 2.36 and -0.41 (unstable, and no physical PAM joint diverges open-loop). With
#: a2 = +0.9576 Table I is, to its printed digits, the zero-order-hold discretisation at 5 ms of
#: K wn^2/(s^2 + 2 zeta wn s + wn^2) with K = 27.8 deg/V, wn = 6.06 rad/s, zeta = 0.714: a
#: lightly damped joint, which is what an antagonistic PAM pair is. The sign is a typo.
PAPER_MODEL = ArxModel(a=(-1.9567, 0.9576), b=(0.0126, 0.0124), Ts=0.005)

#: The continuous plant behind Table I: (K deg/V, wn rad/s, zeta).
TABLE1_K_WN_ZETA: tuple[float, float, float] = (27.8, 6.06, 0.714)

#: Table I's printed +/- (one standard error) for (a1, a2) and (b1, b2).
PAPER_MODEL_STD = ArxModel(a=(0.0092, 0.0128), b=(0.0013, 0.0049), Ts=0.005)


def zoh(K: float, wn: float, zeta: float, Ts: float = 0.005) -> ArxModel:
    """Zero-order-hold discretisation of ``K wn^2 / (s^2 + 2 zeta wn s + wn^2)``.

    Parameters
    ----------
    K : float
        Static gain in deg/V.
    wn : float
        Natural frequency in rad/s, > 0.
    zeta : float
        Damping ratio, > 0.
    Ts : float
        Sample time in seconds.

    Returns
    -------
    ArxModel
        The ARX(2, 2) model with ``b1`` on ``u_k`` and ``b2`` on ``u_{k-1}``.

    Raises
    ------
    ValueError
        If ``wn``, ``zeta`` or ``Ts`` is not positive.

    Notes
    -----
    A closed form (about a microsecond). It agrees with :func:`scipy.signal.cont2discrete`
    (``method="zoh"``, a matrix exponential: some milliseconds) and with an exact computation to
    1e-9 (``a``; ``b`` relative to its largest) for ``1e-3 <= wn Ts <= 12`` and any damping,
    a double pole (``zeta = 1``) included.

    Examples
    --------
    >>> m = zoh(27.8, 6.06, 0.714)
    >>> [round(v, 4) for v in (*m.a, *m.b)]
    [-1.9568, 0.9577, 0.0126, 0.0124]
    """
    if not (wn > 0 and zeta > 0 and Ts > 0):
        raise ValueError(f"wn, zeta and Ts must be > 0 (got wn={wn}, zeta={zeta}, Ts={Ts})")
    # Poles s = -sigma +/- d, sigma = zeta wn, d^2 = wn^2 (zeta^2 - 1); z = exp(s Ts). The ZOH
    # numerator follows from the step response sampled at Ts, y_1 = K (1 - E (C + sigma S)),
    # with E = exp(-sigma Ts), C = cosh(d Ts) and S = sinh(d Ts) / d -- cos(wd Ts) and
    # sin(wd Ts) / wd when underdamped, and C = 1, S = Ts at a double pole: both are even in d,
    # so one real formula serves every damping without dividing by s1 - s2. C - 1 and 1 - E are
    # formed without cancellation (half-angle and expm1).
    x = zeta * wn * Ts
    q = (wn * Ts) ** 2 * (zeta * zeta - 1.0)  # (d Ts)^2, negative when underdamped
    w = math.sqrt(abs(q))
    if zeta > 1.0 and w > 1.0:
        # Well-separated real poles (and E C would overflow for very large d Ts): the poles
        # themselves, the slow one from s1 s2 = wn^2 so it does not cancel.
        s2 = -(zeta * wn + wn * math.sqrt((zeta - 1.0) * (zeta + 1.0)))
        s1 = wn * wn / s2
        e1, e2 = math.expm1(s1 * Ts), math.expm1(s2 * Ts)
        a1 = -(e1 + e2 + 2.0)
        a2 = (1.0 + e1) * (1.0 + e2)
        dc = e1 * e2  # 1 + a1 + a2 = (1 - z1)(1 - z2)
        # y_1 / K = s1 s2 (g(s1) - g(s2)) / (s1 - s2), g(s) = (e^{s Ts} - 1) / s
        b1 = K * s1 * s2 * (e1 / s1 - e2 / s2) / (s1 - s2)
        return ArxModel(a=(a1, a2), b=(b1, K * dc - b1), Ts=Ts)
    if zeta < 1.0:
        c_m1 = -2.0 * math.sin(0.5 * w) ** 2  # C - 1
        sinc = math.sin(w) / w if w > 1e-4 else 1.0 + q / 6.0  # S / Ts
    else:
        c_m1 = 2.0 * math.sinh(0.5 * w) ** 2
        sinc = math.sinh(w) / w if w > 1e-4 else 1.0 + q / 6.0
    E = math.exp(-x)
    em1 = math.expm1(-x)  # E - 1
    a1 = -2.0 * E * (1.0 + c_m1)
    a2 = E * E
    dc = em1 * em1 - 2.0 * E * c_m1  # 1 + a1 + a2 = (1 - E)^2 + 2 E (1 - C)
    b1 = K * (-em1 - E * c_m1 - E * x * sinc)
    # G(z) = (b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2), its static gain K
    return ArxModel(a=(a1, a2), b=(b1, K * dc - b1), Ts=Ts)


def continuous(model: ArxModel) -> tuple[float, float, float]:
    """Inverse of :func:`zoh`: the continuous ``(K, wn, zeta)`` of an ARX(2, nb) model.

    Parameters
    ----------
    model : ArxModel
        A model with two ``a`` coefficients and stable poles off the negative real axis.

    Returns
    -------
    tuple of float
        ``(K [deg/V], wn [rad/s], zeta [-])``.

    Raises
    ------
    ValueError
        If the model is not second order, or its poles have no continuous equivalent (a pole on
        the negative real axis or at the origin).
    """
    if model.na != 2:
        raise ValueError(f"continuous() needs na = 2, got na = {model.na}")
    a1, a2 = model.a
    disc = cmath.sqrt(a1 * a1 - 4.0 * a2)
    z1 = (-a1 + disc) / 2.0
    z2 = (-a1 - disc) / 2.0
    for z in (z1, z2):
        if abs(z) == 0.0 or (abs(z.imag) < 1e-12 and z.real <= 0.0):
            raise ValueError(f"pole {z:.6g} has no continuous-time equivalent")
    s1 = cmath.log(z1) / model.Ts
    s2 = cmath.log(z2) / model.Ts
    wn2 = (s1 * s2).real
    if wn2 <= 0:
        raise ValueError("poles give a non-positive wn^2: not a second-order low-pass system")
    wn = math.sqrt(wn2)
    zeta = -(s1 + s2).real / (2.0 * wn)
    return model.dc_gain(), wn, zeta
