"""The live loop service: the 200 Hz control loop, run control, safety, and the command queue.

One object owns the plant, the controller and the reference. Ticks run on a dedicated timing
thread sleeping to absolute deadlines (``timing="thread"``, the default, chosen by measurement:
see docs/server.md), or as an asyncio task (``"asyncio"``), or only when :meth:`LoopService.step`
is called (``"manual"``, for deterministic tests). Every tick is
:func:`pam_control.loop.guarded_tick` while running and :func:`pam_control.loop.hold_tick`
otherwise -- the same tick code the simulator runs.

Changes never touch the loop's objects directly: each is a command (:mod:`server.port.commands`)
handed to :meth:`LoopService.send` and executed by :meth:`LoopService.execute` at the next tick
boundary (before tick k), so a change is atomic with respect to ticks and its reply names k.
This class is the loop core and, in this process, its own :class:`~server.port.port.LoopPort`;
the loop process runs the same core and executes the same commands through the same method.
The loop emits its samples and events into an outbox that the WebSocket hub drains (the loop
never awaits anything).

States: ``stopped`` (the safe state after a stop: the valves keep the last command), ``running``
(the law drives the valves, or an open-loop sequence does), ``safe`` (the safe state after an
e-stop, a trip or a plant fault, with an alarm raised). Only an explicit start leaves ``stopped``
or ``safe``. While no law drives the valves each tick applies the command of a
:class:`~pam_control.loop.SafeState`, whose mode (hold, ramp to P0, vent) the
:class:`~pam_control.loop.SafePolicy` picks per cause.

A start is bumpless: the law is reset with the command the safe state applies now
(``reset(u_prev)``) and, unless ``start_ramp_s`` is 0, the reference the run follows ramps in from
the angle measured at the run's first tick (:class:`~pam_control.references.RampIn`), so neither
the command nor the reference steps. Every tick feeds a
:class:`~pam_control.metrics.CommandHealth` with the applied command (saturated: the law asked
for more than its ``u_max``), reset at each run start.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal, TypeVar, cast

from pam_control.commissioning.drivers import StageDriver
from pam_control.commissioning.stages import StageSpec
from pam_control.controllers import (
    ConfigBase,
    Controller,
    GainError,
    RefWindow,
    patch_config,
    spec,
    switch_controller,
)
from pam_control.guard import SaturationGuard
from pam_control.loop import (
    SAFE_MODES,
    TRIP_CAUSES,
    CommandMean,
    Guard,
    SafePolicy,
    SafeState,
    Sample,
    Trip,
    guarded_tick,
    hold_tick,
)
from pam_control.metrics import CommandHealth
from pam_control.model import ArxModel
from pam_control.plants.base import Plant
from pam_control.references import Blend, RampIn, Reference, Trajectory
from pam_control.scenario import EVENTS_PER_TICK_MAX, Experiment, ExperimentError
from pam_control.scenario import Event as ScheduledEvent
from pam_control.valves import U_MAX_V
from server.port.commands import (
    ACTOR,
    Annotate,
    Applied,
    CancelStage,
    Command,
    ControllerReply,
    Emit,
    EStop,
    ModelReply,
    OpenLoopHandle,
    PatchController,
    RaiseAlarm,
    Reset,
    RunReply,
    RunStage,
    RunState,
    SetController,
    SetLoad,
    SetModel,
    SetOpenLoop,
    SetReference,
    SetSafety,
    StageHandle,
    Start,
    StartExperiment,
    Stop,
    check_ramp_s,
)
from server.port.events import (
    AlarmEvent,
    AnyEvent,
    ControllerEvent,
    Event,
    EventStamp,
    LoadEvent,
    ModelEvent,
    OpenLoopEvent,
    OtherEvent,
    ReferenceEvent,
    RunAction,
    RunEvent,
    RunSettings,
    SafetyEvent,
)
from server.port.port import Listener, LoopStatus
from server.port.timing import DeadlineScheduler, SnapshotCache, TimingStats

__all__ = [
    "BOUNDARY_BUDGET_NS",
    "BOUNDARY_MAX_COMMANDS",
    "BOUNDARY_MAX_EVENTS",
    "EVENTS_IN_STATUS",
    "Applied",
    "CommandError",
    "Listener",
    "LoopService",
    "OpenLoopAbortedError",
    "OpenLoopHandle",
    "PaperModeError",
    "ServiceStoppedError",
    "State",
    "check_experiment",
]

log = logging.getLogger("pam_control.server")

R = TypeVar("R")

State = RunState
#: The reason of the stop that ends an experiment's run at its duration.
EXPERIMENT_DONE = "experiment done"
#: Work begun at one tick boundary (queued commands, then an experiment's due events) stops
#: once this much time has passed since the boundary began (ns, ``time.perf_counter_ns``); the
#: rest is carried to the following boundaries, in order. Each queue still makes progress (one
#: item) at every boundary, and e-stops are outside the bound (always applied, first). Chosen
#: from the measured cost of one command (25-160 us; docs/server.md, "Bounded work at a tick
#: boundary"): a fifth of the 5 ms period.
BOUNDARY_BUDGET_NS = 1_000_000
#: Ordinary commands executed at one boundary, at most (e-stops not counted).
BOUNDARY_MAX_COMMANDS = 16
#: An experiment's events applied at one boundary, at most: as many as one tick may hold
#: (:data:`pam_control.scenario.EVENTS_PER_TICK_MAX`), so a valid schedule is on time by count.
BOUNDARY_MAX_EVENTS = EVENTS_PER_TICK_MAX
#: An experiment's events in the status (``experiment.events``), at most: a window around the
#: first pending one (``events_from`` is the first one's index, ``events_total`` all of them).
EVENTS_IN_STATUS = 64


class CommandError(Exception):
    """A command that cannot be applied in the current state (HTTP 409 by default)."""

    status_code = 409


class ServiceStoppedError(CommandError):
    """The loop is not running (shutting down); HTTP 503."""

    status_code = 503


class PaperModeError(CommandError):
    """The paper's mode on a plant that is not simulated, without the confirmation; HTTP 409."""


def paper_mode_message(plant_name: str, flag: str = "?confirm=paper") -> str:
    """Why the paper's mode needs a confirmation on a real rig, naming ``flag``."""
    return (
        f"mode 'paper' on a real rig (plant {plant_name!r} is not simulated): the paper's law "
        "has no anti-windup and no projection, so its adaptive estimate winds up while the "
        "command is saturated (and K_sw / b1 = 40 V drives the valves bang-bang); use mode "
        f"'safe' or the 'hardware' preset, or confirm with {flag}"
    )


class _StartRamp:
    """The reference of a run's first ``ramp_s``: :class:`RampIn` from the first measurement.

    Unbound until :meth:`bind` gives it the angle read at the run's first tick (before the law
    runs), so the ramp starts exactly where the joint is.
    """

    __slots__ = ("_ramp", "base", "end_tick", "ramp_s")

    def __init__(self, base: Trajectory, ramp_s: float, Ts: float) -> None:
        self.base = base
        self.ramp_s = float(ramp_s)
        # The last tick whose preview can still reach into the ramp (the laws look a few ticks
        # back and ahead); from it on the reference is the base alone.
        self.end_tick = math.ceil(self.ramp_s / Ts) + 2
        self._ramp: RampIn | None = None

    @property
    def bound(self) -> bool:
        """True once the start angle is known."""
        return self._ramp is not None

    def bind(self, theta_deg: float) -> None:
        """Ramp in from ``theta_deg`` (deg); a non-finite angle (a trip follows) means none."""
        start = theta_deg if math.isfinite(theta_deg) else self.base.value(0.0)
        self._ramp = RampIn(self.base, start, self.ramp_s)

    def value(self, t: float) -> float:
        """r(t) (deg)."""
        ramp = self._ramp
        return ramp.value(t) if ramp is not None else self.base.value(t)


class _BindOnRead:
    """The plant for a run's first tick: its measurement also binds the start ramp."""

    __slots__ = ("_plant", "_ramp")

    def __init__(self, plant: Plant, ramp: _StartRamp) -> None:
        self._plant = plant
        self._ramp = ramp

    def read(self) -> float:
        y = self._plant.read()
        self._ramp.bind(y)
        return y

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)


class _ExperimentRun:
    """An experiment's schedule and progress, loop side.

    ``pending`` holds the events not applied yet, by absolute tick (``k_start`` + the run tick);
    the loop applies each at its boundary and stops the run at ``k_start + n_ticks``. Events
    beyond one boundary's bound (:data:`BOUNDARY_MAX_EVENTS`, :data:`BOUNDARY_BUDGET_NS`) stay
    at the head of ``pending`` and are applied, in order, at the following boundaries: their
    ``applied`` tick is then later than their scheduled one (``late`` counts them).
    """

    __slots__ = (
        "_view",
        "applied",
        "body",
        "ended",
        "exp",
        "k_end",
        "k_start",
        "late",
        "pending",
        "reason",
        "restore",
        "restored",
        "run_id",
    )

    def __init__(self, exp: Experiment, body: dict[str, Any], k_start: int, run_id: int) -> None:
        self.exp = exp
        self.body = body
        self.k_start = k_start
        self.run_id = run_id
        self.pending: deque[tuple[int, int, ScheduledEvent]] = deque(
            (k_start + ev.k, i, ev) for i, ev in enumerate(exp.events)
        )
        #: Index of each event -> the absolute tick it was applied at.
        self.applied: dict[int, int] = {}
        #: Events applied after their scheduled tick (carried over a boundary's bound).
        self.late = 0
        self._view: tuple[tuple[int, float], tuple[int, list[dict[str, Any]]]] | None = None
        self.ended: str | None = None
        self.reason: str | None = None
        self.k_end: int | None = None
        #: What the experiment changes and puts back when it ends: the controller (and its
        #: preset), the reference and (a simulated plant's) load from before it started.
        self.restore: dict[str, Any] | None = None
        #: What was put back when it ended (``controller``, ``reference``, ``load_kg``), or
        #: why not (``error``); None while it runs.
        self.restored: dict[str, Any] | None = None

    @property
    def running(self) -> bool:
        return self.ended is None

    def to_dict(self, k_now: int, Ts: float) -> dict[str, Any]:
        """Plain data: what ``GET /api/experiments/current`` shows."""
        exp = self.exp
        last = self.k_end if self.k_end is not None else k_now
        lo, events = self._events_view(Ts)
        return {
            "name": exp.name,
            "label": exp.label,
            "run_id": self.run_id,
            "state": "running" if self.ended is None else "ended",
            "ended": self.ended,
            "reason": self.reason,
            "k_start": self.k_start,
            "k_end": self.k_end,
            "n_ticks": exp.n_ticks,
            "duration_s": exp.duration_s,
            "run_ticks_done": min(exp.n_ticks, last - self.k_start),
            "t": min(exp.n_ticks, last - self.k_start) * Ts,
            "events_late": self.late,
            "events_total": len(exp.events),
            "events_applied": len(self.applied),
            "events_from": lo,
            "events": events,
            "restored": self.restored,
        }

    def _events_view(self, Ts: float) -> tuple[int, list[dict[str, Any]]]:
        """The index of the first event shown and the events shown, each with its ticks.

        At most :data:`EVENTS_IN_STATUS` of them: the window from a few before the first
        pending one (events are applied in order) on. A status carries this several times a
        second and an experiment may hold 10,000 events: 1900 of them made a 195 KB status
        that took 11 ms to encode (up to 195 ms on a loaded machine), at every push. Every
        event, with the tick it was applied at, is in the run's record. Rebuilt only when one
        more was applied.
        """
        key = (len(self.applied), Ts)
        if self._view is not None and self._view[0] == key:
            return self._view[1]
        events = self.exp.events
        n = len(events)
        lo = max(0, min(len(self.applied) - EVENTS_IN_STATUS // 4, n - EVENTS_IN_STATUS))
        k_start = self.k_start
        applied = self.applied
        view = []
        for i in range(lo, min(n, lo + EVENTS_IN_STATUS)):
            ev = events[i]
            at = applied.get(i)
            view.append(
                {
                    "index": i,
                    "k": ev.k,
                    "t": ev.k * Ts,
                    "k_abs": k_start + ev.k,
                    "kind": ev.kind,
                    "value": dict(ev.value),
                    "applied_k": None if at is None else at - k_start,
                    # Ticks after its own that it was applied at (0: on time; None: not yet).
                    "late_ticks": None if at is None else at - k_start - ev.k,
                }
            )
        self._view = (key, (lo, view))
        return lo, view


class OpenLoopAbortedError(Exception):
    """An open-loop sequence ended before its last value (stop, e-stop, trip, reset)."""


class _OpenLoopDriver:
    """Stands in for the controller inside ``guarded_tick``: u_k comes from a sequence.

    It has the attributes ``guarded_tick`` reads (e, s, p_hat, u_raw), so the open-loop drive
    goes through exactly the same guard (plant fault, non-finite or out-of-range theta) as the
    law. ``s`` and ``p_hat`` are NaN: there is no law.
    """

    __slots__ = ("e", "handle", "i", "p_hat", "s", "seq", "u", "u_raw")

    def __init__(self, seq: list[float], handle: OpenLoopHandle) -> None:
        self.seq = seq
        self.handle = handle
        self.i = 0
        nan = math.nan
        self.e = self.s = self.p_hat = nan
        self.u_raw = self.u = 0.0

    def update(self, y_k: float, ref: RefWindow) -> float:
        return self.step(ref.at(0.0), ref.at(1.0), y_k)

    def step(self, r_k: float, r_next: float, y_k: float) -> float:
        u = self.seq[self.i]
        self.i += 1
        self.e = r_k - y_k
        self.u_raw = u
        self.u = u
        return u

    @property
    def finished(self) -> bool:
        return self.i >= len(self.seq)


class _StageRun:
    """A commissioning stage in the loop: its driver in place of the controller, its handle."""

    __slots__ = ("closed", "driver", "handle", "link_before", "name", "run", "spec")

    def __init__(
        self, spec: StageSpec, driver: StageDriver, handle: StageHandle, link_before: Any
    ) -> None:
        self.spec = spec
        self.name = spec.name
        self.driver = driver
        self.handle = handle
        self.closed = spec.kind == "closed_loop"
        self.link_before = link_before
        self.run: int | None = None

    def hold_command(self) -> float:
        """What holds the joint still after the stage (V): the window's bias, else the stage's
        first command (what it started from), else its bias."""
        d = self.driver
        if d.window is not None:
            return d.window.bias_v
        if d.u_log:
            return d.u_log[0]
        return self.spec.bias_v


def _settle(fut: asyncio.Future[Any], value: Any = None, exc: BaseException | None = None) -> None:
    """Resolve a future from any thread (no-op if it was cancelled meanwhile)."""

    def _do() -> None:
        if fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(value)

    loop = fut.get_loop()
    try:
        running = asyncio.get_running_loop()
    except RuntimeError:  # the timing thread: no running loop here
        running = None
    if running is loop:
        _do()
        return
    with contextlib.suppress(RuntimeError):  # the event loop is closed: nobody is waiting
        loop.call_soon_threadsafe(_do)


class LoopService(SnapshotCache):
    """The live loop: ticks, run control, safety, the command queue and the outbox.

    Parameters
    ----------
    plant : Plant
        The rig (simulated or real).
    controller : Controller
        The law (any kind of :data:`pam_control.controllers.KINDS`).
    reference : Reference
        The initial reference trajectory.
    guard : Guard
        Trip limits for ``guarded_tick``.
    timing : {"thread", "asyncio", "manual"}
        How ticks are timed (see the module docstring).
    timing_window_s : float
        Window of the lateness / compute percentiles (s).
    outbox_s : float
        Bound of the outbox the hub drains, in seconds of ticks (normally it holds one frame).
    model_source : str
        Where the controller's design model came from ("paper" for Table I).
    rt_priority : int
        SCHED_FIFO priority of the timing thread (0: off).
    preset : str or None
        The preset ``controller`` was set from (shown in the status), or None.
    estop_safe : {"hold", "ramp", "vent"}
        The safe state after an e-stop (:class:`~pam_control.loop.SafePolicy`).
    safe_ramp_s : float
        Duration of a ramp to P0 (s), in (0, 60].
    start_ramp_s : float
        A start ramps the reference in from the measured angle over this (s), in [0, 60];
        0: no ramp.
    health_window_s : float
        Window of the command-health figures (s).
    reference_blend_s : float
        A reference changed during a run is blended in over this (s), in [0, 60]
        (:class:`~pam_control.references.Blend`); 0: it switches at once.
    """

    def __init__(
        self,
        plant: Plant,
        controller: Controller,
        reference: Reference,
        *,
        guard: Guard | None = None,
        timing: Literal["thread", "asyncio", "manual"] = "thread",
        timing_window_s: float = 60.0,
        outbox_s: float = 60.0,
        model_source: str = "paper",
        rt_priority: int = 0,
        preset: str | None = None,
        estop_safe: Literal["hold", "ramp", "vent"] = "hold",
        safe_ramp_s: float = 2.0,
        start_ramp_s: float = 1.0,
        health_window_s: float = 2.0,
        reference_blend_s: float = 0.5,
    ) -> None:
        self.plant = plant
        self.controller = controller
        self.reference = reference
        #: The preset the controller was last set from while its configuration still equals
        #: the preset's, else None.
        self.preset = preset
        #: The user presets file beside the run database (``build_service`` sets it). Never read
        #: here: an experiment's user preset arrives resolved (``start_experiment``).
        self.presets_file: Path | None = None
        self._preset_config: ConfigBase | None = controller.config if preset is not None else None
        self.guard = guard if guard is not None else Guard()
        self.timing = timing
        self.Ts = float(plant.Ts)
        self.period_ns = round(self.Ts * 1e9)
        self.stats = TimingStats(self.Ts, round(timing_window_s / self.Ts))
        self.model_source = model_source
        self.rt_priority = int(rt_priority)
        self.listeners: list[Listener] = []
        self._k = 0
        #: The tick the run time t counts from: the last run's start (or reset); a sample's and
        #: an event's ``t`` is ``(k - _k_ref) Ts`` and the reference is evaluated at that t.
        self._k_ref = 0
        self._state: State = "stopped"
        self._run_id = 0
        self._run_active: int | None = None
        self._run_start_k: int | None = None
        self._alarms: list[dict[str, Any]] = []
        self._alarm_seq = 0
        self._last_fault: str | None = None
        self._open: _OpenLoopDriver | None = None
        self._stage: _StageRun | None = None
        self.safe_policy = SafePolicy(estop=estop_safe, ramp_s=safe_ramp_s, Ts=self.Ts)
        self.start_ramp_s = _check_start_ramp(start_ramp_s)
        #: The command while no law drives the valves (stopped, e-stopped, tripped).
        self._safe = SafeState("vent", 0.0, 0, cause="reset")
        #: The mean of the applied commands over the hold window: what ``hold`` keeps.
        self._u_mean = CommandMean(self.safe_policy.hold_ticks)
        self._ramp: _StartRamp | None = None
        self.reference_blend_s = _check_blend(reference_blend_s)
        #: The trajectory a run follows: the reference, its start ramp, a blend into a new one.
        self._traj: Trajectory = reference
        #: From this tick on ``_traj`` is ``reference`` alone (the ramp or blend is over).
        self._traj_until: int | None = None
        #: The experiment in progress, or the last one (``experiment_status``).
        self._exp: _ExperimentRun | None = None
        #: Who sent the command being executed (its events carry it), else None.
        self._by: dict[str, str] | None = None
        self.command_health = CommandHealth(self.Ts, max(2, round(health_window_s / self.Ts)))
        #: The live guard (pam_control.guard): a loop closed the wrong way, a stuck or swapped
        #: valve, a broken sensor -- whatever the controller -- trips to the safe state.
        self.live_guard = SaturationGuard(Ts=self.Ts)
        #: The command in force when the run started: where a live-guard trip holds the valves
        #: (not the saturated command, nor the mean of the last ones: both keep driving).
        self._u_run_start = 0.0
        self._cmds: deque[tuple[Callable[[LoopService], Any], asyncio.Future[Any]]] = deque()
        #: E-stops (``apply(..., urgent=True)``): executed first at every boundary, unbounded.
        self._urgent: deque[tuple[Callable[[LoopService], Any], asyncio.Future[Any]]] = deque()
        #: The clock of the boundary's time budget (ns); a test may put a fake one here.
        self._clock_ns: Callable[[], int] = time.perf_counter_ns
        #: While a carried experiment event is applied: its scheduled (absolute) tick, which
        #: the event it emits records as ``scheduled_k``.
        self._scheduled_k: int | None = None
        #: Boundary work figures (``status()["loop"]["boundary"]``): the most items (commands
        #: and events, e-stops not counted) and the longest time (ns) of one boundary, the
        #: boundaries that left work for the next one, and the experiment events applied late.
        self.boundary_items_max = 0
        self.boundary_ns_max = 0
        self.boundaries_cut = 0
        self.events_late = 0
        #: Set at a boundary that left work for the next one (bound reached).
        self._cut = False
        self._outbox_max = max(16, round(outbox_s / self.Ts))
        self._outbox: deque[Sample | AnyEvent] = deque(maxlen=self._outbox_max)
        self.outbox_dropped = 0
        self.tick_errors = 0
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._task: asyncio.Task[None] | None = None
        self._accepting = True
        self._ticking = False
        self._started_wall = time.time()
        #: The event loop the commands come from (set by :meth:`start_ticking`).
        self._event_loop: asyncio.AbstractEventLoop | None = None
        #: Something the status shows changed in place (the loop process pushes its status).
        self.changed = False

    # -- read-only views (safe to read from the event loop thread) ---------------------------
    @property
    def k(self) -> int:
        """Index of the next tick to run."""
        return self._k

    @property
    def state(self) -> State:
        """``stopped``, ``running`` or ``safe``."""
        return self._state

    @property
    def run_id(self) -> int | None:
        """Id of the run in progress (a counter of this server process), or None."""
        return self._run_active

    @property
    def alarms(self) -> list[dict[str, Any]]:
        """Active alarms (cleared by start or reset)."""
        return list(self._alarms)

    @property
    def open_loop_active(self) -> bool:
        """True while an open-loop sequence drives the plant."""
        return self._open is not None

    @property
    def stage_active(self) -> str | None:
        """The name of the commissioning stage driving the plant, or None."""
        st = self._stage
        return None if st is None else st.name

    @property
    def ticking(self) -> bool:
        """True while the loop keeps time (between :meth:`start_ticking` and :meth:`shutdown`)."""
        return self._ticking

    def add_listener(self, listener: Listener) -> None:
        """Register a sample/event listener (called by the hub in tick order; must not block)."""
        self.listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        """Unregister a listener (no error if absent)."""
        if listener in self.listeners:
            self.listeners.remove(listener)

    # -- the command queue -------------------------------------------------------------------
    async def apply(self, fn: Callable[[LoopService], Any], *, urgent: bool = False) -> Applied:
        """Run ``fn(service)`` on the loop at the next tick boundary; returns ``Applied(k, value)``.

        ``fn`` runs on the loop's thread before tick k (so tick k is the first with the change),
        must be quick (microseconds) and must not block. A boundary executes every urgent
        command first, then the others in order while its budget lasts
        (:data:`BOUNDARY_MAX_COMMANDS`, :data:`BOUNDARY_BUDGET_NS`); the rest wait for the
        next boundary, so ``k`` may be a later tick than the next one. Inside it, use the
        service's attributes (``plant``, ``controller``, ``reference``, ``k``) and
        :meth:`emit`. An exception raised by ``fn`` is raised here; what ``fn`` changed before
        raising stays changed, so validate first.

        Parameters
        ----------
        fn : callable
            The change.
        urgent : bool
            An e-stop: executed ahead of every other command, outside the boundary's bound.

        Raises
        ------
        ServiceStoppedError
            When the service is shutting down.
        """
        if not self._accepting:
            raise ServiceStoppedError("the control loop is shutting down")
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        item = (fn, fut)
        if urgent:
            self._urgent.append(item)
        else:
            self._cmds.append(item)
        if self.timing == "manual" or not self._ticking:
            with self._lock:  # one command queued per call, and at least one executed
                self._boundary(self._clock_ns())
        value = await fut
        return cast(Applied, value)

    def _boundary(self, t0_ns: int) -> int:
        """Execute queued commands (loop thread, before tick k); returns how many ordinary ones.

        Every urgent command (e-stop) first, also one queued meanwhile; then the ordinary ones
        in order, at least one, until :data:`BOUNDARY_MAX_COMMANDS` have run or
        :data:`BOUNDARY_BUDGET_NS` has passed since ``t0_ns`` (the boundary's start, on
        ``_clock_ns``); the rest wait for the next boundary.
        """
        urgent, cmds, clock = self._urgent, self._cmds, self._clock_ns
        n = 0
        while True:
            if urgent:
                self._execute(urgent)
                continue
            if not cmds:
                return n
            if n >= BOUNDARY_MAX_COMMANDS or (n and clock() - t0_ns >= BOUNDARY_BUDGET_NS):
                self._cut = True
                return n
            self._execute(cmds)
            n += 1

    def _execute(self, q: deque[tuple[Callable[[LoopService], Any], asyncio.Future[Any]]]) -> None:
        """Run the command at the head of ``q`` and settle its future with k or its error."""
        try:
            fn, fut = q.popleft()
        except IndexError:  # pragma: no cover - emptied concurrently
            return
        k = self._k
        try:
            value = fn(self)
        except Exception as exc:
            _settle(fut, exc=exc)
        else:
            _settle(fut, Applied(k, value))

    def emit(self, kind: str, **fields: Any) -> OtherEvent:
        """Emit an event of any kind at the current tick into the outbox (loop side only).

        For extensions (the :class:`~server.port.commands.Emit` command); the server's own
        kinds are made typed (:mod:`server.port.events`) and pushed by ``_emit``.
        """
        ev: OtherEvent = {"kind": kind, **self._stamp()}
        ev.update(fields)
        self._push(ev)
        return ev

    def _stamp(self) -> EventStamp:
        """The stamp of an event at the current tick: ``k``, ``t`` (run time, s), ``wall_time``
        (epoch s)."""
        k = self._k
        stamp: EventStamp = {"k": k, "t": (k - self._k_ref) * self.Ts, "wall_time": time.time()}
        if self._by is not None:
            stamp["by"] = self._by
        return stamp

    def _emit(self, ev: Event) -> None:
        """Push one of the server's own events (built on :meth:`_stamp`) into the outbox.

        A change an experiment scheduled for an earlier tick (carried over a boundary's bound)
        carries ``scheduled_k``, the tick it was due at; its ``k`` is the tick it applied at.
        """
        sk = self._scheduled_k
        if sk is not None and ev["kind"] in _SCHEDULED_KINDS:
            cast(dict[str, Any], ev)["scheduled_k"] = sk
        self._push(ev)

    def _push(self, item: Sample | AnyEvent) -> None:
        if len(self._outbox) == self._outbox_max:
            self.outbox_dropped += 1
        self._outbox.append(item)

    def drain(self) -> list[Sample | AnyEvent]:
        """Take everything in the outbox, in order (event loop thread; the hub calls this)."""
        out: list[Sample | AnyEvent] = []
        q = self._outbox
        pop = q.popleft
        append = out.append
        while True:
            try:
                append(pop())
            except IndexError:
                return out

    # -- commands ------------------------------------------------------------------------------
    async def send(self, cmd: Command[R]) -> Applied[R]:
        """Execute ``cmd`` (:mod:`server.port.commands`) at the next tick boundary.

        What needs no loop state but costs time is done here first, off the boundary: an
        experiment is parsed and checked against this plant and trip limit, an open-loop
        sequence gets its future. Then :meth:`execute` runs at the boundary (an e-stop ahead
        of everything else); the reply is ``Applied(k, value)``, ``value`` of the command's
        reply type, and the command's errors are raised here (nothing changed).

        Raises
        ------
        ServiceStoppedError
            When the service is shutting down.
        """
        prep: Any = None
        if isinstance(cmd, StartExperiment):
            prep = self._prepare_experiment(cmd)
        elif isinstance(cmd, SetOpenLoop) and cmd.u_sequence is not None:
            prep = asyncio.get_running_loop().create_future()
        elif isinstance(cmd, RunStage):
            # the driver (a controller's design included) is built here, off the boundary
            prep = (self._build_stage(cmd), asyncio.get_running_loop().create_future())
        by = ACTOR.get()
        applied = await self.apply(lambda s: s.execute(cmd, prep, by), urgent=cmd.urgent)
        if isinstance(cmd, StartExperiment):
            # Built here, not at the boundary: the events' window is work the tick would wait for.
            return cast(Applied[R], Applied(applied.k, self.experiment_status() or {}))
        return cast(Applied[R], applied)

    def execute(
        self, cmd: Command[Any], prep: Any = None, by: Mapping[str, str] | None = None
    ) -> Any:
        """Execute one command now (the loop's thread, at a tick boundary); its reply.

        The one place commands are executed, wherever the loop runs (in this process or in
        the loop process). ``prep`` is what :meth:`send` prepared (an experiment's parse, an
        open-loop sequence's future); ``by`` who sent it (:data:`server.port.commands.ACTOR`):
        the events it makes carry it.
        """
        self._by = dict(by) if by else None
        try:
            return self._execute_command(cmd, prep)
        finally:
            self._by = None

    def _execute_command(self, cmd: Command[Any], prep: Any) -> Any:
        match cmd:
            case EStop():
                return self._run_reply(self._estop_command(cmd))
            case Start():
                return self._run_reply(self._do_start())
            case Stop():
                return self._run_reply(self._do_stop("stop", "stop"))
            case Reset():
                return self._run_reply(self._do_reset())
            case SetController(config=config, preset=preset, confirm_paper=confirm):
                new = self._do_controller(lambda _cur: config, preset, confirm)
                return ControllerReply(controller=new, preset=self.preset)
            case PatchController(changes=changes, confirm_paper=confirm):
                new = self._do_controller(_patcher(changes), None, confirm)
                return ControllerReply(controller=new, preset=self.preset)
            case SetSafety(changes=changes):
                return self._do_safety(dict(changes))
            case SetReference(reference=reference):
                return self._do_reference(reference)
            case SetLoad(mass_kg=mass_kg):
                return {**self._do_load(mass_kg), "simulated": bool(self.plant.simulated)}
            case SetModel(model=model, source=source):
                return ModelReply(model=self._do_model(model, source), source=source)
            case SetOpenLoop(u_sequence=None):
                self._do_stop("stop", "open loop cancelled")
                return None
            case SetOpenLoop(u_sequence=seq, label=label):
                assert seq is not None  # None is the case above
                fut = prep if prep is not None else asyncio.get_running_loop().create_future()
                return self._do_open_loop(list(seq), fut, label)
            case RunStage(label=label, from_safe=from_safe):
                if self._state == "safe" and not from_safe:
                    raise CommandError(
                        f"the loop is in the safe state ({self._safe.cause}) since the last "
                        "stage: the stage is not run"
                    )
                built, fut = (
                    prep
                    if prep is not None
                    else (self._build_stage(cmd), asyncio.get_running_loop().create_future())
                )
                spec_, driver, ref = built
                return self._do_stage(spec_, driver, ref, fut, label)
            case CancelStage(reason=reason):
                return self._cancel_stage(reason)
            case StartExperiment():
                exp, record = prep if prep is not None else self._prepare_experiment(cmd)
                return self._do_experiment(exp, record)
            case Emit(kind=kind, fields=fields):
                return self.emit(kind, **fields)
            case Annotate(text=text, k=k):
                return self._do_annotate(text, k)
            case RaiseAlarm(source=source, reason=reason, update=update):
                self._alarm_command(source, reason, update)
                return None
        raise TypeError(f"{type(cmd).__name__} is not a loop command")

    def _do_annotate(self, text: str, k: int | None) -> OtherEvent:
        """A note at tick ``k`` of the run in progress (None: now): an ``annotation`` event."""
        start = self._run_start_k
        if self._run_active is None or start is None:
            raise ValueError(
                "k: no run is in progress; a recorded run takes its note with run_id and t"
            )
        at = self._k if k is None else int(k)
        if not start <= at <= self._k:
            raise ValueError(
                f"k: {at} is outside the run in progress (its ticks {start} to {self._k} so far)"
            )
        ev: OtherEvent = {"kind": "annotation", **self._stamp()}
        ev.update({"k": at, "t": (at - self._k_ref) * self.Ts, "text": text, "noted_k": self._k})
        self._push(ev)
        return ev

    def _run_reply(self, value: dict[str, Any]) -> RunReply:
        return RunReply(
            changed=bool(value.get("changed", True)),
            state=self._state,
            run_id=self._run_active,
        )

    def _estop_command(self, cmd: EStop) -> dict[str, Any]:
        """The e-stop (the loop process's port first acknowledges its shared counter)."""
        return self._do_estop()

    def _alarm_command(self, source: str, reason: str, update: bool) -> None:
        """Raise an alarm; with ``update``, the active one of ``source`` follows in place."""
        if update:
            for alarm in reversed(self._alarms):
                if alarm.get("source") == source:
                    alarm["reason"] = reason
                    alarm["updates"] = int(alarm.get("updates", 0)) + 1
                    alarm["updated_k"] = self._k
                    self.changed = True  # the loop process pushes its status on a change
                    return
        self._raise_alarm(source, reason)

    def _prepare_experiment(self, cmd: StartExperiment) -> tuple[Experiment, dict[str, Any]]:
        """Parse and check an experiment for this loop (before anything is applied)."""
        data = dict(cmd.body)
        # No file is read here (the loop process's boundaries, the web side's event loop): the
        # caller resolved a user preset and hands over its configuration.
        exp = Experiment.from_dict(data, self.Ts, cmd.user_presets)
        check_experiment(exp, self.guard.theta_limit_deg, self.plant.name, self.plant.simulated)
        # The record is built here, not at the boundary: for 10,000 events it is milliseconds
        # of work the tick would wait for.
        record = {**data, "events": [e.to_dict() for e in exp.events], "Ts": self.Ts}
        return exp, record

    def estop_direct(self, timeout_s: float = 0.5) -> dict[str, Any]:
        """E-stop from a thread that is not the event loop; the ``POST /api/estop`` reply.

        Raises
        ------
        ServiceStoppedError
            The loop does not keep time (no event loop to reach it through).
        TimeoutError
            It was not applied within ``timeout_s``.
        """
        loop = self._event_loop
        if loop is None or not self._ticking:
            raise ServiceStoppedError("the control loop is not ticking")
        fut = asyncio.run_coroutine_threadsafe(self.send(EStop()), loop)
        applied = fut.result(timeout_s)
        v = applied.value
        return {"k": applied.k, "state": v["state"], "changed": v["changed"], "run_id": v["run_id"]}

    # -- loop-side implementations ------------------------------------------------------------
    def settings_snapshot(self) -> RunSettings:
        """What a run starts with: plant, controller, model, reference, load."""
        return {
            "plant": self.plant.name,
            "simulated": bool(self.plant.simulated),
            "controller": self.controller.config.to_dict(),
            "preset": self.preset,
            "model": self.controller.model.to_dict(self.model_source),
            "reference": self.reference.to_dict(),
            "load_kg": self.plant.load_kg,
        }

    def needs_paper_confirm(self, config: ConfigBase) -> bool:
        """True when ``config`` is in the paper's mode and the plant is not simulated."""
        simulated = bool(self.plant.simulated)
        return not simulated and getattr(config, "mode", None) == "paper"

    def safety(self) -> dict[str, Any]:
        """The ``/api/safety`` body: policy, start ramp, modes, mode per cause, the safe state."""
        pol = self.safe_policy
        return {
            "estop": pol.estop,
            "ramp_s": pol.ramp_s,
            "start_ramp_s": self.start_ramp_s,
            "modes": list(SAFE_MODES),
            "per_cause": {c: pol.mode_for(c) for c in TRIP_CAUSES},
            "active": None if self._state == "running" else self._safe.to_dict(),
        }

    def _begin_run(
        self,
        open_loop: bool = False,
        label: str | None = None,
        experiment: dict[str, Any] | None = None,
    ) -> None:
        self.command_health.reset()
        self._run_id += 1
        self._run_active = self._run_id
        self._run_start_k = self._k
        # The deadlines skipped so far: the run's own count at its end is the difference.
        self._run_skipped0 = int(self.stats.ticks_skipped)
        self._state = "running"
        ev = RunEvent(
            kind="run",
            **self._stamp(),
            action="start",
            run_id=self._run_id,
            starts_run=True,
            ends_run=False,
            open_loop=open_loop,
            **self.settings_snapshot(),
        )
        if label is not None:
            ev["label"] = label
        if experiment is not None:
            ev["experiment"] = experiment
        self._emit(ev)

    def _end_run(self, action: RunAction, reason: str) -> None:
        """End the run in progress (if any) with ``action``; abort an open-loop sequence or a
        commissioning stage."""
        if self._stage is not None:
            st = self._stage
            self._stage = None
            st.driver.abort(f"trip: {reason}" if action == "trip" else reason)
            self._traj = self.reference
            _settle(st.handle.done, self._stage_outcome(st, action, reason))
        if self._open is not None:
            drv = self._open
            self._open = None
            _settle(drv.handle.done, exc=OpenLoopAbortedError(reason))
            self._emit(
                OpenLoopEvent(
                    kind="open_loop",
                    **self._stamp(),
                    action="abort",
                    reason=reason,
                    ticks_done=drv.i,
                )
            )
        exp = self._exp
        ended_now = exp is not None and exp.running
        if exp is not None and exp.running:
            exp.ended = action if reason != EXPERIMENT_DONE else "done"
            exp.reason = reason
            exp.k_end = self._k
            exp.pending.clear()
        if self._run_active is not None:
            start_k = self._run_start_k if self._run_start_k is not None else self._k
            end = RunEvent(
                kind="run",
                **self._stamp(),
                action=action,
                run_id=self._run_active,
                starts_run=False,
                ends_run=True,
                reason=reason,
                ticks=self._k - start_k,
                # Deadlines skipped during the run (a stalled or stopped loop): ticks missing
                # from its time, which the recorder flags.
                ticks_skipped=max(
                    0, int(self.stats.ticks_skipped) - getattr(self, "_run_skipped0", 0)
                ),
            )
            self._emit(end)
            self._run_active = None
            self._run_start_k = None
        if ended_now and exp is not None:
            self._restore_after(exp)

    def _restore_after(self, exp: _ExperimentRun) -> None:
        """Put back what the ended experiment changed (after its run's end: the changes are
        events between runs); what could not be, in ``restored["error"]`` and an alarm."""
        before = exp.restore
        if before is None:
            return
        done: dict[str, Any] = {}
        try:
            cfg, preset = before["controller"], before["preset"]
            self._do_controller(lambda _cur: cfg, preset)
            done["controller"] = cfg.to_dict()
            self._do_reference(before["reference"], blend_s=0.0)
            done["reference"] = before["reference"].to_dict()
            if before["load_kg"] is not None:
                self._do_load(before["load_kg"])
                done["load_kg"] = before["load_kg"]
        except Exception as exc:  # the stop has happened; only the restore failed
            done["error"] = f"{type(exc).__name__}: {exc}"
            self._raise_alarm("experiment", f"not restored after run {exp.run_id}: {exc}")
        exp.restored = done

    def raise_alarm(self, source: str, reason: str) -> None:
        """Raise an alarm (loop side, e.g. inside :meth:`apply`): listed in ``/api/status`` and
        sent as an ``alarm`` event; it does not by itself change the state."""
        self._raise_alarm(source, reason)

    def _raise_alarm(self, source: str, reason: str) -> None:
        self._alarm_seq += 1
        alarm = {
            "id": self._alarm_seq,
            "source": source,
            "reason": reason,
            "k": self._k,
            "t": (self._k - self._k_ref) * self.Ts,
            "wall_time": time.time(),
        }
        self._alarms.append(alarm)
        del self._alarms[:-20]  # keep the newest 20
        self._emit(
            AlarmEvent(
                kind="alarm",
                **self._stamp(),
                action="raise",
                alarm_id=self._alarm_seq,
                source=source,
                reason=reason,
            )
        )

    def _clear_alarms(self, why: str) -> None:
        if self._alarms:
            ids = [a["id"] for a in self._alarms]
            self._alarms = []
            self._emit(
                AlarmEvent(kind="alarm", **self._stamp(), action="clear", alarm_ids=ids, reason=why)
            )

    def _check_can_run(self) -> None:
        # A rig link's watchdog is armed only while running (so an idle server does not trip
        # itself on its own start-up stalls); arm it before the check, so a start on a link
        # already silent past the watchdog is refused.
        plant = self.plant
        plant.arm(True)
        fault = plant.fault
        if fault is not None:
            plant.arm(False)
            raise CommandError(f"cannot start: plant fault: {fault}")

    def _do_start(
        self, ramp_s: float | None = None, experiment: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        self._check_can_run()
        if self._state == "running":
            return {"changed": False}
        self._clear_alarms("start")
        u_now = self._safe.command(self._k)
        self.controller.reset(u_prev=u_now if math.isfinite(u_now) else 0.0)
        self._u_run_start = u_now if math.isfinite(u_now) else 0.0
        self.live_guard.reset()
        self._k_ref = self._k  # run time t = 0, the reference at its phase 0
        ramp_s = self.start_ramp_s if ramp_s is None else ramp_s
        if ramp_s > 0.0:
            self._ramp = _StartRamp(self.reference, ramp_s, self.Ts)
            self._traj = self._ramp
            self._traj_until = self._k + self._ramp.end_tick
        else:
            self._ramp = None
            self._traj = self.reference
            self._traj_until = None
        self._begin_run(experiment=experiment)
        return {"changed": True}

    def _do_experiment(self, exp: Experiment, record: dict[str, Any]) -> dict[str, Any]:
        """Set the controller and reference and start the experiment's run (one boundary).

        ``record`` is what the run's start event carries (the body, its events with their
        ticks, ``Ts``); returns the run's id and first tick.
        """
        cur = self._exp
        if cur is not None and cur.running:
            raise CommandError(
                f"an experiment is in progress (run {cur.run_id}, "
                f"{exp.n_ticks - (self._k - cur.k_start)} ticks left); wait or stop it"
            )
        if self._state == "running":
            raise CommandError(
                f"a run is in progress (run {self._run_active}); stop it before an experiment"
            )
        if exp.plant is not None and exp.plant != self.plant.name:
            raise CommandError(
                f"the experiment expects plant {exp.plant!r}; this server runs {self.plant.name!r}"
            )
        self._check_can_run()
        before = {
            "controller": self.controller.config,
            "preset": self.preset,
            "reference": self.reference,
            "load_kg": self.plant.load_kg if self.plant.simulated else None,
        }
        self._do_controller(lambda _cur: exp.controller, exp.preset)
        self._do_reference(exp.reference)
        self._do_start(exp.start_ramp_s, experiment=record)
        run_id = self._run_active
        assert run_id is not None
        self._exp = _ExperimentRun(exp, record, self._k, run_id)
        self._exp.restore = before
        return {"run_id": run_id, "k_start": self._k}

    def experiment_status(self) -> dict[str, Any] | None:
        """The experiment in progress, or the last one (plain data), or None."""
        exp = self._exp
        return None if exp is None else exp.to_dict(self._k, self.Ts)

    def _run_schedule(self, exp: _ExperimentRun, t0_ns: int) -> int:
        """Apply the experiment's events due at this boundary, within its bound; stop its run at
        its end. Returns how many were applied.

        In order, at least one, until :data:`BOUNDARY_MAX_EVENTS` are applied or
        :data:`BOUNDARY_BUDGET_NS` has passed since ``t0_ns`` (the boundary's start, commands
        included); the rest stay first in line for the next boundary, and each is recorded with
        the tick it applied at (its event's ``k``, ``scheduled_k`` its due tick).
        """
        k = self._k
        if k >= exp.k_start + exp.exp.n_ticks:
            self._do_stop("stop", EXPERIMENT_DONE)
            return 0
        pending = exp.pending
        clock = self._clock_ns
        n = 0
        while pending and pending[0][0] <= k:
            if n >= BOUNDARY_MAX_EVENTS or (n and clock() - t0_ns >= BOUNDARY_BUDGET_NS):
                self._cut = True
                break
            k_due, i, ev = pending.popleft()
            n += 1
            exp.applied[i] = k
            if k > k_due:
                exp.late += 1
                self.events_late += 1
                self._scheduled_k = k_due
            try:
                if ev.kind == "load":
                    self._do_load(float(ev.value["mass_kg"]))
                elif ev.kind == "controller":
                    self._do_controller(_patcher(ev.value))
                elif ev.kind == "reference":
                    self._do_reference(Reference(**ev.value), exp.exp.reference_blend_s)
                else:  # estop: the run ends, the schedule with it
                    self._do_estop()
                    break
            except Exception as exc:  # validated beforehand: not expected; say so, go on
                self._raise_alarm(
                    "experiment", f"event {i} ({ev.kind}) at run tick {ev.k} failed: {exc}"
                )
            finally:
                self._scheduled_k = None
        return n

    def _do_stop(self, action: RunAction, reason: str) -> dict[str, Any]:
        if self._state != "running":
            return {"changed": False}
        self._enter_safe("stop")
        self._end_run(action, reason)
        self._state = "stopped"
        return {"changed": True}

    def _do_estop(self) -> dict[str, Any]:
        if self._state == "running":
            self._enter_safe("estop")
        # Already in a safe state (stopped, tripped, e-stopped): it keeps its command, so an
        # e-stop never moves a held load.
        self._end_run("estop", "e-stop")
        self._state = "safe"
        u = self._safe.command(self._k)
        if u == 0.0:  # valves to the safe state now; the next tick applies it again
            self.plant.hold()
        else:
            self.plant.write(u)
        self._raise_alarm("estop", "e-stop pressed")
        return {"changed": True}

    def _do_reset(self) -> dict[str, Any]:
        self._end_run("stop", "reset")
        prev_load = self.plant.load_kg
        self.plant.reset()
        self.controller.reset()
        self._safe = SafeState("vent", 0.0, self._k, cause="reset")
        self._k_ref = self._k
        self._clear_alarms("reset")
        self._state = "stopped"
        self._last_fault = None
        self._emit(
            RunEvent(
                kind="run",
                **self._stamp(),
                action="reset",
                run_id=None,
                starts_run=False,
                ends_run=False,
            )
        )
        if self.plant.load_kg != prev_load:
            self._emit(
                LoadEvent(
                    kind="load",
                    **self._stamp(),
                    mass_kg=self.plant.load_kg,
                    previous_kg=prev_load,
                    reason="reset",
                )
            )
        return {"changed": True}

    def _enter_safe(self, cause: str) -> None:
        """Enter the safe state ``safe_policy`` gives ``cause``, from the command now applied
        (while running: its mean over the policy's hold window)."""
        u_now = self._safe.command(self._k) if self._state != "running" else self._u_mean.mean()
        if self._stage is not None:
            u_now = self._stage.hold_command()
        elif self._open is not None or not math.isfinite(u_now):
            u_now = 0.0
        self._safe = self.safe_policy.enter(cause, u_now, self._k)

    def _do_trip(self, reason: str) -> None:
        """A trip detected during tick k (loop side): safe state from the next tick on."""
        safe = getattr(reason, "safe", None)
        if isinstance(safe, SafeState):
            self._safe = safe
        else:
            self._safe = self.safe_policy.enter("loop_error", self.controller.u, self._k)
        self._end_run("trip", reason)
        self._state = "safe"
        self._last_fault = self.plant.fault  # one alarm, not a second "fault"
        self._raise_alarm("trip", reason)

    def _do_controller(
        self,
        make: Callable[[ConfigBase], ConfigBase],
        preset: str | None = None,
        confirm_paper: bool = False,
    ) -> ConfigBase:
        current = self.controller
        cur = current.config
        new = make(cur)  # GainError (a ValueError) propagates with nothing changed
        if not confirm_paper and self.needs_paper_confirm(new):
            raise PaperModeError(paper_mode_message(self.plant.name))
        try:
            self.controller = switch_controller(current, new)
        except GainError:
            raise
        except ValueError as exc:  # e.g. a design model without a continuous equivalent
            raise CommandError(
                f"cannot run type {new.kind!r} on the design model in force: {exc}"
            ) from exc
        old_d, new_d = cur.to_dict(), new.to_dict()
        missing = object()
        changed = [
            f
            for f in dict.fromkeys([*old_d, *new_d])
            if old_d.get(f, missing) != new_d.get(f, missing)
        ]
        if preset is not None:
            self.preset = preset
            self._preset_config = new
        elif self.preset is not None and self._preset_config != new:
            # A user preset is not in PRESETS: compare with the body it was set from.
            self.preset = None
        self._emit(
            ControllerEvent(
                kind="controller",
                **self._stamp(),
                controller=new_d,
                changed=changed,
                preset=self.preset,
            )
        )
        return new

    def _do_safety(self, changes: dict[str, Any]) -> dict[str, Any]:
        pol = self.safe_policy
        try:
            new = replace(
                pol,
                estop=changes.get("estop", pol.estop),
                ramp_s=changes.get("ramp_s", pol.ramp_s),
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(str(exc)) from None
        start = _check_start_ramp(changes.get("start_ramp_s", self.start_ramp_s))
        self.safe_policy = new
        self.start_ramp_s = start
        body = self.safety()
        self._emit(
            SafetyEvent(
                kind="safety",
                **self._stamp(),
                estop=body["estop"],
                ramp_s=body["ramp_s"],
                start_ramp_s=body["start_ramp_s"],
                per_cause=body["per_cause"],
                changed=sorted(changes),
            )
        )
        return body

    def _do_reference(self, reference: Reference, blend_s: float | None = None) -> dict[str, Any]:
        if reference == self.reference:  # re-sent unchanged: nothing happens, no event
            return {"reference": self.reference, "changed": False}
        self.reference = reference
        T = self.reference_blend_s if blend_s is None else blend_s
        if self._state == "running" and T > 0.0:
            # On the run's clock, blended in from the trajectory followed now (a start ramp or
            # an earlier blend included): r, r' and r'' stay continuous.
            t0 = (self._k - self._k_ref) * self.Ts
            self._traj = Blend(self._traj, reference, t0, T)
            self._traj_until = self._k + math.ceil(T / self.Ts) + 2
        else:
            self._traj = reference
            self._traj_until = None
            self._ramp = None
        self._emit(ReferenceEvent(kind="reference", **self._stamp(), reference=reference.to_dict()))
        return {"reference": reference, "changed": True}

    def _do_load(self, mass_kg: float) -> dict[str, Any]:
        prev = self.plant.load_kg
        if float(mass_kg) == prev:
            return {"mass_kg": prev, "changed": False}
        self.plant.set_load(mass_kg)  # ValueError from check_load, nothing changed
        self._emit(
            LoadEvent(kind="load", **self._stamp(), mass_kg=self.plant.load_kg, previous_kg=prev)
        )
        return {"mass_kg": self.plant.load_kg, "changed": True}

    def _do_model(self, model: ArxModel, source: str) -> ArxModel:
        self.controller.set_model(model)
        self.model_source = source
        self._emit(ModelEvent(kind="model", **self._stamp(), model=model.to_dict(source)))
        return model

    def _do_open_loop(
        self, seq: list[float], fut: asyncio.Future[int], label: str
    ) -> OpenLoopHandle:
        self._check_can_run()
        if self._open is not None:
            raise CommandError("an open-loop sequence is already running")
        if self._stage is not None:
            raise CommandError(f"a commissioning stage ({self._stage.name}) is running")
        handle = OpenLoopHandle(self._k, len(seq), fut)
        self._ramp = None
        self._traj = self.reference
        self._traj_until = None
        if self._state != "running":
            self._clear_alarms("open loop start")
            self._k_ref = self._k
            self._begin_run(open_loop=True, label=label)
        self._open = _OpenLoopDriver(seq, handle)
        self._emit(
            OpenLoopEvent(
                kind="open_loop", **self._stamp(), action="start", n=len(seq), label=label
            )
        )
        return handle

    def _build_stage(self, cmd: RunStage) -> tuple[StageSpec, StageDriver, Trajectory]:
        """The stage's spec, driver and reference (off the boundary: a law's design)."""
        spec = StageSpec.from_dict(cmd.spec)
        driver, ref = spec.build(self.Ts)
        return spec, driver, ref

    def _do_stage(
        self,
        spec: StageSpec,
        driver: StageDriver,
        ref: Trajectory,
        fut: asyncio.Future[dict[str, Any]],
        label: str,
    ) -> StageHandle:
        self._check_can_run()
        if self._state == "running" or self._open is not None or self._stage is not None:
            what = f"stage {self._stage.name}" if self._stage is not None else "a run"
            raise CommandError(
                f"{what} is in progress (run {self._run_active}): a commissioning stage starts "
                "from rest; stop it first"
            )
        handle = StageHandle(self._k, spec.max_ticks, fut)
        st = _StageRun(spec, driver, handle, self.plant.link_stats())
        self._ramp = None
        self._traj = ref  # the stage's own reference, on the stage's clock
        self._traj_until = None
        self._clear_alarms("commissioning stage start")
        self._k_ref = self._k
        self.live_guard.reset()
        self._u_run_start = st.hold_command()
        self._stage = st
        self._begin_run(open_loop=True, label=f"{label}:{spec.name}")
        st.run = self._run_active
        return handle

    def _stage_outcome(self, st: _StageRun, end: str, reason: str | None) -> dict[str, Any]:
        """What the stage's handle resolves to (its driver's own lists, not copies)."""
        d = st.driver
        trip = getattr(d, "trip", None)
        return {
            "name": st.name,
            "k_start": st.handle.k_start,
            # a trip ends the run during its tick (k not yet counted): that tick is the stage's
            "k_end": self._k + 1 if end == "trip" else self._k,
            "end": end,
            "reason": reason,
            "stopped": d.stopped,
            "aborted": d.aborted,
            "max_excursion_deg": d.max_excursion_deg,
            "clipped": d.clipped,
            "trip": trip,
            "theta": d.theta,
            "u": d.u_log,
            "hold_v": st.hold_command(),
            "run": st.run,
            "link_before": st.link_before,
            "link_after": self.plant.link_stats(),
        }

    def _cancel_stage(self, reason: str) -> bool:
        """Stop the stage in progress now; the loop holds its hold command."""
        st = self._stage
        if st is None or self._state == "safe":
            return False  # nothing to stop; a safe state (an e-stop, a trip) stays as it is
        self._safe = SafeState("hold", st.hold_command(), self._k, cause="stop")
        self._end_run("stop", reason)
        self._state = "stopped"
        return True

    # -- the tick -------------------------------------------------------------------------------
    def _tick(self) -> None:
        """Boundary work (bounded: commands, an experiment's due events), then tick k (loop
        thread)."""
        clock = self._clock_ns
        t0 = clock()
        n = 0
        self._cut = False
        if self._urgent or self._cmds:
            n = self._boundary(t0)
        exp = self._exp
        if exp is not None and exp.ended is None and self._state == "running":
            n += self._run_schedule(exp, t0)
        if n:
            dt = clock() - t0
            if dt > self.boundary_ns_max:
                self.boundary_ns_max = dt
            if n > self.boundary_items_max:
                self.boundary_items_max = n
            if self._cut:
                self.boundaries_cut += 1
        k = self._k
        plant = self.plant
        plant.arm(self._state == "running")
        if self._state == "running":
            drv = self._open
            st = self._stage
            if drv is not None:
                ctrl = cast(Controller, drv)
            elif st is not None:
                ctrl = cast(Controller, st.driver)
            else:
                ctrl = self.controller
            until = self._traj_until
            if until is not None and k >= until:  # the ramp or blend is over
                self._traj = self.reference
                self._traj_until = None
                self._ramp = None
            ref: Trajectory = self._traj
            tick_plant = plant
            ramp = self._ramp
            if ramp is not None and not ramp.bound:
                tick_plant = cast(Plant, _BindOnRead(plant, ramp))
            sample, reason = guarded_tick(
                k,
                tick_plant,
                ctrl,
                ref,
                self._k_ref,
                self.guard,
                self.safe_policy,
                self._u_mean.mean(),
            )
            self._push(sample)
            self._u_mean.push(sample.u)
            u_raw = sample.u_raw
            if st is not None:
                u_max = st.spec.u_max_v if st.closed else math.inf
            else:
                u_max = getattr(ctrl.config, "u_max", U_MAX_V) if drv is None else math.inf
            self.command_health.push(sample.u, u_raw > u_max or u_raw < -u_max)
            if reason is None and drv is None and (st is None or st.closed):
                why = self.live_guard.update(sample.theta, sample.ref, sample.u, u_max)
                if why is not None:
                    safe = SafeState("hold", self._u_run_start, k + 1, cause="runaway")
                    reason = Trip(f"live guard: {why}", "runaway", safe)
            if reason is not None:
                self._do_trip(reason)
            elif st is not None and st.driver.finished:
                self._k = k + 1  # the stage's last tick is done: its end at the next tick
                self._safe = SafeState("hold", st.hold_command(), k + 1, cause="stop")
                self._stage = None
                self._traj = self.reference
                _settle(st.handle.done, self._stage_outcome(st, "done", None))
                self._end_run("stop", f"commissioning stage {st.name} done")
                self._state = "stopped"
                return
            elif drv is not None and drv.finished:
                self._k = k + 1  # the sequence's last tick is done: events at the next tick
                self._open = None
                _settle(drv.handle.done, k + 1)
                self._emit(
                    OpenLoopEvent(kind="open_loop", **self._stamp(), action="end", n=len(drv.seq))
                )
                self._safe = SafeState("vent", 0.0, k + 1, cause="stop")
                self._end_run("stop", "open loop done")
                self._state = "stopped"
                return
        else:
            fault = plant.fault
            sample = hold_tick(k, plant, self.reference, self._k_ref, self._safe.command(k))
            self._push(sample)
            self._u_mean.push(sample.u)
            self.command_health.push(sample.u, False)
            if fault is not None and fault != self._last_fault:
                self._state = "safe"
                self._raise_alarm("fault", str(fault))
            self._last_fault = fault
        self._k = k + 1

    def _safe_tick(self) -> None:
        """:meth:`_tick`, turning an unexpected exception into a trip (the loop keeps going)."""
        try:
            self._tick()
        except Exception as exc:
            self.tick_errors += 1
            if self.tick_errors <= 10 or self.tick_errors % 1000 == 0:
                log.exception("tick %d failed (%d so far)", self._k, self.tick_errors)
            with contextlib.suppress(Exception):  # the plant may be broken too
                self.plant.hold()
            if self._state == "running":
                self._do_trip(f"loop error: {exc!r}")
            self._k += 1

    def step(self, n: int = 1) -> int:
        """Run ``n`` ticks now (manual timing, tests); returns the next k."""
        with self._lock:
            for _ in range(n):
                t0 = time.monotonic_ns()
                self._safe_tick()
                self.stats.record(t0, 0, time.monotonic_ns() - t0, 0)
        return self._k

    def _thread_main(self) -> None:
        if self.rt_priority > 0:
            try:  # pid 0: this thread only (Linux); the event loop thread keeps its policy
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            except (AttributeError, OSError) as exc:
                log.warning("rt_priority %d not applied: %s", self.rt_priority, exc)
        self._run_deadlines(DeadlineScheduler(self.period_ns))

    def _run_deadlines(self, sched: DeadlineScheduler) -> None:
        """Tick at ``sched``'s deadlines until halted, recording the timing (timing thread)."""
        halt = self._halt.is_set
        record = self.stats.record
        clock = time.monotonic_ns
        tick = self._safe_tick
        # A plant on its own clock (the UDP rig) may ask to shift our deadlines to lock onto it.
        nudge = self.plant.phase_nudge_ns
        while not halt():
            w = sched.wait()
            tick()
            record(w.now_ns, w.lateness_ns, clock() - w.now_ns, w.skipped)
            sched.next_ns += nudge()

    async def _async_main(self) -> None:
        sched = DeadlineScheduler(self.period_ns)
        record = self.stats.record
        clock = time.monotonic_ns
        while not self._halt.is_set():
            d = sched.delay_s()
            if d > 0:
                await asyncio.sleep(d)
            w = sched.wake()
            self._safe_tick()
            record(w.now_ns, w.lateness_ns, clock() - w.now_ns, w.skipped)

    def start_ticking(self) -> None:
        """Start keeping time (call from the event loop, in the app's lifespan)."""
        if self._ticking:
            return
        self._halt.clear()
        self._ticking = True
        self._event_loop = asyncio.get_running_loop()
        if self.timing == "thread":
            self._thread = threading.Thread(target=self._thread_main, name="pam-loop", daemon=True)
            self._thread.start()
        elif self.timing == "asyncio":
            self._task = asyncio.get_running_loop().create_task(self._async_main())

    async def shutdown(self) -> None:
        """Stop ticking; end a run with ``shutdown``; hold the plant; fail queued commands."""
        self._accepting = False
        self._halt.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None
        if self._task is not None:
            await self._task
            self._task = None
        self._ticking = False
        with self._lock:
            self._end_run("shutdown", "server shutdown")
            if self._state == "running":
                self._state = "stopped"
            try:
                self.plant.hold()
            except Exception:  # pragma: no cover
                log.exception("plant.hold() failed at shutdown")
            for q in (self._urgent, self._cmds):
                while q:
                    _fn, fut = q.popleft()
                    _settle(fut, exc=ServiceStoppedError("the control loop is shutting down"))

    # -- status ---------------------------------------------------------------------------------
    def boundary_figures(self) -> dict[str, Any]:
        """The bounds of the work at one tick boundary and what the loop did within them.

        ``budget_ms``, ``max_commands``, ``max_events``: the bounds; ``items_max``: the most
        commands and events (e-stops not counted) executed at one boundary; ``work_max_ms``:
        the longest boundary (ms); ``cut``: boundaries that carried work to the next one;
        ``events_late``: experiment events applied after their scheduled tick.
        """
        return {
            "budget_ms": BOUNDARY_BUDGET_NS / 1e6,
            "max_commands": BOUNDARY_MAX_COMMANDS,
            "max_events": BOUNDARY_MAX_EVENTS,
            "items_max": self.boundary_items_max,
            "work_max_ms": self.boundary_ns_max / 1e6,
            "cut": self.boundaries_cut,
            "events_late": self.events_late,
            "commands_waiting": len(self._cmds),
        }

    def status(self) -> LoopStatus:
        """The loop's state now, as one snapshot (what the routers read)."""
        return LoopStatus.from_body(self.status_body(), self.Ts)

    def info(self) -> dict[str, Any]:
        """``GET /api/loop``: the loop runs in this process."""
        return {
            "mode": "thread",
            "alive": True,
            "reason": None,
            "pid": os.getpid(),
            "timing": self.timing,
            "restart": None,
        }

    async def restart(self) -> dict[str, Any]:
        """Nothing to restart: the loop runs in this process (409)."""
        raise CommandError("the loop runs in the server process (PAM_LOOP_PROCESS is off)")

    def status_body(self) -> dict[str, Any]:
        """The ``/api/status`` body except the hub's fields (clients)."""
        k = self._k
        plant = self.plant
        snap = self.timing_snapshot()
        out: dict[str, Any] = {
            "state": self._state,
            "running": self._state == "running",
            "safe_state": self._state == "safe",
            "holding": self._state != "running",
            "plant": plant.name,
            "simulated": bool(plant.simulated),
            "plant_fault": plant.fault,
            "controller": self.controller.config.to_dict(),
            "preset": self.preset,
            "controller_signals": dict(spec(self.controller.config.kind).signals),
            "model": self.controller.model.to_dict(self.model_source),
            "reference": self.reference.to_dict(),
            "load_kg": plant.load_kg,
            "k": k,
            "t": (k - self._k_ref) * self.Ts,
            "t_origin_k": self._k_ref,
            "run_id": self._run_active,
            "open_loop": self._open is not None,
            "theta_limit_deg": self.guard.theta_limit_deg,
            "loop": {
                "timing": self.timing,
                **snap.to_dict(),
                "tick_errors": self.tick_errors,
                "outbox_dropped": self.outbox_dropped,
                "boundary": self.boundary_figures(),
            },
            "alarms": list(self._alarms),
            "command_health": self.command_health.snapshot(),
            "safety": self.safety(),
            "experiment": self.experiment_status(),
            "uptime_s": time.time() - self._started_wall,
        }
        try:
            link = plant.link_stats()
            if link is not None:  # a plant without a link: no "link" key
                out["link"] = dict(link)
        except Exception as exc:  # a broken link_stats must not break /api/status
            out["link"] = {"error": repr(exc)}
        return out


def check_experiment(
    exp: Experiment, theta_limit_deg: float, plant_name: str, simulated: bool
) -> None:
    """Refuse what a loop with this limit and plant cannot run, before anything is applied.

    Parameters
    ----------
    exp : Experiment
        The parsed experiment.
    theta_limit_deg : float
        The loop's trip limit (deg): no reference peak may exceed it.
    plant_name : str
        The live plant's name.
    simulated : bool
        Whether it is simulated (the paper's mode needs no confirmation there).

    Raises
    ------
    ExperimentError
        A reference (at the start or in an event) whose peak exceeds ``theta_limit_deg``.
    PaperModeError
        A controller (at the start or after an event's patch) in the paper's mode on a plant
        that is not simulated.
    """
    refs = [("reference", exp.reference)] + [
        (f"events[{i}].reference", Reference(**ev.value))
        for i, ev in enumerate(exp.events)
        if ev.kind == "reference"
    ]
    for where, ref in refs:
        if ref.peak_deg > theta_limit_deg:
            raise ExperimentError(
                f"{where}.amplitude_deg",
                ref.amplitude_deg,
                f"such that the peak ({ref.peak_deg:g} deg) is <= theta_limit_deg = "
                f"{theta_limit_deg:g} deg",
            )
    if bool(simulated):
        return
    cfg = exp.controller
    configs = [cfg]
    for ev in exp.events:
        if ev.kind == "controller":
            cfg = patch_config(cfg, ev.value)
            configs.append(cfg)
    if any(getattr(c, "mode", None) == "paper" for c in configs):
        raise PaperModeError(paper_mode_message(plant_name))


#: The event kinds an experiment's schedule makes that record their ``scheduled_k`` when late.
_SCHEDULED_KINDS = frozenset({"controller", "load", "reference"})


def _patcher(changes: Mapping[str, Any]) -> Callable[[ConfigBase], ConfigBase]:
    """The configuration in force with ``changes`` (a scheduled controller event's patch)."""
    return lambda cur: patch_config(cur, changes)


def _check_blend(value: object) -> float:
    """``reference_blend_s`` validated: a number in [0, 60] s."""
    return check_ramp_s("reference_blend_s", value)


def _check_start_ramp(value: object) -> float:
    """``start_ramp_s`` validated: a number in [0, 60] s."""
    return check_ramp_s("start_ramp_s", value)
