"""The one tick: ``plant.read -> controller.update -> plant.write``, and the safe state.

The simulator and the live server both call :func:`tick` (or :func:`guarded_tick`, its version
with the live loop's trip checks), so what is tested offline is what runs live. Time arrives as
the tick index k and the run's origin ``k_ref`` (the tick the run started at): the reference is
evaluated at the run time ``t = (k - k_ref) Ts``, and ``t`` is what a :class:`Sample` carries, so
every run starts at t = 0 with its reference at phase 0 while k stays the loop's tick counter.
Any :class:`~pam_control.controllers.Controller` kind runs here.

**Safe state.** While no law drives the valves (stopped, after an e-stop or a trip) each tick is a
:func:`hold_tick` with the command of a :class:`SafeState`:

- ``hold``: keep the valves at the command last applied -- its mean over the last
  ``hold_window_s`` (0.1 s: about what a regulator's own lag averages), so the law's reaction to
  the last noise sample, or a relay's last switch, is not what is held -- so a hanging load stays
  where it is;
- ``ramp``: move the command linearly to u = 0 (both muscles at P0) over ``ramp_s``;
- ``vent``: u = 0 at once (both muscles at P0: a hanging load swings the joint down).

:class:`SafePolicy` picks the mode per cause: an e-stop, a stop, a plant fault or a bad
measurement hold by default (nothing says the command is wrong, and dropping the load is the
hazard); a trip because theta ran beyond its limit, a diverging command or a loop error ramp to
P0 (the command in force is what drove the joint there, so it must not be held).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, NamedTuple

from . import names
from .controllers.base import Controller, RefWindow
from .plants.base import Plant
from .valves import valve_voltages

if TYPE_CHECKING:  # an annotation only: the trace columns import without the references
    from .references import Trajectory

__all__ = [
    "SAFE_MODES",
    "TRACE_COLUMNS",
    "TRIP_CAUSES",
    "CommandMean",
    "Guard",
    "SafePolicy",
    "SafeState",
    "Sample",
    "Trip",
    "guarded_tick",
    "hold_tick",
    "tick",
]

SafeMode = Literal["hold", "ramp", "vent"]
#: The safe-state modes (written in :mod:`pam_control.names`, for the command line).
SAFE_MODES: tuple[str, ...] = names.SAFE_MODES
#: Why the loop left control: the causes :class:`SafePolicy` maps to a mode.
TRIP_CAUSES: tuple[str, ...] = (
    "estop",
    "stop",
    "fault",
    "measurement",
    "theta_limit",
    "diverging",
    "loop_error",
    "runaway",
)


class Sample(NamedTuple):
    """One tick's record: the trace columns (deg, V, kg, s)."""

    k: int
    t: float
    ref: float
    theta: float
    e: float
    s: float
    p_hat: float
    u_raw: float
    u: float
    u1: float
    u2: float
    load_kg: float
    p_true: float


#: The trace columns, in order (the public contract): :class:`Sample`'s fields, the one list.
#: The trace CSV, the run database's samples table (:mod:`.runs.schema`), the WebSocket's samples
#: frames and its hello (which the dashboard takes them from) all follow it.
TRACE_COLUMNS: tuple[str, ...] = Sample._fields


class SafeState:
    """The command of the safe state, tick by tick.

    Parameters
    ----------
    mode : {"hold", "ramp", "vent"}
        See the module docstring.
    u_start : float
        The command applied when the safe state began (V).
    k_start : int
        Its first tick.
    ramp_ticks : int
        Ticks to reach u = 0 in ``ramp`` mode (>= 1).
    cause : str
        Why (one of :data:`TRIP_CAUSES`, or "reset").
    """

    __slots__ = ("cause", "k_start", "mode", "ramp_ticks", "u_start")

    def __init__(
        self,
        mode: SafeMode = "vent",
        u_start: float = 0.0,
        k_start: int = 0,
        ramp_ticks: int = 400,
        cause: str = "stop",
    ) -> None:
        if mode not in SAFE_MODES:
            raise ValueError(f"safe mode must be one of {', '.join(SAFE_MODES)} (got {mode!r})")
        self.mode = mode
        self.u_start = float(u_start) if math.isfinite(u_start) else 0.0
        self.k_start = int(k_start)
        self.ramp_ticks = max(1, int(ramp_ticks))
        self.cause = cause

    def command(self, k: int) -> float:
        """The command (V) at tick k."""
        if self.mode == "hold":
            return self.u_start
        if self.mode == "vent":
            return 0.0
        left = 1.0 - (k - self.k_start + 1) / self.ramp_ticks
        return self.u_start * left if left > 0.0 else 0.0

    def to_dict(self) -> dict[str, object]:
        """Mode, cause, start command (V) and tick."""
        return {
            "mode": self.mode,
            "cause": self.cause,
            "u_start": self.u_start,
            "k_start": self.k_start,
            "ramp_ticks": self.ramp_ticks,
        }


class CommandMean:
    """The mean of the last ``n`` applied commands (V), O(1) per tick: what ``hold`` holds.

    Parameters
    ----------
    n : int
        Window (ticks, >= 1).
    """

    __slots__ = ("_buf", "_i", "_n", "_sum")

    def __init__(self, n: int = 20) -> None:
        self._n = max(1, int(n))
        self.reset()

    def reset(self, u: float = 0.0) -> None:
        """Fill the window with ``u`` (V)."""
        self._buf = [float(u)] * self._n
        self._sum = float(u) * self._n
        self._i = 0

    def push(self, u: float) -> None:
        """Record one tick's applied command (V); a non-finite value counts as 0."""
        if not math.isfinite(u):
            u = 0.0
        i = self._i
        self._sum += u - self._buf[i]
        self._buf[i] = u
        self._i = (i + 1) % self._n
        if self._i == 0:  # re-add once per window so rounding cannot drift
            self._sum = math.fsum(self._buf)

    def mean(self) -> float:
        """The mean over the window (V)."""
        return self._sum / self._n


@dataclass(frozen=True)
class SafePolicy:
    """Which safe-state mode each cause gets.

    Parameters
    ----------
    estop : {"hold", "ramp", "vent"}
        For an e-stop (the operator's choice; ``hold`` by default).
    ramp_s : float
        Duration of a ``ramp`` to P0 (s), > 0.
    Ts : float
        Sample time (s).
    hold_window_s : float
        The held command is the mean of the applied commands over this window (s), in
        [Ts, 1]; the caller keeps it (:class:`CommandMean` of :attr:`hold_ticks`).
    """

    estop: SafeMode = "hold"
    ramp_s: float = 2.0
    Ts: float = 0.005
    hold_window_s: float = 0.1

    @property
    def hold_ticks(self) -> int:
        """:attr:`hold_window_s` in ticks."""
        return max(1, round(self.hold_window_s / self.Ts))

    def __post_init__(self) -> None:
        if self.estop not in SAFE_MODES:
            raise ValueError(f"estop must be one of {', '.join(SAFE_MODES)} (got {self.estop!r})")
        if not (math.isfinite(self.ramp_s) and 0.0 < self.ramp_s <= 60.0):
            raise ValueError(f"ramp_s must be in (0, 60] s (got {self.ramp_s!r})")
        if not (math.isfinite(self.hold_window_s) and self.Ts <= self.hold_window_s <= 1.0):
            raise ValueError(f"hold_window_s must be in [Ts, 1] s (got {self.hold_window_s!r})")

    def mode_for(self, cause: str) -> SafeMode:
        """The mode for ``cause`` (see the module docstring)."""
        if cause == "estop":
            return self.estop
        if cause in ("stop", "fault", "measurement", "runaway"):
            return "hold"  # runaway (the live guard): the command in force at the run's start
        if cause == "reset":
            return "vent"
        return "ramp"  # theta_limit, diverging, loop_error and anything unforeseen

    def enter(self, cause: str, u_last: float, k: int) -> SafeState:
        """The safe state for ``cause`` beginning at tick ``k`` from command ``u_last`` (V)."""
        return SafeState(self.mode_for(cause), u_last, k, round(self.ramp_s / self.Ts), cause=cause)


class Trip(str):
    """A trip reason (the message, as a str) with its ``cause`` and the safe state entered."""

    cause: str
    safe: SafeState

    def __new__(cls, message: str, cause: str, safe: SafeState) -> Trip:
        obj = super().__new__(cls, message)
        obj.cause = cause
        obj.safe = safe
        return obj


def _write(plant: Plant, u: float) -> None:
    if u == 0.0:
        plant.hold()
    else:
        plant.write(u)


def tick(
    k: int,
    plant: Plant,
    controller: Controller,
    reference: Trajectory,
    k_ref: int = 0,
) -> Sample:
    """Run tick k: read theta_k, compute u_k, write it.

    Parameters
    ----------
    k : int
        Tick index (the loop's counter).
    plant : Plant
        The rig.
    controller : Controller
        The law (its state advances).
    reference : Trajectory
        The trajectory.
    k_ref : int
        Tick at which the run started: its t = 0, the sample's ``t`` is ``(k - k_ref) Ts`` (s).

    Returns
    -------
    Sample
        What happened on this tick.
    """
    Ts = plant.Ts
    y = plant.read()
    p_true = plant.p_true
    kr = k - k_ref
    win = RefWindow(reference, kr, Ts)
    r = reference.value(kr * Ts)
    u = controller.update(y, win)
    plant.write(u)
    u1, u2 = valve_voltages(u)
    c = controller
    return Sample(k, kr * Ts, r, y, c.e, c.s, c.p_hat, c.u_raw, u, u1, u2, plant.load_kg, p_true)


def hold_tick(
    k: int, plant: Plant, reference: Trajectory, k_ref: int = 0, u: float = 0.0
) -> Sample:
    """A tick in the safe state: read theta_k, apply the safe command ``u`` (V), no control.

    ``u = 0`` is both muscles at P0 (:meth:`Plant.hold`); otherwise the valves keep ``u``
    (a :class:`SafeState`'s command). The controller is not stepped; e is still reported so the
    operator sees where the joint is.
    """
    Ts = plant.Ts
    y = plant.read()
    p_true = plant.p_true
    t = (k - k_ref) * Ts
    r = reference.value(t)
    _write(plant, u)
    u1, u2 = valve_voltages(u)
    nan = float("nan")
    return Sample(k, t, r, y, r - y, nan, nan, u, u, u1, u2, plant.load_kg, p_true)


@dataclass(frozen=True)
class Guard:
    """Trip limits checked by :func:`guarded_tick`.

    Parameters
    ----------
    theta_limit_deg : float
        |theta| beyond this trips (deg).
    u_raw_limit_v : float
        |u_raw| beyond this (or non-finite) is a diverging command (V).
    """

    theta_limit_deg: float = 90.0
    u_raw_limit_v: float = 1.0e4


def guarded_tick(
    k: int,
    plant: Plant,
    controller: Controller,
    reference: Trajectory,
    k_ref: int = 0,
    guard: Guard = Guard(),
    policy: SafePolicy = SafePolicy(),
    u_hold: float | None = None,
) -> tuple[Sample, Trip | None]:
    """:func:`tick` with the live loop's safety checks; returns ``(sample, trip)``.

    Before the law runs: a plant fault (``plant.fault`` not None, e.g. a stale link), a
    non-finite measurement or |theta| beyond the limit puts this very tick in the safe state
    ``policy`` gives that cause, starting from ``u_hold``. After the law: a non-finite or
    diverging ``u_raw`` is not written; the tick applies the safe state (``diverging``: a ramp to
    P0). ``trip`` is None when all is well; else its text is the reason, ``trip.cause`` the cause
    and ``trip.safe`` the :class:`SafeState` to keep from the next tick. ``u_hold`` is the
    command a safe state starts from (V): the caller's :class:`CommandMean` of the applied
    commands; None for the controller's last command.
    """
    u_last = controller.u if u_hold is None else u_hold
    fault = plant.fault
    if fault is not None:
        trip = Trip(str(fault), "fault", policy.enter("fault", u_last, k))
        return hold_tick(k, plant, reference, k_ref, trip.safe.command(k)), trip
    Ts = plant.Ts
    y = plant.read()
    if not math.isfinite(y):
        return _trip_after_read(k, plant, reference, k_ref, y, policy, u_last, "measurement",
                                f"non-finite measurement {y}")  # fmt: skip
    if abs(y) > guard.theta_limit_deg:
        reason = f"theta {y:.2f} deg beyond the limit {guard.theta_limit_deg:g} deg"
        return _trip_after_read(k, plant, reference, k_ref, y, policy, u_last, "theta_limit",
                                reason)  # fmt: skip
    fault = plant.fault
    if fault is not None:
        return _trip_after_read(k, plant, reference, k_ref, y, policy, u_last, "fault",
                                str(fault))  # fmt: skip
    p_true = plant.p_true
    kr = k - k_ref
    win = RefWindow(reference, kr, Ts)
    r = reference.value(kr * Ts)
    c = controller
    u = c.update(y, win)
    if not math.isfinite(c.u_raw) or abs(c.u_raw) > guard.u_raw_limit_v:
        st = policy.enter("diverging", u_last, k)
        us = st.command(k)
        _write(plant, us)
        u1, u2 = valve_voltages(us)
        s = Sample(k, kr * Ts, r, y, c.e, c.s, c.p_hat, c.u_raw, us, u1, u2, plant.load_kg, p_true)
        return s, Trip(f"diverging command u_raw={c.u_raw:.4g} V", "diverging", st)
    plant.write(u)
    u1, u2 = valve_voltages(u)
    s = Sample(k, kr * Ts, r, y, c.e, c.s, c.p_hat, c.u_raw, u, u1, u2, plant.load_kg, p_true)
    return s, None


def _trip_after_read(
    k: int,
    plant: Plant,
    reference: Trajectory,
    k_ref: int,
    y: float,
    policy: SafePolicy,
    u_last: float,
    cause: str,
    reason: str,
) -> tuple[Sample, Trip]:
    Ts = plant.Ts
    st = policy.enter(cause, u_last, k)
    u = st.command(k)
    t = (k - k_ref) * Ts
    r = reference.value(t)
    _write(plant, u)
    u1, u2 = valve_voltages(u)
    nan = float("nan")
    s = Sample(k, t, r, y, r - y, nan, nan, u, u, u1, u2, plant.load_kg, plant.p_true)
    return s, Trip(reason, cause, st)
