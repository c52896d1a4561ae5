"""Per-tick stage drivers with the window guard: what runs a commissioning stage, tick by tick.

A driver stands in for the controller inside the one tick (:func:`pam_control.loop.tick` or
:func:`~pam_control.loop.guarded_tick`): it has ``update(y_k, ref) -> u_k`` and the attributes
the tick reads (``e``, ``s``, ``p_hat``, ``u_raw``, ``u``), so the simulator and the live server
run the same driver through the same guards (plant fault, non-finite or out-of-range theta). It
records what it saw (``theta``, ``u``, one value a tick, Python floats) for the stage's
estimator, and it is finished when :attr:`StageDriver.finished` says so. Nothing here knows a
clock: time is the driver's tick count times Ts.

**The window guard** (:class:`Window`): until the closed loop is verified, theta stays within
``center +/- half_width`` and ``|u - bias|`` within ``du_limit``. A command beyond the limit is
never applied (the driver clips it and says so). Each tick the driver predicts where the joint
is going -- ``theta + v * t_stop``, v the least-squares slope of the last readings -- and when
that would cross the window it stops *before* the joint does: from that tick on it commands the
bias (the command that held the joint still) until the joint has settled, then finishes, with
:attr:`StageDriver.stopped` saying why. The same happens on :meth:`StageDriver.abort` (E-STOP or
a cancel; checked on every tick) except that an abort leaves at once: the caller's safe state
takes over.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..controllers.base import Controller, RefWindow
from ..guard import SaturationGuard

__all__ = ["ClosedLoopDriver", "SequenceDriver", "StageDriver", "Window"]


@dataclass(frozen=True)
class Window:
    """Where the joint may go, and how far the command may move, until the loop is verified.

    Parameters
    ----------
    center_deg : float
        The middle (deg): where the joint rested when the sequence started.
    half_width_deg : float
        theta stays within ``center_deg +/- half_width_deg`` (deg), > 0.
    bias_v : float
        The command that holds the joint still (V).
    du_limit_v : float
        ``|u - bias_v|`` stays within this (V), in (0, 2].
    t_stop_s : float
        The prediction horizon (s): a stage stops when ``theta + v t_stop`` would leave the
        window. It covers the dead time and the joint's braking once the command returns to the
        bias (>= 0).
    slope_ticks : int
        Readings the rate v is fitted over (>= 2).
    """

    center_deg: float = 0.0
    half_width_deg: float = 10.0
    bias_v: float = 0.0
    du_limit_v: float = 0.3
    t_stop_s: float = 0.2
    slope_ticks: int = 8

    def __post_init__(self) -> None:
        if not math.isfinite(self.center_deg):
            raise ValueError(f"center_deg must be finite (got {self.center_deg!r})")
        if not (math.isfinite(self.half_width_deg) and 0.0 < self.half_width_deg <= 90.0):
            raise ValueError(f"half_width_deg must be in (0, 90] deg (got {self.half_width_deg!r})")
        if not (math.isfinite(self.bias_v) and abs(self.bias_v) <= 2.0):
            raise ValueError(f"bias_v must be in [-2, 2] V (got {self.bias_v!r})")
        if not (math.isfinite(self.du_limit_v) and 0.0 < self.du_limit_v <= 2.0):
            raise ValueError(f"du_limit_v must be in (0, 2] V (got {self.du_limit_v!r})")
        if not (math.isfinite(self.t_stop_s) and 0.0 <= self.t_stop_s <= 5.0):
            raise ValueError(f"t_stop_s must be in [0, 5] s (got {self.t_stop_s!r})")
        if not (isinstance(self.slope_ticks, int) and 2 <= self.slope_ticks <= 200):
            raise ValueError(
                f"slope_ticks must be an integer in [2, 200] (got {self.slope_ticks!r})"
            )

    @property
    def lo_deg(self) -> float:
        """The lower edge (deg)."""
        return self.center_deg - self.half_width_deg

    @property
    def hi_deg(self) -> float:
        """The upper edge (deg)."""
        return self.center_deg + self.half_width_deg

    def to_dict(self) -> dict[str, float]:
        """The window's settings (deg, V, s)."""
        return {
            "center_deg": self.center_deg,
            "half_width_deg": self.half_width_deg,
            "bias_v": self.bias_v,
            "du_limit_v": self.du_limit_v,
            "t_stop_s": self.t_stop_s,
        }


class StageDriver:
    """The common part of a stage driver: recording, the window guard, settling and abort.

    Parameters
    ----------
    name : str
        The stage's name.
    Ts : float
        Sample time (s).
    window : Window or None
        The window guard; None: no window (the closed loop has been verified).
    settle_ticks : int
        After a window stop, ticks at the bias at most before the driver finishes (it finishes
        earlier once the joint has settled: |v| below 1 deg/s).
    """

    def __init__(
        self, name: str, Ts: float, window: Window | None, settle_ticks: int = 200
    ) -> None:
        self.name = name
        self.Ts = float(Ts)
        self.window = window
        self.settle_ticks = int(settle_ticks)
        self.theta: list[float] = []
        self.u_log: list[float] = []
        self.stopped: str | None = None
        self.aborted: str | None = None
        self.clipped = 0
        self.max_excursion_deg = 0.0
        self._done = False
        self._settle = 0
        nan = math.nan
        self.e = self.s = self.p_hat = nan
        self.u_raw = self.u = window.bias_v if window is not None else 0.0

    # -- what a tick function needs --------------------------------------------------------

    @property
    def finished(self) -> bool:
        """True once the stage has run its course, been stopped and settled, or aborted."""
        return self._done

    @property
    def ticks(self) -> int:
        """Ticks run."""
        return len(self.theta)

    def abort(self, reason: str = "aborted") -> None:
        """Stop at once (E-STOP, cancel, a trip): finished from now; the caller's safe state."""
        if self.aborted is None:
            self.aborted = reason
        self._done = True

    def update(self, y_k: float, ref: RefWindow) -> float:
        """One tick: record theta (deg), check the window, return the command u_k (V)."""
        self.theta.append(y_k)
        w = self.window
        r = ref.at(0.0)
        self.e = r - y_k
        if self._done:  # finished or aborted: hold what was applied (the caller moves on)
            return self._apply(self.u)
        if w is not None:
            self.max_excursion_deg = max(self.max_excursion_deg, abs(y_k - w.center_deg))
            if self.stopped is None:
                why = self._window_check(y_k, w)
                if why is not None:
                    self.stopped = why
            if self.stopped is not None:
                self._settle += 1
                if self._settle >= self.settle_ticks or (
                    self._settle > w.slope_ticks and abs(self._rate(w.slope_ticks)) < 1.0
                ):
                    self._done = True
                return self._apply(w.bias_v)
        u = self.command(y_k, ref)
        if w is not None:
            lo, hi = w.bias_v - w.du_limit_v, w.bias_v + w.du_limit_v
            if u > hi or u < lo:
                self.clipped += 1
                u = hi if u > hi else lo
        return self._apply(u)

    # -- for subclasses --------------------------------------------------------------------

    def command(self, y_k: float, ref: RefWindow) -> float:  # pragma: no cover - overridden
        """The stage's own command this tick (V)."""
        raise NotImplementedError

    def _finish(self) -> None:
        self._done = True

    # -- internals -------------------------------------------------------------------------

    def _apply(self, u: float) -> float:
        self.u_raw = u
        self.u = u
        self.u_log.append(u)
        return u

    def _rate(self, n: int) -> float:
        """Least-squares slope of the last n readings (deg/s); 0 with fewer than 2."""
        th = self.theta
        m = min(n, len(th))
        if m < 2:
            return 0.0
        xm = (m - 1) / 2.0
        ym = math.fsum(th[-m:]) / m
        num = 0.0
        den = 0.0
        for j in range(m):
            dx = j - xm
            num += dx * (th[len(th) - m + j] - ym)
            den += dx * dx
        return num / den / self.Ts

    def _window_check(self, y: float, w: Window) -> str | None:
        if y < w.lo_deg or y > w.hi_deg:
            return f"theta {y:.2f} deg outside the window [{w.lo_deg:.1f}, {w.hi_deg:.1f}] deg"
        v = self._rate(w.slope_ticks)
        pred = y + v * w.t_stop_s
        if pred < w.lo_deg or pred > w.hi_deg:
            return (
                f"stopped before the window: theta {y:.2f} deg at {v:+.1f} deg/s would reach "
                f"{pred:.1f} deg within {w.t_stop_s:.2f} s (window [{w.lo_deg:.1f}, "
                f"{w.hi_deg:.1f}] deg)"
            )
        return None


class SequenceDriver(StageDriver):
    """An open-loop stage: the command is ``bias + offsets[i]`` on its i-th tick (V).

    Parameters
    ----------
    name : str
        The stage's name.
    offsets_v : sequence of float
        The command relative to the window's bias, one per tick (V).
    Ts : float
        Sample time (s).
    window : Window
        The window guard (its ``bias_v`` is what the offsets are added to).
    """

    def __init__(self, name: str, offsets_v: Sequence[float], Ts: float, window: Window) -> None:
        super().__init__(name, Ts, window)
        self.offsets = [float(v) for v in offsets_v]
        self._i = 0
        self._bias = window.bias_v

    def command(self, y_k: float, ref: RefWindow) -> float:
        """``bias + offsets[i]`` (V); finished after the last."""
        i = self._i
        self._i = i + 1
        if self._i >= len(self.offsets):
            self._finish()
        return self._bias + self.offsets[i] if i < len(self.offsets) else self._bias


class ClosedLoopDriver(StageDriver):
    """A closed-loop stage: a controller drives the valves for ``n_ticks``, guarded.

    The window guard applies when ``window`` is given (small-amplitude verification); the live
    guard (:class:`~pam_control.guard.SaturationGuard`) always: a trip aborts the stage.

    Parameters
    ----------
    name : str
        The stage's name.
    controller : Controller
        The law (its own limits in force; the window's ``du_limit_v`` on top).
    n_ticks : int
        How long (ticks, >= 1).
    Ts : float
        Sample time (s).
    window : Window or None
        The window guard, or None once the loop has been verified.
    guard : SaturationGuard or None
        The live guard; None: a new one at Ts.
    u_max_v : float
        The command limit the live guard compares against (V).
    """

    def __init__(
        self,
        name: str,
        controller: Controller,
        n_ticks: int,
        Ts: float,
        window: Window | None = None,
        guard: SaturationGuard | None = None,
        u_max_v: float = 2.0,
    ) -> None:
        super().__init__(name, Ts, window)
        if n_ticks < 1:
            raise ValueError(f"n_ticks must be >= 1 (got {n_ticks!r})")
        self.controller = controller
        self.n_ticks = int(n_ticks)
        self.guard = guard if guard is not None else SaturationGuard(Ts)
        self.u_max_v = float(u_max_v)
        self.r_log: list[float] = []
        self.u_raw_log: list[float] = []
        self.trip: str | None = None
        self._i = 0

    def command(self, y_k: float, ref: RefWindow) -> float:
        """The controller's command (V); the live guard checked on it."""
        c = self.controller
        u = c.update(y_k, ref)
        self.s, self.p_hat = c.s, c.p_hat
        r = ref.at(0.0)
        self.r_log.append(r)
        self.u_raw_log.append(c.u_raw)
        self._i += 1
        trip = self.guard.update(y_k, r, u, self.u_max_v)
        if trip is not None:
            self.trip = trip
            self.abort(f"live guard: {trip}")
        elif self._i >= self.n_ticks:
            self._finish()
        return u
