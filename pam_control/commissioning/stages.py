"""A commissioning stage as data: what to run, and what it recorded.

The sequence (:func:`pam_control.commissioning.sequence.commissioning_steps`) asks for one stage
at a time as a :class:`StageSpec` -- the driver's kind, its command offsets or its controller, the
window, the reference, the length -- and receives the stage's :class:`StageRecord` back. A spec is
plain data (:meth:`StageSpec.to_dict` / :meth:`StageSpec.from_dict`, JSON-safe, exact for floats),
so it crosses to wherever the tick runs: the offline runner builds the driver in this process,
the live server's loop builds the very same driver from the same data in its own
(:meth:`StageSpec.build`). Nothing here knows a clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from ..controllers import ConfigBase, make_controller
from ..controllers.registry import config_from_dict
from ..loop import Sample
from ..model import ArxModel
from ..references import RampIn, Reference, Trajectory
from ..valves import U_MAX_V
from .drivers import ClosedLoopDriver, SequenceDriver, StageDriver, Window

__all__ = ["StageRecord", "StageReference", "StageSpec", "window_from_dict", "window_to_dict"]

#: A stage's ticks at most (10 min at 200 Hz): a spec beyond it is refused.
MAX_STAGE_TICKS = 120_000


class _Const:
    """A constant reference (deg)."""

    __slots__ = ("r",)

    def __init__(self, r: float) -> None:
        self.r = float(r)

    def value(self, t: float) -> float:
        return self.r


class _Offset:
    """A reference shifted by a constant (deg): the operator's reference about the window."""

    __slots__ = ("base", "d")

    def __init__(self, base: Trajectory, d: float) -> None:
        self.base = base
        self.d = float(d)

    def value(self, t: float) -> float:
        return self.base.value(t) + self.d


def _finite(name: str, v: object, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number (got {v!r})")
    if not lo <= v <= hi:
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}] (got {v!r})")
    return float(v)


def window_to_dict(w: Window) -> dict[str, float | int]:
    """Every field of a window (deg, V, s, ticks), exact."""
    return {**w.to_dict(), "slope_ticks": w.slope_ticks}


def window_from_dict(d: Mapping[str, Any]) -> Window:
    """A window from :func:`window_to_dict`'s form (its checks name the field)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"window must be an object (got {type(d).__name__})")
    known = {"center_deg", "half_width_deg", "bias_v", "du_limit_v", "t_stop_s", "slope_ticks"}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"window.{unknown[0]} is not a window field")
    return Window(**dict(d))


@dataclass(frozen=True)
class StageReference:
    """A stage's reference (deg) as data.

    ``base`` None: the constant ``offset_deg``. Else ``base(t) + offset_deg``, ramped in from
    ``ramp_from_deg`` over ``ramp_s`` (:class:`~pam_control.references.RampIn`).
    """

    offset_deg: float = 0.0
    base: Reference | None = None
    ramp_from_deg: float = 0.0
    ramp_s: float = 1.0

    def build(self) -> Trajectory:
        """The trajectory (a new object)."""
        if self.base is None:
            return _Const(self.offset_deg)
        return RampIn(_Offset(self.base, self.offset_deg), self.ramp_from_deg, self.ramp_s)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the base as its ``PUT /api/reference`` body)."""
        return {
            "offset_deg": self.offset_deg,
            "base": None if self.base is None else self.base.to_dict(),
            "ramp_from_deg": self.ramp_from_deg,
            "ramp_s": self.ramp_s,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StageReference:
        """From :meth:`to_dict`'s form (each field checked by name)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"reference must be an object (got {type(d).__name__})")
        base = d.get("base")
        if base is not None and not isinstance(base, Reference):
            if not isinstance(base, Mapping):
                raise ValueError("reference.base must be a reference body or null")
            base = Reference(**dict(base))
        return cls(
            offset_deg=_finite("reference.offset_deg", d.get("offset_deg", 0.0), -360, 360),
            base=base,
            ramp_from_deg=_finite(
                "reference.ramp_from_deg", d.get("ramp_from_deg", 0.0), -360, 360
            ),
            ramp_s=_finite("reference.ramp_s", d.get("ramp_s", 1.0), 0.0, 60.0),
        )


@dataclass(frozen=True)
class StageSpec:
    """One stage's driver, as data.

    Parameters
    ----------
    name : str
        The driver's name (``link``, ..., ``verification_small``, ``verification``,
        ``preset_hardware``).
    kind : {"sequence", "closed_loop"}
        :class:`~.drivers.SequenceDriver` (``offsets_v``) or :class:`~.drivers.ClosedLoopDriver`
        (``controller`` on ``model``, ``n_ticks``).
    reference : StageReference
        The stage's reference, on the stage's clock (t = 0 at its first tick).
    window : Window or None
        The window guard; None: none (the link stage, the verified loop).
    bias_v : float
        The command that holds the joint still (V): the sequence's base, and what the loop holds
        when the stage is stopped early.
    offsets_v : tuple of float
        A sequence's commands relative to ``bias_v`` (V), one a tick.
    controller : ConfigBase or None
        A closed loop's law.
    model : ArxModel or None
        Its design model (None: the law's default).
    u_prev_v : float
        The command the law starts from (``reset(u_prev)``, V).
    n_ticks : int
        A closed loop's length (ticks).
    u_max_v : float
        The command limit the live guard compares against (V).
    """

    name: str
    kind: Literal["sequence", "closed_loop"]
    reference: StageReference
    window: Window | None
    bias_v: float = 0.0
    offsets_v: tuple[float, ...] = ()
    controller: ConfigBase | None = None
    model: ArxModel | None = None
    u_prev_v: float = 0.0
    n_ticks: int = 0
    u_max_v: float = 2.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not 0 < len(self.name) <= 40:
            raise ValueError(f"name must be a string of 1 to 40 characters (got {self.name!r})")
        if self.kind not in ("sequence", "closed_loop"):
            raise ValueError(f"kind must be sequence or closed_loop (got {self.kind!r})")
        _finite("bias_v", self.bias_v, -U_MAX_V, U_MAX_V)
        _finite("u_prev_v", self.u_prev_v, -U_MAX_V, U_MAX_V)
        _finite("u_max_v", self.u_max_v, 0.0, U_MAX_V)
        if self.kind == "sequence":
            if not 1 <= len(self.offsets_v) <= MAX_STAGE_TICKS:
                raise ValueError(
                    f"offsets_v must hold 1 to {MAX_STAGE_TICKS} values (got {len(self.offsets_v)})"
                )
            lim = 2 * U_MAX_V
            for i, v in enumerate(self.offsets_v):  # one comparison a value: 6000 of them
                if v.__class__ is not float or not -lim <= v <= lim:  # NaN fails it too
                    _finite(f"offsets_v[{i}]", v, -lim, lim)
        else:
            if not isinstance(self.controller, ConfigBase):
                raise ValueError("controller must be a controller configuration (closed_loop)")
            n = self.n_ticks
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_STAGE_TICKS:
                raise ValueError(
                    f"n_ticks must be an integer in [1, {MAX_STAGE_TICKS}] (got {n!r})"
                )
            if self.model is not None and not isinstance(self.model, ArxModel):
                raise ValueError("model must be an ARX model or null")

    @property
    def max_ticks(self) -> int:
        """The stage's ticks at most (a window stop ends it earlier)."""
        return len(self.offsets_v) if self.kind == "sequence" else self.n_ticks

    def build(self, Ts: float) -> tuple[StageDriver, Trajectory]:
        """A new driver and reference for this stage at sample time ``Ts`` (s)."""
        ref = self.reference.build()
        if self.kind == "sequence":
            w = self.window if self.window is not None else Window(bias_v=self.bias_v)
            d: StageDriver = SequenceDriver(self.name, self.offsets_v, Ts, w)
            d.window = self.window
            return d, ref
        assert self.controller is not None
        if self.model is not None:
            ctrl = make_controller(self.controller, self.model)
        else:
            ctrl = make_controller(self.controller)
        ctrl.reset(u_prev=self.u_prev_v)
        d = ClosedLoopDriver(self.name, ctrl, self.n_ticks, Ts, self.window, u_max_v=self.u_max_v)
        return d, ref

    def to_dict(self) -> dict[str, Any]:
        """Plain data, JSON-safe and exact (floats as floats)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "reference": self.reference.to_dict(),
            "window": None if self.window is None else window_to_dict(self.window),
            "bias_v": self.bias_v,
            "offsets_v": list(self.offsets_v),
            "controller": None if self.controller is None else self.controller.to_dict(),
            "model": None
            if self.model is None
            else {"a": list(self.model.a), "b": list(self.model.b), "Ts": self.model.Ts},
            "u_prev_v": self.u_prev_v,
            "n_ticks": self.n_ticks,
            "u_max_v": self.u_max_v,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StageSpec:
        """From :meth:`to_dict`'s form (rebuilt, and so checked again; errors name the field)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a stage must be an object (got {type(d).__name__})")
        known = {
            "name", "kind", "reference", "window", "bias_v", "offsets_v", "controller", "model",
            "u_prev_v", "n_ticks", "u_max_v",
        }  # fmt: skip
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{unknown[0]} is not a stage field")
        ctrl = d.get("controller")
        if ctrl is not None and not isinstance(ctrl, ConfigBase):
            if not isinstance(ctrl, Mapping):
                raise ValueError("controller must be a controller body or null")
            ctrl = config_from_dict(ctrl, whole=True)
        model = d.get("model")
        if model is not None and not isinstance(model, ArxModel):
            if not isinstance(model, Mapping):
                raise ValueError("model must be {a, b, Ts} or null")
            model = ArxModel(
                a=tuple(float(x) for x in model["a"]),
                b=tuple(float(x) for x in model["b"]),
                Ts=float(model["Ts"]),
            )
        w = d.get("window")
        window = w if isinstance(w, Window) or w is None else window_from_dict(w)
        ref = d.get("reference", {})
        reference = ref if isinstance(ref, StageReference) else StageReference.from_dict(ref)
        offsets = d.get("offsets_v", ())
        if not isinstance(offsets, Sequence) or isinstance(offsets, str):
            raise ValueError("offsets_v must be a list of numbers (V)")
        return cls(
            name=d.get("name", ""),
            kind=d.get("kind", ""),
            reference=reference,
            window=window,
            bias_v=d.get("bias_v", 0.0),
            offsets_v=tuple(float(v) for v in offsets),
            controller=ctrl,
            model=model,
            u_prev_v=d.get("u_prev_v", 0.0),
            n_ticks=d.get("n_ticks", 0),
            u_max_v=d.get("u_max_v", 2.0),
        )


@dataclass
class StageRecord:
    """What a stage recorded, as the sequence reads it.

    Attributes
    ----------
    samples : list of Sample
        The stage's ticks (offline: with the hold ticks after an abort).
    theta, u : list of float
        What the driver saw and applied, one a tick (deg, V).
    stopped, aborted : str or None
        Why the window stopped the stage; why it was aborted (E-STOP, cancel, a trip).
    max_excursion_deg : float
        The largest |theta - centre| while the window applied (deg).
    link_before, link_after : dict or None
        The plant's ``link_stats()`` at the stage's start and end (None: a simulated plant).
    """

    samples: list[Sample]
    theta: list[float]
    u: list[float]
    stopped: str | None = None
    aborted: str | None = None
    max_excursion_deg: float = 0.0
    link_before: Any = None
    link_after: Any = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of_driver(
        cls,
        d: StageDriver,
        samples: list[Sample],
        link_before: Any = None,
        link_after: Any = None,
    ) -> StageRecord:
        """The record of a driver that has run (its own lists, not copies)."""
        return cls(
            samples=samples,
            theta=d.theta,
            u=d.u_log,
            stopped=d.stopped,
            aborted=d.aborted,
            max_excursion_deg=d.max_excursion_deg,
            link_before=link_before,
            link_after=link_after,
        )
