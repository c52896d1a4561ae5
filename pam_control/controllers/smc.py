"""The sliding-mode controllers of the paper: SMC (eq. 10) and ASMC (eq. 11, 12).

One law serves both. In causal form at tick k, after reading y_k::

    e_k     = r_k - y_k                                        (4)
    s_k     = e_k + alpha e_{k-1}                              (5)
    p_hat_k = p_hat_{k-1} - phi s_k        (ASMC; SMC: 0)      (12)
    u_raw_k = (r_{k+1} + a1 y_k + a2 y_{k-1} - b2 u_{k-1} - p_hat_k
               + alpha e_k - s_k + K_sw sign(s_k)) / b1        (11)
    u_k     = clip(u_raw_k, -u_max, u_max)

*Paper mode* is exactly that. *Safe mode* adds what a real rig needs: the adaptation is frozen on
a tick where it would drive an already saturated command further into saturation (conditional
integration), p_hat is projected onto [-p_max, p_max], and an optional boundary layer replaces
sign(s) by sat(s / Phi). Angles in degrees, commands in volts.

**Two forms of one law.** :meth:`SlidingModeController.step` is the law on Python floats (the live
tick); :func:`law_batch` is the same law on numpy arrays across runs (the batch runner,
:func:`pam_control.simulate.simulate_batch`), line for line in the same order of operations. A
single "float or ndarray" definition was measured (``benchmarks/bench_batch.py``): it keeps the
batch speed (1.05 times today's) but makes the live step about 3 times slower, and a
read-step-write cycle 2.2 times (the type-dispatching helpers for branches and clipping cost more
than the arithmetic), so both forms stay, side by side in this module, and
``tests/test_law_forms.py`` holds them equal to 1e-12 on thousands of random gains, states and
inputs and on random closed-loop runs. A change to the law is an edit to both and fails that test
until they agree.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal

if TYPE_CHECKING:  # numpy is imported by the batch form, where it runs
    import numpy as np
    from numpy.typing import NDArray

from ..model import PAPER_MODEL, ArxModel
from ..valves import U_MAX_V
from .base import ConfigBase, GainError, Param, RefWindow, param_default
from .common import U_MAX_PARAM
from .design import check_design_model

__all__ = [
    "SMC_PARAMS",
    "TABLE2_GAINS",
    "BatchGains",
    "ControllerConfig",
    "SlidingModeController",
    "default_p_max",
    "law_batch",
]

Kind = Literal["asmc", "smc"]
Mode = Literal["paper", "safe"]

#: Sanity bounds (the law only needs > 0): a switching gain beyond the joint's whole range, or an
#: adaptation rate above 10 per tick, is a typo, not an experiment.
K_SW_MAX_DEG = 90.0
PHI_MAX = 10.0
BOUNDARY_LAYER_MAX_DEG = 90.0
P_MAX_MAX_DEG = 1000.0

#: The fields of the paper's law (both kinds), in the contract's order.
SMC_PARAMS: tuple[Param, ...] = (
    Param(
        "k_sw",
        0.5,
        "switching gain K_sw",
        "deg",
        lo=0.0,
        hi=K_SW_MAX_DEG,
        lo_open=True,
        required=True,
    ),
    Param(
        "alpha",
        0.1,
        "sliding-surface coefficient alpha",
        "",
        lo=0.0,
        hi=1.0,
        lo_open=True,
        hi_open=True,
        required=True,
    ),
    Param(
        "phi",
        0.04,
        "adaptation rate phi (ASMC)",
        "",
        lo=0.0,
        hi=PHI_MAX,
        lo_open=True,
        required=True,
    ),
    Param(
        "mode",
        "paper",
        "exact paper law, or with anti-windup and projection",
        "",
        type="choice",
        choices=("paper", "safe"),
        required=True,
    ),
    Param(
        "boundary_layer",
        None,
        "boundary layer Phi (safe mode); null: sign(s)",
        "deg",
        lo=0.0,
        hi=BOUNDARY_LAYER_MAX_DEG,
        lo_open=True,
        nullable=True,
    ),
    Param(
        "p_max",
        None,
        "projection bound on p_hat (safe mode); null: from the model",
        "deg",
        lo=0.0,
        hi=P_MAX_MAX_DEG,
        lo_open=True,
        nullable=True,
    ),
    U_MAX_PARAM,
)


@dataclass(frozen=True)
class ControllerConfig(ConfigBase):
    """Validated settings of the paper's law (kinds ``asmc`` and ``smc``).

    Parameters
    ----------
    kind : {"asmc", "smc"}
        ASMC (with the adaptive disturbance estimate) or the conventional SMC.
    k_sw : float
        Switching gain K_sw in degrees, in (0, 90].
    alpha : float
        Sliding-surface coefficient, 0 < alpha < 1.
    phi : float
        Adaptation rate, in (0, 10] (used by ASMC only, still validated).
    mode : {"paper", "safe"}
        Exact paper law, or the law with anti-windup, projection and optional boundary layer.
    boundary_layer : float or None
        Boundary-layer width Phi in degrees (> 0), safe mode only; None uses sign(s).
    p_max : float or None
        Projection bound on p_hat in degrees (> 0), safe mode only; None derives it from the model.
    u_max : float
        Command limit in volts, 0 < u_max <= 2.0 (the valves' range around u0).
    """

    KINDS: ClassVar[tuple[str, ...]] = ("asmc", "smc")
    PARAMS: ClassVar[tuple[Param, ...]] = SMC_PARAMS

    kind: Kind = "asmc"
    # Each default is its Param record's (SMC_PARAMS): written there only.
    k_sw: float = param_default(SMC_PARAMS, "k_sw")
    alpha: float = param_default(SMC_PARAMS, "alpha")
    phi: float = param_default(SMC_PARAMS, "phi")
    mode: Mode = param_default(SMC_PARAMS, "mode")  # noqa: RUF009 (a str: immutable)
    boundary_layer: float | None = param_default(SMC_PARAMS, "boundary_layer")
    p_max: float | None = param_default(SMC_PARAMS, "p_max")
    u_max: float = param_default(SMC_PARAMS, "u_max")

    def inactive_fields(self) -> dict[str, str]:
        """SMC: ``phi``, ``p_max`` (it has no p_hat); paper mode: ``boundary_layer``, ``p_max``."""
        out: dict[str, str] = {}
        if self.mode == "paper":
            why = "acts in safe mode only (mode is 'paper')"
            out["boundary_layer"] = why
            out["p_max"] = why
        if self.kind == "smc":
            out["phi"] = "SMC has no adaptive estimate p_hat (phi is ASMC's adaptation gain)"
            out["p_max"] = "SMC has no adaptive estimate p_hat to project"
        return out


#: Table II of the paper.
TABLE2_GAINS: dict[str, ControllerConfig] = {
    # ASMC's are the fields' defaults (K_sw 0.5, alpha 0.1, phi 0.04: SMC_PARAMS); SMC's K_sw
    # is 0.75, its alpha ASMC's.
    "asmc": ControllerConfig(kind="asmc"),
    "smc": ControllerConfig(kind="smc", k_sw=0.75),
}


def default_p_max(model: ArxModel, u_max: float = U_MAX_V) -> float:
    """Default projection bound on p_hat (deg): twice the most the command can offset per tick.

    A constant input-side disturbance d (V) enters eq. (3) as ``p = (b1 + b2) d``; the actuator
    can cancel at most ``|d| = u_max``, so estimates far beyond ``sum|b| u_max`` are windup.
    """
    return 2.0 * sum(abs(b) for b in model.b) * u_max


class SlidingModeController:
    """SMC / ASMC of Dao et al. (2023) in causal form, with readable internal terms.

    Parameters
    ----------
    config : ControllerConfig, optional
        Settings; Table II ASMC gains in paper mode by default.
    model : ArxModel, optional
        The design model (ARX(2, 2)); Table I by default.

    Examples
    --------
    >>> c = SlidingModeController()
    >>> u = c.step(r_k=0.0, r_next=0.1, y_k=0.0)
    >>> c.u == u == 2.0  # K_sw / b1 = 40 V saturates at u_max
    True
    """

    __slots__ = (
        "_a1",
        "_a2",
        "_adaptive",
        "_alpha",
        "_b1",
        "_b2",
        "_bl",
        "_config",
        "_initialised",
        "_k_sw",
        "_model",
        "_p_max",
        "_phi",
        "_safe",
        "_u_max",
        "_y_prev",
        "e",
        "p_hat",
        "s",
        "u",
        "u_raw",
    )

    def __init__(
        self, config: ControllerConfig | None = None, model: ArxModel = PAPER_MODEL
    ) -> None:
        self._config = config if config is not None else TABLE2_GAINS["asmc"]
        self._model = model
        self._apply()
        self.reset()

    # -- configuration ---------------------------------------------------------------------
    @property
    def config(self) -> ControllerConfig:
        """The settings in force."""
        return self._config

    @property
    def model(self) -> ArxModel:
        """The design model in force."""
        return self._model

    @property
    def p_max(self) -> float:
        """The projection bound on p_hat in force (deg); used in safe mode only."""
        return self._p_max

    def configure(self, config: ControllerConfig | None = None, **changes: object) -> None:
        """Change settings from the next tick on, keeping the state (bumpless).

        Parameters
        ----------
        config : ControllerConfig, optional
            A whole new configuration; otherwise ``changes`` are applied to the current one.
        **changes
            Field names of :class:`ControllerConfig` (``type`` is accepted for ``kind``).

        Raises
        ------
        GainError
            If a value is out of bounds; the configuration is then unchanged.
        """
        if config is not None and not isinstance(config, ControllerConfig):
            raise GainError("type", config.kind, "'asmc' or 'smc' for this law")
        new = config if config is not None else self._config.with_changes(**changes)
        self._config = new
        was_adaptive = self._adaptive
        self._apply()
        if was_adaptive and not self._adaptive:
            self.p_hat = 0.0  # SMC has no estimate (eq. 10)

    def set_model(self, model: ArxModel) -> None:
        """Switch the design model from the next tick on (state kept).

        Raises
        ------
        ValueError
            If the model is not ARX(2, 2) or |b1| < B1_MIN (:mod:`.design`).
        """
        check_design_model(model)
        self._model = model
        self._apply()

    def _apply(self) -> None:
        c = self._config
        m = self._model
        self._a1, self._a2 = m.a[0], m.a[1]
        self._b1, self._b2 = m.b[0], m.b[1]
        self._k_sw = float(c.k_sw)
        self._alpha = float(c.alpha)
        self._phi = float(c.phi)
        self._adaptive = c.kind == "asmc"
        self._safe = c.mode == "safe"
        self._u_max = float(c.u_max)
        self._bl = float(c.boundary_layer) if (c.boundary_layer and self._safe) else 0.0
        self._p_max = float(c.p_max) if c.p_max is not None else default_p_max(m, c.u_max)

    # -- state -------------------------------------------------------------------------------
    def reset(self, u_prev: float = 0.0) -> None:
        """Forget the history: e_{-1} = 0, p_hat_{-1} = 0, u_{-1} = 0, y_{-1} = y_0.

        ``u_prev`` is accepted for the :class:`~pam_control.controllers.base.Controller` protocol
        and ignored: the paper's law starts from u_{-1} = 0.
        """
        self.e = 0.0
        self.s = 0.0
        self.p_hat = 0.0
        self.u_raw = 0.0
        self.u = 0.0
        self._y_prev = 0.0
        self._initialised = False

    def get_state(self) -> tuple[float, float, float, float, bool]:
        """``(e_{k-1}, p_hat_{k-1}, u_{k-1}, y_{k-1}, initialised)``: enough to resume."""
        return (self.e, self.p_hat, self.u, self._y_prev, self._initialised)

    # -- the law -----------------------------------------------------------------------------
    def update(self, y_k: float, ref: RefWindow) -> float:
        """The protocol's tick: :meth:`step` with r_k and r_{k+1} from the preview."""
        return self.step(ref.at(0.0), ref.at(1.0), y_k)

    def signals(self) -> Mapping[str, float]:
        """e, s, p_hat, u_raw, u of the last tick."""
        return {"e": self.e, "s": self.s, "p_hat": self.p_hat, "u_raw": self.u_raw, "u": self.u}

    def step(self, r_k: float, r_next: float, y_k: float) -> float:
        """One tick of the law; returns the applied (clipped) command u_k in volts.

        Parameters
        ----------
        r_k : float
            Reference at tick k (deg).
        r_next : float
            Reference at tick k + 1 (deg), known in advance for a planned trajectory.
        y_k : float
            Measured angle at tick k (deg).
        """
        if not self._initialised:
            self._y_prev = y_k
            self._initialised = True
        e_prev = self.e
        u_prev = self.u
        alpha = self._alpha
        e = r_k - y_k
        s = e + alpha * e_prev
        p_prev = self.p_hat
        if self._adaptive:
            p_hat = p_prev - self._phi * s
        else:
            p_hat = 0.0
        if self._bl > 0.0:
            sw = s / self._bl
            sw = 1.0 if sw > 1.0 else (-1.0 if sw < -1.0 else sw)
        else:
            sw = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
        b1 = self._b1
        base = (
            r_next
            + self._a1 * y_k
            + self._a2 * self._y_prev
            - self._b2 * u_prev
            + alpha * e
            - s
            + self._k_sw * sw
        )
        u_raw = (base - p_hat) / b1
        if self._safe and self._adaptive:
            p_max = self._p_max
            if p_hat > p_max:
                p_hat = p_max
            elif p_hat < -p_max:
                p_hat = -p_max
            u_raw = (base - p_hat) / b1
            u_max = self._u_max
            # Conditional integration: if the command is saturated and this tick's adaptation
            # pushes it further into the limit, keep the previous estimate.
            if (
                (u_raw > u_max or u_raw < -u_max)
                and ((u_raw > 0.0) == ((p_prev - p_hat) / b1 > 0.0))
                and p_hat != p_prev
            ):
                p_hat = p_prev
                if p_hat > p_max:
                    p_hat = p_max
                elif p_hat < -p_max:
                    p_hat = -p_max
                u_raw = (base - p_hat) / b1
        u_max = self._u_max
        u = u_max if u_raw > u_max else (-u_max if u_raw < -u_max else u_raw)
        self.e = e
        self.s = s
        self.p_hat = p_hat
        self.u_raw = u_raw
        self.u = u
        self._y_prev = y_k
        return u


if TYPE_CHECKING:
    Arr = NDArray[np.float64]


@dataclass(frozen=True)
class BatchGains:
    """The settings of many runs of the law as arrays across runs, for :func:`law_batch`.

    Build it with :meth:`from_configs`; the fields mirror what
    :meth:`SlidingModeController._apply` derives for one run (a1..b2 the shared design model).
    """

    a1: float
    a2: float
    b1: float
    b2: float
    k_sw: Arr
    alpha: Arr
    phi: Arr
    adaptive: NDArray[np.bool_]
    safe_ad: NDArray[np.bool_]
    has_bl: NDArray[np.bool_]
    bl_div: Arr
    p_max: Arr
    u_max: Arr
    #: Derived once (:meth:`__post_init__`), so that a tick does no work that does not change:
    #: the negated bounds, and whether a mask is all-true or all-false (then ``law_batch``
    #: takes the one branch instead of computing both and selecting; the values are the same).
    neg_u_max: Arr = field(init=False, repr=False, compare=False)
    neg_p_max: Arr = field(init=False, repr=False, compare=False)
    all_adaptive: bool = field(init=False, repr=False, compare=False)
    any_bl: bool = field(init=False, repr=False, compare=False)
    all_bl: bool = field(init=False, repr=False, compare=False)
    any_safe_ad: bool = field(init=False, repr=False, compare=False)
    all_safe_ad: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        derived = {
            "neg_u_max": -self.u_max,
            "neg_p_max": -self.p_max,
            "all_adaptive": bool(self.adaptive.all()),
            "any_bl": bool(self.has_bl.any()),
            "all_bl": bool(self.has_bl.all()),
            "any_safe_ad": bool(self.safe_ad.any()),
            "all_safe_ad": bool(self.safe_ad.all()),
        }
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_configs(
        cls, configs: Sequence[ControllerConfig], model: ArxModel = PAPER_MODEL
    ) -> BatchGains:
        """One entry per configuration; ``model`` is the design model all runs share.

        Raises
        ------
        ValueError
            If the model is not ARX(2, 2) or b1 is (near) zero.
        """
        import numpy as np

        check_design_model(model)
        adaptive = np.array([c.kind == "asmc" for c in configs], dtype=bool)
        safe = np.array([c.mode == "safe" for c in configs], dtype=bool)
        bl = np.array(
            [
                float(c.boundary_layer) if (c.boundary_layer and c.mode == "safe") else 0.0
                for c in configs
            ]
        )
        has_bl = bl > 0.0
        return cls(
            a1=model.a[0],
            a2=model.a[1],
            b1=model.b[0],
            b2=model.b[1],
            k_sw=np.array([c.k_sw for c in configs], dtype=float),
            alpha=np.array([c.alpha for c in configs], dtype=float),
            phi=np.array([c.phi for c in configs], dtype=float),
            adaptive=adaptive,
            safe_ad=safe & adaptive,
            has_bl=has_bl,
            bl_div=np.where(has_bl, bl, 1.0),
            p_max=np.array(
                [
                    c.p_max if c.p_max is not None else default_p_max(model, c.u_max)
                    for c in configs
                ],
                dtype=float,
            ),
            u_max=np.array([c.u_max for c in configs], dtype=float),
        )


def law_batch(
    g: BatchGains,
    r_k: float | Arr,
    r_next: float | Arr,
    y_k: Arr,
    y_prev: Arr,
    e_prev: Arr,
    p_prev: Arr,
    u_prev: Arr,
) -> tuple[Arr, Arr, Arr, Arr, Arr]:
    """One tick of :meth:`SlidingModeController.step` for many runs at once (numpy arrays).

    The same law in the same order of operations, so each run equals the per-tick object's to
    the last bit (``tests/test_law_forms.py``). Call it under ``np.errstate(all="ignore")`` if
    runs may diverge.

    Parameters
    ----------
    g : BatchGains
        The runs' settings.
    r_k, r_next : float or ndarray
        Reference at ticks k and k + 1 (deg), shared or per run.
    y_k, y_prev : ndarray
        Measured angle at ticks k and k - 1 (deg); at the first tick ``y_prev = y_k``.
    e_prev, p_prev, u_prev : ndarray
        e_{k-1} (deg), p_hat_{k-1} (deg), u_{k-1} (V); zeros at the first tick.

    Returns
    -------
    e, s, p_hat, u_raw, u : ndarray
        Eq. (4), (5), (12), the unclipped and the applied command (V).
    """
    import numpy as np  # once loaded, a lookup in sys.modules per call; the package needs none

    # Every value is the per-tick step's, operation for operation. What makes this faster than
    # the plain transcription: np.clip(x, lo, hi) written as minimum(maximum(x, lo), hi) (the
    # same value, NaN included, without clip's dispatch), bounds negated once (BatchGains),
    # and a mask that is the same for every run selecting its branch instead of both
    # computed and np.where'd (benchmarks/bench_core.py).
    mx, mn, where = np.maximum, np.minimum, np.where
    alpha = g.alpha
    e = r_k - y_k
    s = e + alpha * e_prev
    if g.all_adaptive:
        p_hat = p_prev - g.phi * s
    else:
        p_hat = where(g.adaptive, p_prev - g.phi * s, 0.0)
    if not g.any_bl:
        sw = np.sign(s)
    elif g.all_bl:
        sw = mn(mx(s / g.bl_div, -1.0), 1.0)
    else:
        sw = where(g.has_bl, mn(mx(s / g.bl_div, -1.0), 1.0), np.sign(s))
    base = r_next + g.a1 * y_k + g.a2 * y_prev - g.b2 * u_prev + alpha * e - s + g.k_sw * sw
    b1, u_max, neg_u_max = g.b1, g.u_max, g.neg_u_max
    if g.any_safe_ad:
        p_max, neg_p_max = g.p_max, g.neg_p_max
        if g.all_safe_ad:
            p_hat = mn(mx(p_hat, neg_p_max), p_max)
        else:
            p_hat = where(g.safe_ad, mn(mx(p_hat, neg_p_max), p_max), p_hat)
        u_raw = (base - p_hat) / b1
        # Conditional integration, as in the per-tick step.
        freeze = (
            ((u_raw > u_max) | (u_raw < neg_u_max))
            & ((u_raw > 0.0) == ((p_prev - p_hat) / b1 > 0.0))
            & (p_hat != p_prev)
        )
        if not g.all_safe_ad:
            freeze &= g.safe_ad
        p_hat = where(freeze, mn(mx(p_prev, neg_p_max), p_max), p_hat)
    u_raw = (base - p_hat) / b1
    return e, s, p_hat, u_raw, mn(mx(u_raw, neg_u_max), u_max)
