"""The ASMC for hardware (kind ``asmc_hw``): the paper's structure, without its noise gain.

The paper's law (eq. 11) is a one-step model inverse: it divides by b1 = 0.0126 and cancels the
sampling zero at -b2/b1 = -0.984, so its gain from sensor noise to u is about 300 V/deg and its
command rings at the 100 Hz Nyquist rate. This law keeps what the paper's design is made of -- a
sliding surface, an adaptive disturbance estimate p_hat, the planned reference -- and removes what
a proportional valve cannot live with. At tick k, after reading y_k (all per-tick arithmetic in
Python floats):

1. **Observer** (a steady-state Kalman filter). The design model, converted to its continuous
   ``(K, wn, zeta)``, drives the state ``x = (theta, omega, d)``: angle (deg), rate (deg/s) and an
   input-equivalent disturbance d (V, a random walk)::

       theta'' = -wn^2 theta - 2 zeta wn omega + K wn^2 (u(t - T_d) + d)

   discretised exactly (zero-order hold at Ts). It is fed the command actually applied (after the
   slew and range limits), delayed by ``delay_ticks``, so the estimate cannot wind up. The gain L
   solves the filter's Riccati equation with measurement noise ``noise_deg``, disturbance
   rate ``dist_rate`` (V/s) and a model-error rate ``model_rate`` (deg/s^2) on omega.
   ``p_hat = (b1 + b2) d_hat`` is the disturbance in the units of eq. (3), the quantity the
   paper's adaptive law estimates -- here from the innovation instead of from s.
2. **Delay compensation** (a state predictor, i.e. a Smith predictor in state form): the estimate
   is advanced ``delay_ticks`` ticks with the commands already sent but not yet acting, so the
   law acts on the state at the time its command will arrive; the reference is read at that time
   too.
3. **Sliding surface and reaching law** on the predicted state, with ``e = r - theta_hat`` and
   ``de = r' - omega_hat`` (deg, deg/s)::

       sigma = de + lam e
       sigma' = -k_s sigma - eta sat(sigma / boundary_layer)      (slower than one-step deadbeat)

   Solving the model for u gives the law (volts)::

       u = u_ff - d_hat + (-wn^2 e + (lam - 2 zeta wn) de + k_s sigma + eta sat(.)) / (K wn^2)
       u_ff = (r'' + 2 zeta wn r' + wn^2 r) / (K wn^2)      at the middle of the hold interval

   ``u_ff`` is the model's inverse applied to the planned reference -- the lumped inverse, so no
   division by b1 and no cancelled sampling zero; read half a tick ahead it accounts for the
   zero-order hold. The error then obeys ``e'' + lam e' = sigma`` with sigma decaying at
   ``k_s``: poles at -lam and -k_s (rad/s).
4. **Limits**: the command's rate of change is limited to ``slew_v_per_s`` and its range to
   ``u_max``; both are what the observer is told was applied (anti-windup).

The reported ``e`` is ``r_k - y_k`` (measured, like the paper's law, so RMSE means the same), ``s``
is sigma (deg/s) and ``p_hat`` is ``(b1 + b2) d_hat`` (deg).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar, Literal

from ..model import PAPER_MODEL, ArxModel, continuous
from .base import ConfigBase, GainError, Param, RefWindow, param_default
from .common import SLEW_PARAM, U_MAX_PARAM, delay_param, limit, lumped_inverse
from .design import check_design_model

__all__ = ["HW_PARAMS", "HardwareASMC", "HardwareConfig", "ObserverDesign", "design_observer"]

HW_PARAMS: tuple[Param, ...] = (
    Param(
        "lam",
        12.0,
        "sliding-surface slope lambda (error pole)",
        "rad/s",
        lo=0.0,
        hi=200.0,
        lo_open=True,
    ),
    Param(
        "k_s",
        12.0,
        "reaching rate k_s (sliding-variable pole)",
        "rad/s",
        lo=0.0,
        hi=200.0,
        lo_open=True,
    ),
    Param("eta", 0.0, "switching gain of the reaching law", "deg/s^2", lo=0.0, hi=1000.0),
    Param(
        "boundary_layer",
        2.0,
        "boundary layer of sat(sigma / Phi)",
        "deg/s",
        lo=0.0,
        hi=1000.0,
        lo_open=True,
    ),
    delay_param("input dead time compensated (valve + tubing)"),
    Param(
        "noise_deg",
        0.05,
        "sensor noise the observer expects (1 sigma)",
        "deg",
        lo=0.0,
        hi=10.0,
        lo_open=True,
    ),
    Param(
        "dist_rate",
        1.0,
        "how fast the disturbance may move (observer)",
        "V/s",
        lo=0.0,
        hi=1000.0,
        lo_open=True,
    ),
    Param("model_rate", 50.0, "model-error rate on omega (observer)", "deg/s^2", lo=0.0, hi=1.0e5),
    SLEW_PARAM,
    U_MAX_PARAM,
)


@dataclass(frozen=True)
class HardwareConfig(ConfigBase):
    """Settings of :class:`HardwareASMC` (kind ``asmc_hw``); fields as in :data:`HW_PARAMS`."""

    KINDS: ClassVar[tuple[str, ...]] = ("asmc_hw",)
    PARAMS: ClassVar[tuple[Param, ...]] = HW_PARAMS

    kind: Literal["asmc_hw"] = "asmc_hw"
    # Each default is its Param record's (HW_PARAMS): written there only.
    lam: float = param_default(HW_PARAMS, "lam")
    k_s: float = param_default(HW_PARAMS, "k_s")
    eta: float = param_default(HW_PARAMS, "eta")
    boundary_layer: float = param_default(HW_PARAMS, "boundary_layer")
    delay_ticks: int = param_default(HW_PARAMS, "delay_ticks")
    noise_deg: float = param_default(HW_PARAMS, "noise_deg")
    dist_rate: float = param_default(HW_PARAMS, "dist_rate")
    model_rate: float = param_default(HW_PARAMS, "model_rate")
    slew_v_per_s: float | None = param_default(HW_PARAMS, "slew_v_per_s")
    u_max: float = param_default(HW_PARAMS, "u_max")

    def inactive_fields(self) -> dict[str, str]:
        """``boundary_layer`` while ``eta`` is 0 (no switching term to smooth)."""
        if self.eta == 0.0:
            return {"boundary_layer": "smooths the switching term, which is off (eta is 0)"}
        return {}


@dataclass(frozen=True)
class ObserverDesign:
    """The discrete model and Kalman gain of the observer.

    Attributes
    ----------
    K, wn, zeta : float
        Continuous equivalent of the design model (deg/V, rad/s, -).
    Phi : tuple
        2 x 2 ZOH state transition of (theta, omega) over Ts.
    Gam : tuple
        2-vector: the effect of 1 V held over Ts on (theta, omega).
    L : tuple
        3-vector Kalman gain for (theta, omega, d).
    """

    K: float
    wn: float
    zeta: float
    Phi: tuple[tuple[float, float], tuple[float, float]]
    Gam: tuple[float, float]
    L: tuple[float, float, float]


def design_observer(
    model: ArxModel, noise_deg: float, dist_rate: float, model_rate: float
) -> ObserverDesign:
    """ZOH model of ``(theta, omega, d)`` and its steady-state Kalman gain.

    Parameters
    ----------
    model : ArxModel
        ARX(2, 2) design model with a continuous equivalent.
    noise_deg : float
        Measurement noise standard deviation R^(1/2) (deg).
    dist_rate : float
        Disturbance random-walk intensity (V/s): per-tick standard deviation ``dist_rate Ts``.
    model_rate : float
        Random acceleration on omega (deg/s^2): per-tick standard deviation ``model_rate Ts``.

    Raises
    ------
    ValueError
        If the model has no continuous second-order equivalent.
    """
    check_design_model(model)
    K, wn, zeta = continuous(model)
    if not (math.isfinite(K) and K > 0.0):
        raise ValueError(f"the design model's static gain must be > 0 deg/V (got {K:.4g})")
    Ts = model.Ts
    import numpy as np  # here, as scipy below: the controllers import without numpy

    M = np.zeros((3, 3))
    M[0, 1] = 1.0
    M[1, 0] = -wn * wn
    M[1, 1] = -2.0 * zeta * wn
    M[1, 2] = K * wn * wn
    import scipy.linalg  # here, not at import: 0.75 s that `pam-control --help` need not pay

    E = scipy.linalg.expm(M * Ts)
    F = np.eye(3)
    F[:2, :] = E[:2, :]
    H = np.array([[1.0, 0.0, 0.0]])
    Q = np.diag([0.0, (model_rate * Ts) ** 2, (dist_rate * Ts) ** 2])
    R = np.array([[noise_deg**2]])
    P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, R)
    L = P @ H.T / float((H @ P @ H.T + R)[0, 0])
    return ObserverDesign(
        K=K,
        wn=wn,
        zeta=zeta,
        Phi=((float(E[0, 0]), float(E[0, 1])), (float(E[1, 0]), float(E[1, 1]))),
        Gam=(float(E[0, 2]), float(E[1, 2])),
        L=(float(L[0, 0]), float(L[1, 0]), float(L[2, 0])),
    )


@functools.lru_cache(maxsize=64)
def _cached_design(
    model: ArxModel, noise_deg: float, dist_rate: float, model_rate: float
) -> ObserverDesign:
    """:func:`design_observer`, kept by its inputs (a pure function of them, so the same result).

    A design costs 0.85-4 ms (``expm`` and a discrete Riccati equation); a gain change that
    does not touch the observer (``lam``, ``k_s``, ...) or a switch back to settings seen
    before then costs a dictionary look-up instead, at the loop's tick boundary
    (docs/server.md, "Bounded work at a tick boundary").
    """
    return design_observer(model, noise_deg, dist_rate, model_rate)


class HardwareASMC:
    """ASMC for hardware: observer, delay predictor, sliding surface, smooth reaching law, limits.

    Parameters
    ----------
    config : HardwareConfig, optional
        Settings; the defaults are the ``hardware`` preset.
    model : ArxModel, optional
        Design model (Table I by default).

    Examples
    --------
    >>> from pam_control.references import Reference
    >>> c = HardwareASMC()
    >>> u = c.update(0.0, RefWindow(Reference("constant", 0.0), 0, 0.005))
    >>> abs(u) < 1e-12  # at rest on a zero reference the command stays at rest
    True
    """

    __slots__ = (
        "_a",
        "_buf",
        "_cfg",
        "_des",
        "_model",
        "_p_scale",
        "_started",
        "d_hat",
        "e",
        "omega_hat",
        "p_hat",
        "s",
        "theta_hat",
        "u",
        "u_fb",
        "u_ff",
        "u_raw",
    )

    #: Ablation switches (class attributes, so a study subclasses instead of a setting nobody
    #: should turn off on a rig): feedforward weight and its shift into the hold interval
    #: (ticks), weight of d_hat in the law, the observer replaced by the raw reading and a
    #: backward difference (``_RAW``), and the observer fed the unlimited u_raw (``_AW`` False).
    _FF_GAIN: ClassVar[float] = 1.0
    _FF_SHIFT: ClassVar[float] = 0.5
    _DIST_GAIN: ClassVar[float] = 1.0
    _RAW: ClassVar[bool] = False
    _AW: ClassVar[bool] = True

    def __init__(self, config: HardwareConfig | None = None, model: ArxModel = PAPER_MODEL) -> None:
        self._buf: list[float] = []
        self._cfg = config if config is not None else HardwareConfig()
        self._model = model
        self._des = self._design(self._cfg, model)
        self._apply()
        self.reset()

    @staticmethod
    def _design(cfg: HardwareConfig, model: ArxModel) -> ObserverDesign:
        return _cached_design(model, cfg.noise_deg, cfg.dist_rate, cfg.model_rate)

    @property
    def config(self) -> HardwareConfig:
        """The settings in force."""
        return self._cfg

    @property
    def model(self) -> ArxModel:
        """The design model in force."""
        return self._model

    @property
    def design(self) -> ObserverDesign:
        """The observer's discrete model and gain."""
        return self._des

    def configure(self, config: HardwareConfig) -> None:
        """New settings from the next tick on; the estimates are kept (bumpless).

        Raises
        ------
        GainError
            If ``config`` is not a :class:`HardwareConfig`.
        """
        if not isinstance(config, HardwareConfig):
            raise GainError("type", getattr(config, "kind", config), "'asmc_hw' for this law")
        self._des = self._design(config, self._model)
        old_delay = self._cfg.delay_ticks
        self._cfg = config
        self._apply()
        if config.delay_ticks != old_delay:
            self._buf = self._resize(self._buf, config.delay_ticks + 1)

    def set_model(self, model: ArxModel) -> None:
        """Switch the design model from the next tick on (estimates kept).

        Raises
        ------
        ValueError
            If the model is not ARX(2, 2), |b1| < B1_MIN (:mod:`.design`), or it has no
            continuous equivalent.
        """
        self._des = self._design(self._cfg, model)
        self._model = model
        self._apply()

    def _apply(self) -> None:
        c, d = self._cfg, self._des
        self._p_scale = float(self._model.b[0] + self._model.b[1])
        kw2 = d.K * d.wn * d.wn
        # Constants of the law, in the order update() uses them.
        self._a = (
            d.Phi[0][0], d.Phi[0][1], d.Phi[1][0], d.Phi[1][1], d.Gam[0], d.Gam[1],
            d.L[0], d.L[1], d.L[2],
            1.0 / kw2, 2.0 * d.zeta * d.wn, d.wn * d.wn,
            float(c.lam), float(c.k_s), float(c.eta), 1.0 / float(c.boundary_layer),
            (float(c.slew_v_per_s) * self._model.Ts) if c.slew_v_per_s is not None else math.inf,
            float(c.u_max), self._model.Ts, d.K,
            self._FF_GAIN, self._FF_SHIFT, self._DIST_GAIN,
        )  # fmt: skip

    @staticmethod
    def _resize(buf: list[float], n: int) -> list[float]:
        if len(buf) >= n:
            return buf[len(buf) - n :]
        return [buf[0]] * (n - len(buf)) + buf

    def reset(self, u_prev: float = 0.0) -> None:
        """Forget the estimates; ``u_prev`` (V) is the command now applied (bumpless start).

        At the first tick the observer starts at rest at the measured angle with the disturbance
        that holds it there under ``u_prev`` (``d = theta / K - u_prev``), so the first command
        equals ``u_prev`` when the reference starts at the measured angle.
        """
        u0 = float(u_prev)
        self._buf = [u0] * (self._cfg.delay_ticks + 1)
        self._started = False
        self.theta_hat = self.omega_hat = self.d_hat = 0.0
        self.e = self.s = self.p_hat = 0.0
        self.u_ff = self.u_fb = 0.0
        self.u_raw = self.u = u0

    def signals(self) -> Mapping[str, float]:
        """The last tick's internal terms (deg, deg/s, V)."""
        return {
            "e": self.e,
            "s": self.s,
            "p_hat": self.p_hat,
            "theta_hat": self.theta_hat,
            "omega_hat": self.omega_hat,
            "d_hat_v": self.d_hat,
            "u_ff": self.u_ff,
            "u_fb": self.u_fb,
            "u_raw": self.u_raw,
            "u": self.u,
        }

    def update(self, y_k: float, ref: RefWindow) -> float:
        """One tick; returns the applied command u_k (V)."""
        (p00, p01, p10, p11, g0, g1, l0, l1, l2, inv_kw2, c1, wn2,
         lam, k_s, eta, inv_bl, slew, u_max, Ts, K, ff_w, ff_h, d_w) = self._a  # fmt: skip
        buf = self._buf
        u_prev = self.u
        if not self._started:
            self._started = True
            th, om, d = y_k, 0.0, (0.0 if self._RAW else y_k / K - u_prev)
        elif self._RAW:
            th, om, d = self.theta_hat, self.omega_hat, self.d_hat
            om = (y_k - th) / Ts
            th = y_k
        else:
            # Time update with the command that acted over the last tick: u_{k-1-delay}.
            th, om, d = self.theta_hat, self.omega_hat, self.d_hat
            v = buf[0] + d
            th, om = p00 * th + p01 * om + g0 * v, p10 * th + p11 * om + g1 * v
        if not self._RAW:
            inn = y_k - th
            th += l0 * inn
            om += l1 * inn
            d += l2 * inn
        self.theta_hat, self.omega_hat, self.d_hat = th, om, d
        # Predict to the tick the new command will act on, with the commands in flight.
        n = len(buf)
        for j in range(1, n):
            v = buf[j] + d
            th, om = p00 * th + p01 * om + g0 * v, p10 * th + p11 * om + g1 * v
        D = n - 1.0
        at = ref.at
        inv2 = 0.5 / Ts
        r0 = at(D)
        rd = (at(D + 1.0) - at(D - 1.0)) * inv2
        # Feedforward at the middle of the hold interval.
        u_ff = ff_w * lumped_inverse(at, D + ff_h, Ts, inv_kw2, c1, wn2, u_max)
        e = r0 - th
        de = rd - om
        sigma = de + lam * e
        sw = sigma * inv_bl
        sw = 1.0 if sw > 1.0 else (-1.0 if sw < -1.0 else sw)
        u_fb = (-wn2 * e + (lam - c1) * de + k_s * sigma + eta * sw) * inv_kw2
        u_raw = u_ff + u_fb - d_w * d
        u = limit(u_raw, u_prev, slew, u_max)
        buf.append(u if self._AW else u_raw)
        del buf[0]
        self.e = ref.at(0.0) - y_k
        self.s = sigma
        self.p_hat = self._p_scale * d
        self.u_ff = u_ff
        self.u_fb = u_fb
        self.u_raw = u_raw
        self.u = u
        return u
