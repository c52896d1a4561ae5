"""The 2-DOF baseline (kind ``pid2dof``): model feedforward on the reference plus a filtered PID.

What a control engineer would try first, so users can compare any law against it::

    u_ff = (r'' + 2 zeta wn r' + wn^2 r) / (K wn^2)           the design model's lumped inverse
    u_pid = kp e + ki sum(e) Ts + kd e_f'                     e = r - y; the derivative of e
                                                              through a first-order filter (tau_d)
    u = clip(slew(u_ff + u_pid))

The feedforward is read ``delay_ticks`` ahead and half a tick into the hold interval, like the
hardware ASMC's. The integrator stops while the command is limited in the direction the error
would drive it (conditional integration: anti-windup). ``s`` is NaN (no sliding surface);
``p_hat`` is the disturbance the integrator has taken up, ``-(b1 + b2) u_i`` (deg).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar, Literal

from ..model import PAPER_MODEL, ArxModel, continuous
from .base import ConfigBase, GainError, Param, RefWindow, param_default
from .common import SLEW_PARAM, U_MAX_PARAM, delay_param, limit, lumped_inverse
from .design import check_design_model

__all__ = ["PID_PARAMS", "PidConfig", "TwoDofPID"]

PID_PARAMS: tuple[Param, ...] = (
    Param("kp", 0.1, "proportional gain", "V/deg", lo=0.0, hi=10.0),
    Param("ki", 0.5, "integral gain", "V/(deg s)", lo=0.0, hi=100.0),
    Param("kd", 0.002, "derivative gain (on the error, filtered)", "V s/deg", lo=0.0, hi=1.0),
    Param("tau_d", 0.02, "derivative filter time constant", "s", lo=0.0, hi=1.0, lo_open=True),
    delay_param("input dead time the feedforward leads by"),
    SLEW_PARAM,
    U_MAX_PARAM,
)


@dataclass(frozen=True)
class PidConfig(ConfigBase):
    """Settings of :class:`TwoDofPID` (kind ``pid2dof``); fields as in :data:`PID_PARAMS`."""

    KINDS: ClassVar[tuple[str, ...]] = ("pid2dof",)
    PARAMS: ClassVar[tuple[Param, ...]] = PID_PARAMS

    kind: Literal["pid2dof"] = "pid2dof"
    # Each default is its Param record's (PID_PARAMS): written there only.
    kp: float = param_default(PID_PARAMS, "kp")
    ki: float = param_default(PID_PARAMS, "ki")
    kd: float = param_default(PID_PARAMS, "kd")
    tau_d: float = param_default(PID_PARAMS, "tau_d")
    delay_ticks: int = param_default(PID_PARAMS, "delay_ticks")
    slew_v_per_s: float | None = param_default(PID_PARAMS, "slew_v_per_s")
    u_max: float = param_default(PID_PARAMS, "u_max")

    def inactive_fields(self) -> dict[str, str]:
        """``tau_d`` while ``kd`` is 0 (no derivative to filter)."""
        if self.kd == 0.0:
            return {"tau_d": "filters the derivative term, which is off (kd is 0)"}
        return {}


class TwoDofPID:
    """Feedforward inverse of the design model + filtered PID with anti-windup.

    Parameters
    ----------
    config : PidConfig, optional
        Settings; the defaults are the ``baseline`` preset.
    model : ArxModel, optional
        Design model for the feedforward (Table I by default).
    """

    __slots__ = (
        "_c",
        "_cfg",
        "_e_prev",
        "_model",
        "_started",
        "e",
        "p_hat",
        "s",
        "u",
        "u_d",
        "u_ff",
        "u_i",
        "u_raw",
    )

    def __init__(self, config: PidConfig | None = None, model: ArxModel = PAPER_MODEL) -> None:
        self._cfg = config if config is not None else PidConfig()
        self._model = model
        self._c: tuple[float, ...] = ()
        self._apply()
        self.reset()

    @property
    def config(self) -> PidConfig:
        """The settings in force."""
        return self._cfg

    @property
    def model(self) -> ArxModel:
        """The design model in force."""
        return self._model

    def configure(self, config: PidConfig) -> None:
        """New settings from the next tick on; integrator and filter kept (bumpless)."""
        if not isinstance(config, PidConfig):
            raise GainError("type", getattr(config, "kind", config), "'pid2dof' for this law")
        self._cfg = config
        self._apply()

    def set_model(self, model: ArxModel) -> None:
        """Switch the design model (feedforward) from the next tick on.

        Raises
        ------
        ValueError
            If the model is not ARX(2, 2), |b1| < B1_MIN (:mod:`.design`), or it has no
            continuous equivalent.
        """
        check_design_model(model)
        continuous(model)
        self._model = model
        self._apply()

    def _apply(self) -> None:
        c, m = self._cfg, self._model
        K, wn, zeta = continuous(m)
        Ts = m.Ts
        self._c = (
            1.0 / (K * wn * wn), 2.0 * zeta * wn, wn * wn, float(c.kp), float(c.ki) * Ts,
            float(c.kd), math.exp(-Ts / float(c.tau_d)),
            (float(c.slew_v_per_s) * Ts) if c.slew_v_per_s is not None else math.inf,
            float(c.u_max), Ts, float(c.delay_ticks), -float(m.b[0] + m.b[1]),
        )  # fmt: skip

    def reset(self, u_prev: float = 0.0) -> None:
        """Forget the history; ``u_prev`` (V) is the command now applied.

        The integrator starts at what makes the first command equal ``u_prev`` on a reference that
        starts at the measured angle (bumpless start).
        """
        self._started = False
        self._e_prev = 0.0
        self.e = self.p_hat = 0.0
        self.s = math.nan
        self.u_ff = self.u_d = 0.0
        self.u_i = float(u_prev)
        self.u_raw = self.u = float(u_prev)

    def signals(self) -> Mapping[str, float]:
        """The last tick's terms (deg, V)."""
        return {
            "e": self.e,
            "p_hat": self.p_hat,
            "u_ff": self.u_ff,
            "u_i": self.u_i,
            "u_d": self.u_d,
            "u_raw": self.u_raw,
            "u": self.u,
        }

    def update(self, y_k: float, ref: RefWindow) -> float:
        """One tick; returns the applied command u_k (V)."""
        inv_kw2, c1, wn2, kp, ki_ts, kd, a_d, slew, u_max, Ts, D, p_scale = self._c
        at = ref.at
        if not self._started:
            self._started = True
            self._e_prev = at(0.0) - y_k
            # Bumpless: the integrator holds what the feedforward does not explain of u_prev.
            self.u_i = self.u - (wn2 * y_k) * inv_kw2
        u_ff = lumped_inverse(at, D + 0.5, Ts, inv_kw2, c1, wn2, u_max)
        e = at(0.0) - y_k
        # Filtered derivative of the error: u_d tracks kd de/dt through a first-order lag.
        u_d = a_d * self.u_d + (1.0 - a_d) * kd * (e - self._e_prev) / Ts
        u_i = self.u_i
        u_raw = u_ff + kp * e + u_i + u_d
        u = limit(u_raw, self.u, slew, u_max)
        # Conditional integration: no integration that pushes further into a limit.
        di = ki_ts * e
        if not ((u != u_raw) and ((di > 0.0) == (u_raw > u))):
            u_i += di
        self._e_prev = e
        self.u_i = u_i
        self.u_d = u_d
        self.u_ff = u_ff
        self.e = e
        self.p_hat = p_scale * u_i
        self.u_raw = u_raw
        self.u = u
        return u
