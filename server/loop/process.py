"""The loop process: the 200 Hz loop in its own OS process, away from the web server's GIL.

Started by the web process (:mod:`server.loop.remote`) with the ``spawn`` start method (a fresh
interpreter: no fork of a threaded process), it builds the plant, the controller and the
:class:`~server.loop.core.LoopService` itself from the settings, owns the safe state, the
supervision of its parent and the run recorder, and runs the ticks on its own deadline thread.
Nothing the web side does (a 2 MB reply, a request flood, a hostile page) runs here.

Threads of this process:

``pam-loop`` (the timing thread)
    Sleeps to absolute deadlines (``loop_clock``: plain ``clock_nanosleep``, or sleep to
    ``loop_spin_us`` before the deadline and spin), SCHED_FIFO where permitted
    (``loop_rt_priority``, :data:`AUTO_RT_PRIORITY` by default) and optionally pinned to a CPU
    (``loop_cpu``). At every tick boundary, ahead of everything else, it reads
    the shared-memory e-stop counter (an e-stop is applied there, at the first boundary after
    the web side wrote it) and checks that its parent is alive (``os.getppid()``, and the
    command pipe's end-of-file seen by the reader thread); then the queued commands; then the
    tick. Each sample and event goes into the shared rings as it is made (a struct pack, about a
    microsecond; an event is JSON), and its timing into the shared timing block (the web side
    computes the percentiles).
main (asyncio)
    Every 10 ms it drains the service's outbox (:class:`~server.loop.hub.Hub` with no clients) to
    the run recorder (:mod:`server.runs.storage`, whose writer is a thread of this process). It runs
    the commands the reader hands over (each decoded by the codec and executed through
    ``LoopService.send``, as in the web process with the loop in it, so it is applied at
    a tick boundary and acknowledged with its k; at most four wait at a boundary), and pushes a
    status snapshot to the web side on every change and five times a second.
reader
    Blocks on the command pipe; end-of-file means the web process is gone.
sender
    Writes replies and status snapshots to the web side, so no other thread ever blocks on the
    pipe.

If the web process's event loop falls silent while a run is in progress (the web side writes a
heartbeat into shared memory at its frame rate; a stopped process, ``SIGSTOP`` or a debugger, or
an event loop blocked for ``web_timeout_s``, 1 s by default), the loop enters the same safe
state, ends the run (``trip``, reason ``web process unresponsive``) and raises an alarm, and
stays in the safe state when the web side comes back: only a start resumes.

If the web process dies the loop enters the safe state for a fault (``hold``: the command
applied, its mean over the policy's hold window),
ends the run (``trip``, reason ``web process lost``), raises an alarm, keeps holding for
:data:`ORPHAN_HOLD_TICKS` ticks while the recorder commits the run's last ticks and events,
then shuts down and exits. A real rig's own command timeout (50 ms, docs/rig-protocol.md)
holds it from then on.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any, ClassVar

from pam_control.loop import SafeState, Sample
from pam_control.plants.base import Plant
from pam_control.runs.schema import SchemaError
from server.loop.core import CommandError, LoopService
from server.loop.shm import (
    H_BEAT_NS,
    H_ESTOP_DONE,
    H_ESTOP_DONE_K,
    H_ESTOP_REQ,
    H_K,
    H_K_DONE,
    H_PID,
    H_WEB_BEAT_NS,
    EventWriter,
    Layout,
    LoopShm,
    SampleWriter,
    ShmTimingStats,
)
from server.loop.wire import decode_command, encode, encode_error
from server.port.commands import (
    ACTOR,
    AddAnnotation,
    Command,
    DeleteRun,
    EStop,
    FlushRecorder,
    OpenLoopHandle,
    RaiseAlarm,
    SetMetaOfRun,
    SetRunMeta,
    SetRunSummary,
    StageHandle,
    StoreRequest,
)
from server.port.events import AnyEvent
from server.port.timing import DeadlineScheduler, TimingSnapshot

__all__ = [
    "AUTO_RT_PRIORITY",
    "CHILD_PUMP_HZ",
    "ORPHAN_HOLD_TICKS",
    "ChildSpec",
    "ProcessLoopService",
    "child_main",
    "spin_sleep",
]

if TYPE_CHECKING:
    from server.runs.context import RunsContext
    from server.runs.storage import RunStore

log = logging.getLogger("pam_control.server.loop")

#: How often the loop process drains its outbox into the rings and the recorder (Hz).
CHILD_PUMP_HZ = 100.0
#: Ticks the loop keeps holding after its parent died, while the recorder commits (20 = 0.1 s).
ORPHAN_HOLD_TICKS = 20
#: Commands from the web side waiting at one tick boundary, at most.
MAX_COMMANDS_PER_BOUNDARY = 4
#: Status snapshots pushed to the web side at least this often (s).
STATUS_EVERY_S = 0.2
#: Pushes for a change, at most this often (s): 50 a second.
STATUS_MIN_S = 0.02
#: SCHED_FIFO priority of the timing thread by default, where the process may have it
#: (benchmarks/bench_clock.py, docs/server.md): the tails of plain sleep under CPU load, gone.
AUTO_RT_PRIORITY = 10


@dataclass(frozen=True)
class ChildSpec:
    """Everything the loop process is started with (picklable, plain data).

    Attributes
    ----------
    settings : dict
        ``Settings.model_dump(exclude_unset=True)`` (the fields given) without the token.
    layout : Layout
        The shared-memory block to attach to.
    parent_pid : int
        The web process.
    k0 : int
        First tick index (a restarted loop continues the numbering).
    run_id0 : int
        The run counter to continue from.
    restart_reason : str or None
        Set when this loop replaces one that died: it starts in the safe state with an alarm.
    """

    settings: dict[str, Any]
    layout: Layout
    parent_pid: int
    k0: int = 0
    run_id0: int = 0
    restart_reason: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def spin_sleep(spin_ns: int) -> Callable[[float], None]:
    """A ``sleep(seconds)`` that sleeps to ``spin_ns`` before the end, then spins on the clock.

    Parameters
    ----------
    spin_ns : int
        The spun part (ns); the rest is ``time.sleep`` (``clock_nanosleep``).
    """
    clock = time.monotonic_ns
    sleep = time.sleep

    def _sleep(seconds: float) -> None:
        end = clock() + int(seconds * 1e9)
        coarse = end - spin_ns - clock()
        if coarse > 0:
            sleep(coarse / 1e9)
        while clock() < end:
            pass

    return _sleep


class ProcessLoopService(LoopService):
    """The loop service as the loop process runs it.

    Adds, at every tick boundary and ahead of the queued commands: the shared-memory e-stop
    check and the parent check. Its timing statistics live in shared memory, its timing thread
    takes the clock settings, and :meth:`status` leaves the percentiles to the web side.
    """

    def bind(
        self,
        mem: LoopShm,
        parent_pid: int,
        *,
        clock: str = "sleep",
        spin_us: float = 500.0,
        cpu: int | None = None,
        rt_priority: int | None = None,
        web_timeout_s: float = 1.0,
    ) -> None:
        """Attach to the shared block and the parent (call once, before ticking).

        Parameters
        ----------
        mem : LoopShm
            The block.
        parent_pid : int
            The web process's pid; a different ``os.getppid()`` means it died.
        clock : {"sleep", "spin"}
            How the timing thread waits for a deadline.
        spin_us : float
            With ``spin``: the last part of the wait, spun (µs).
        cpu : int or None
            Pin the timing thread to this CPU.
        rt_priority : int or None
            SCHED_FIFO priority of the timing thread; None: :data:`AUTO_RT_PRIORITY` where the
            process may (quietly normal scheduling where it may not); 0: off.
        web_timeout_s : float
            The web side's heartbeat older than this (s) while running: the safe state for a
            fault (:meth:`_web_silent`); 0: not watched.
        """
        self.mem = mem
        self._hdr = mem.header
        self.stats = ShmTimingStats(mem, self.Ts)  # type: ignore[assignment]
        self._ring = SampleWriter(mem)
        self._ring_events = EventWriter(mem, self._ring)
        #: An event went out since the status was last pushed to the web side.
        self.changed = False
        self._parent_pid = int(parent_pid)
        self._estop_seen = int(self._hdr[H_ESTOP_DONE])
        self.web_timeout_ns = round(float(web_timeout_s) * 1e9)
        #: Set while the web side's heartbeat is stale (after the safe state it caused).
        self.web_silent: str | None = None
        self.clock = clock
        self.spin_ns = round(spin_us * 1e3)
        self.cpu = cpu
        self.rt_auto = rt_priority is None
        self.rt_priority = AUTO_RT_PRIORITY if rt_priority is None else int(rt_priority)
        #: What the timing thread got: its SCHED_FIFO priority (0: normal) and CPU set.
        self.clock_applied: dict[str, Any] = {"clock": clock, "rt_priority": 0, "cpu": None}
        #: Set by the reader thread when the command pipe ends (the web process is gone).
        self.lost_reason: str | None = None
        #: Set at the tick boundary that entered the safe state for a lost parent.
        self.orphaned: str | None = None
        #: Called (on the timing thread) once the loop has entered that safe state.
        self.on_orphan: Callable[[], None] | None = None
        z = 0.0
        self._blank = TimingSnapshot(self.Ts * 1e3, 0, 0, z, z, z, z, z, z, z, 0, 0, z)
        self._hdr[H_PID] = os.getpid()
        self._hdr[H_K] = self._k
        self._hdr[H_K_DONE] = self._k

    def continue_from(self, k0: int, run_id0: int, restart_reason: str | None) -> None:
        """Continue the numbering of a loop that died; start in the safe state if it did."""
        self._k = int(k0)
        self._k_ref = self._k
        self._run_id = int(run_id0)
        self._safe = SafeState("vent", 0.0, self._k, cause="reset")
        self._hdr[H_K] = self._k
        self._hdr[H_K_DONE] = self._k
        if restart_reason is not None:
            self._state = "safe"
            self._raise_alarm("loop", f"loop process restarted after: {restart_reason}")

    @property
    def run_counter(self) -> int:
        """The last run id given (runs are numbered across restarts of the loop process)."""
        return self._run_id

    def _push(self, item: Sample | AnyEvent) -> None:
        # Into the rings at once, on the thread that made it (the timing thread while ticking),
        # so the web side sees every tick the loop ran; and into the outbox, for the recorder.
        super()._push(item)
        if isinstance(item, dict):
            self._ring_events.write(item)
            self.changed = True
        else:
            self._ring.write_one(item)

    # -- at every tick boundary, ahead of the queued commands ------------------------------------
    def _tick(self) -> None:
        hdr = self._hdr
        hdr[H_K] = self._k
        now = time.monotonic_ns()
        hdr[H_BEAT_NS] = now
        req = int(hdr[H_ESTOP_REQ])
        if req != self._estop_seen:
            self._estop_now(req)
        if self.orphaned is None and (
            self.lost_reason is not None or os.getppid() != self._parent_pid
        ):
            self._orphan(self.lost_reason or f"web process {self._parent_pid} exited")
        if self.web_timeout_ns > 0:
            beat = int(hdr[H_WEB_BEAT_NS])
            if beat > 0 and now - beat > self.web_timeout_ns:
                if self.web_silent is None:
                    self._web_silent((now - beat) / 1e9)
            elif self.web_silent is not None:
                self.web_silent = None
                log.warning("the web process answers again; the loop stays in the safe state")
        super()._tick()

    def _safe_tick(self) -> None:
        super()._safe_tick()
        self._hdr[H_K_DONE] = self._k

    def _estop_now(self, req: int) -> None:
        """The e-stop of the shared counter, at this boundary (tick k is the first held)."""
        self._estop_seen = req
        self._do_estop()
        self._hdr[H_ESTOP_DONE_K] = self._k
        self._hdr[H_ESTOP_DONE] = req

    def _estop_command(self, cmd: EStop) -> dict[str, Any]:
        """The e-stop command; one that acknowledges shared-memory request ``cmd.request``.

        Runs at a boundary after the shared-memory check, so that request is normally applied
        already (its tick is :attr:`estop_k`); with manual timing (no tick since the request)
        it is applied here.
        """
        if not cmd.request:
            return super()._estop_command(cmd)
        if self._estop_seen < cmd.request:
            self._estop_now(max(cmd.request, int(self._hdr[H_ESTOP_REQ])))
        return {"changed": True}

    @property
    def estop_applied(self) -> int:
        """How many shared-memory e-stop requests this loop has applied (the counter's value)."""
        return self._estop_seen

    @property
    def estop_k(self) -> int:
        """The tick of the last e-stop the shared counter applied (its first held tick)."""
        return int(self._hdr[H_ESTOP_DONE_K])

    def _web_silent(self, age_s: float) -> None:
        """The web side's heartbeat is ``age_s`` old: while running, the safe state for a fault.

        Its event loop is stopped or blocked, so no operator can see the rig or reach its
        e-stop through it. A safe state already in force keeps its command; the loop stays in
        the safe state when the web side comes back (only a start resumes).
        """
        reason = f"web process unresponsive for {age_s:.2f} s"
        self.web_silent = reason
        log.warning("%s", reason)
        if self._state != "running":
            return
        self._enter_safe("fault")
        self._end_run("trip", reason)
        self._state = "safe"
        u = self._safe.command(self._k)
        if u == 0.0:
            self.plant.hold()
        else:
            self.plant.write(u)
        self._raise_alarm("supervisor", reason)

    def _orphan(self, reason: str) -> None:
        """The web process is gone: the safe state for a fault (hold), end the run, alarm."""
        self.orphaned = reason
        if self._state == "running":  # a safe state already in force keeps its command
            self._enter_safe("fault")
        self._end_run("trip", f"web process lost: {reason}")
        self._state = "safe"
        u = self._safe.command(self._k)
        try:
            if u == 0.0:
                self.plant.hold()
            else:
                self.plant.write(u)
        finally:
            self._raise_alarm("supervisor", f"web process lost: {reason}")
            cb = self.on_orphan
            if cb is not None:
                cb()

    # -- the clock -------------------------------------------------------------------------------
    def _thread_main(self) -> None:
        if self.cpu is not None:
            try:  # pid 0: this thread only (Linux)
                os.sched_setaffinity(0, {int(self.cpu)})
                self.clock_applied["cpu"] = int(self.cpu)
            except (AttributeError, OSError, ValueError) as exc:
                log.warning("loop_cpu %s not applied: %s", self.cpu, exc)
        if self.rt_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
                self.clock_applied["rt_priority"] = self.rt_priority
            except (AttributeError, OSError) as exc:
                if self.rt_auto:  # the default: FIFO where permitted, else normal scheduling
                    log.info("SCHED_FIFO not permitted (%s): normal scheduling", exc)
                else:
                    log.warning("rt_priority %d not applied: %s", self.rt_priority, exc)
        sleep = spin_sleep(self.spin_ns) if self.clock == "spin" else time.sleep
        self._run_deadlines(DeadlineScheduler(self.period_ns, sleep=sleep))

    def timing_snapshot(self, max_age_s: float = 0.2) -> TimingSnapshot:
        """Zeros: the web side computes the figures from the shared block."""
        return self._blank


class _Sender:
    """A thread writing messages to the web side; nothing else ever blocks on the pipe."""

    #: The marker of "send the latest status snapshot" (compared by identity).
    _STATUS: ClassVar[dict[str, Any]] = {}

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self.q: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()
        self.broken = False
        self._status: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, name="pam-loop-sender", daemon=True)
        self.thread.start()

    def send(self, msg: dict[str, Any]) -> None:
        if not self.broken:
            self.q.put(msg)

    def send_status(self, msg: dict[str, Any]) -> None:
        """Queue a status snapshot; one not sent yet is replaced (at most one ever waits)."""
        if self.broken:
            return
        with self._lock:
            waiting = self._status is not None
            self._status = msg
        if not waiting:
            self.q.put(self._STATUS)

    def close(self, timeout_s: float = 2.0) -> None:
        self.q.put(None)
        self.thread.join(timeout_s)
        with contextlib.suppress(OSError):
            self.conn.close()

    def _run(self) -> None:
        while True:
            msg: dict[str, Any] | None = self.q.get()
            if msg is None:
                return
            if msg is self._STATUS:
                with self._lock:
                    msg, self._status = self._status, None
                if msg is None:  # pragma: no cover - defensive
                    continue
            try:
                self.conn.send(msg)
            except (OSError, EOFError, ValueError):
                self.broken = True  # the web process is gone; the loop finds out on its own
                return


class LoopChild:
    """The loop process's main: builds everything, serves commands, shuts down in order."""

    def __init__(self, spec: ChildSpec, cmd: Connection, out: Connection) -> None:
        self.spec = spec
        self.cmd = cmd
        self.out = _Sender(out)
        self.svc: ProcessLoopService | None = None
        self.hub: Any = None
        self.runs: RunsContext | None = None
        #: The loop process's own writer (``check_stall`` from the pump), when recording.
        self.writer: RunStore | None = None
        self.mem: LoopShm | None = None
        self._stop_reason: str | None = None
        self._stop_reply: int | None = None
        self._stopping: asyncio.Event | None = None
        self._status_seq = 0
        self._last_push = 0.0
        self._sem: asyncio.Semaphore | None = None
        self._handles: dict[int, OpenLoopHandle | StageHandle] = {}
        self._next_handle = 0
        #: The database ids of runs last sent to the web side (None: the database refused it).
        self._db_ids_sent: dict[int, int | None] = {}
        self._plant: Plant | None = None

    # -- life cycle ------------------------------------------------------------------------------
    async def run(self) -> int:
        from server.loop.build import build_service
        from server.loop.hub import Hub
        from server.rig.plants import make_live_plant
        from server.settings import Settings

        loop = asyncio.get_running_loop()
        self.loop = loop
        self._stopping = asyncio.Event()
        self._sem = asyncio.Semaphore(MAX_COMMANDS_PER_BOUNDARY)
        spec = self.spec
        try:
            settings = Settings(**spec.settings)
            logging.basicConfig(
                level=getattr(logging, settings.log_level.upper(), logging.INFO),
                format="%(levelname)s:     [loop] %(message)s",
            )
            self.mem = mem = LoopShm.attach(spec.layout)
            plant = make_live_plant(settings)
            self._plant = plant
            svc = build_service(settings, plant, service_cls=ProcessLoopService)
            assert isinstance(svc, ProcessLoopService)
            svc.bind(
                mem,
                spec.parent_pid,
                clock=settings.loop_clock,
                spin_us=settings.loop_spin_us,
                cpu=settings.loop_cpu,
                rt_priority=(
                    settings.loop_rt_priority
                    if settings.loop_rt_priority is not None
                    else (settings.rt_priority or None)
                ),
                web_timeout_s=settings.web_timeout_s,
            )
            if spec.k0 or spec.run_id0 or spec.restart_reason:
                svc.continue_from(spec.k0, spec.run_id0, spec.restart_reason)
            self.svc = svc
            res = plant.start()
            if asyncio.iscoroutine(res):
                await res
            self.hub = Hub(svc, CHILD_PUMP_HZ, 1.0, 1.0)  # the outbox to the recorder
            if settings.record:
                self.runs, self.writer = await asyncio.to_thread(self._open_store, settings, svc)

            def _orphaned() -> None:  # on the timing thread
                loop.call_soon_threadsafe(self._begin_stop, "orphan")

            svc.on_orphan = _orphaned
        except Exception as exc:
            if isinstance(exc, SchemaError):  # a known refusal: its message says it all
                log.error("the loop process could not start: %s", exc)
            else:
                log.exception("the loop process could not start")
            self.out.send({"type": "failed", "error": f"{type(exc).__name__}: {exc}"})
            self.out.close()
            return 1
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGTERM, self._begin_stop, "SIGTERM")
        if settings.gc_freeze:
            gc.collect()
            gc.freeze()
        if settings.switch_interval_ms is not None:
            sys.setswitchinterval(settings.switch_interval_ms / 1e3)
        reader = threading.Thread(target=self._reader, name="pam-loop-reader", daemon=True)
        reader.start()
        self.out.send(
            {
                "type": "ready",
                "pid": os.getpid(),
                "Ts": svc.Ts,
                "db_path": None if self.runs is None else str(self.runs.db_path),
                **self._status_msg(),
            }
        )
        pump = loop.create_task(self._pump_loop(), name="pam-loop-pump")
        await self._stopping.wait()
        await self._shutdown(pump)
        return 0

    def _open_store(self, settings: Any, svc: LoopService) -> tuple[RunsContext, RunStore | None]:
        """The run context, and its writer (a :class:`RunStore` in this process)."""
        from server.runs.context import make_runs_context
        from server.runs.storage import Retention

        loop = self.loop
        max_mb = settings.retention_max_mb
        days = settings.retention_days
        retention = Retention(
            max_bytes=None if max_mb is None else int(max_mb * 1024 * 1024),
            max_age_s=None if days is None else float(days) * 86400.0,
        )

        def on_alarm(message: str) -> None:
            # From the writer thread: raised on the loop at a tick boundary like any change.
            def _submit() -> None:
                if svc._accepting:
                    task = loop.create_task(svc.send(RaiseAlarm("recording", message)))
                    task.add_done_callback(lambda t: t.cancelled() or t.exception())

            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(_submit)

        def on_loss(message: str) -> None:
            # The lost count grew (writer thread): the active recording alarm follows it.
            def _submit() -> None:
                if svc._accepting:
                    cmd = RaiseAlarm("recording", message, update=True)
                    task = loop.create_task(svc.send(cmd))
                    task.add_done_callback(lambda t: t.cancelled() or t.exception())

            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(_submit)

        from server.runs.storage import RunStore

        ctx = make_runs_context(
            settings.db, svc, True, retention=retention, on_alarm=on_alarm, on_loss=on_loss
        )
        return ctx, ctx.store if isinstance(ctx.store, RunStore) else None

    def _begin_stop(self, reason: str, reply_id: int | None = None) -> None:
        if self._stop_reason is None:
            self._stop_reason = reason
        if reply_id is not None:
            self._stop_reply = reply_id
        assert self._stopping is not None
        self._stopping.set()

    async def _shutdown(self, pump: asyncio.Task[None]) -> None:
        svc, hub = self.svc, self.hub
        assert svc is not None and self.mem is not None
        reason = self._stop_reason or "shutdown"
        log.debug("stopping (%s) at k=%d", reason, svc.k)
        if reason == "orphan":
            # Keep holding a few ticks (the hold command is written every tick) while the
            # recorder takes the run's last ticks; then stop.
            k_end = svc.k + ORPHAN_HOLD_TICKS
            for _ in range(200):
                if svc.k >= k_end or svc.timing == "manual":
                    break
                await asyncio.sleep(svc.Ts)
        pump.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await pump
        await svc.shutdown()
        hub.pump()  # the last samples and events (the run's end) to the recorder
        log.debug("stopped ticking at k=%d", svc.k)
        if self.runs is not None and self.runs.store is not None:
            await asyncio.to_thread(self.runs.store.close)
            log.debug("run store closed")
        if self._plant is not None:
            try:
                res = self._plant.close()
                if asyncio.iscoroutine(res):
                    await res
            except Exception:
                log.exception("plant.close() failed")
        self._push_status(force=True)
        if self._stop_reply is not None:
            self._reply(self._stop_reply, k=svc.k, value=None)
        self.out.send({"type": "bye", "reason": reason})
        self.out.close()
        if reason == "orphan":
            self.mem.unlink()  # nobody else will
        with contextlib.suppress(OSError):
            self.cmd.close()
        log.debug("loop process done (%s)", reason)

    # -- the web side's messages -------------------------------------------------------------------
    def _reader(self) -> None:
        loop = self.loop
        while True:
            try:
                msg = self.cmd.recv()
            except (EOFError, OSError):
                svc = self.svc
                if svc is not None and self._stop_reason is None:
                    svc.lost_reason = "command pipe closed"
                    if svc.timing == "manual" or not svc.ticking:
                        loop.call_soon_threadsafe(self._orphan_now)
                return
            with contextlib.suppress(RuntimeError):  # the event loop has closed
                loop.call_soon_threadsafe(self._dispatch, msg)

    def _orphan_now(self) -> None:
        # No timing thread to notice it at a boundary (manual timing, or not ticking yet).
        svc = self.svc
        if svc is not None and svc.orphaned is None:
            svc._orphan(svc.lost_reason or "web process lost")

    def _dispatch(self, msg: dict[str, Any]) -> None:
        op = msg.get("op")
        svc = self.svc
        assert svc is not None
        if op == "start_ticking":  # in order with what follows (autostart)
            svc.start_ticking()
            return
        if op == "shutdown":
            self._begin_stop("shutdown", int(msg["id"]))
            return
        self.loop.create_task(self._handle(msg))

    async def _handle(self, msg: dict[str, Any]) -> None:
        svc = self.svc
        assert svc is not None and self._sem is not None
        mid = int(msg["id"])
        op = msg.get("op")
        try:
            if op == "cmd":
                cmd = decode_command(msg["cmd"])
                if not isinstance(cmd, Command):
                    raise ValueError(f"{type(cmd).__name__} is not a loop command")
                by = msg.get("by")
                ACTOR.set(by if isinstance(by, dict) else None)  # this task's: the command's sender
                if isinstance(cmd, EStop):  # first at the boundary, never behind the others
                    applied = await svc.send(cmd)
                    k = svc.estop_k if cmd.request else applied.k
                    self._reply(mid, k=k, value=applied.value)
                    return
                async with self._sem:
                    applied = await svc.send(cmd)
                if isinstance(applied.value, OpenLoopHandle | StageHandle):
                    self._reply(mid, k=applied.k, handle=self._track(applied.value))
                else:
                    self._reply(mid, k=applied.k, value=applied.value)
            elif op == "step":
                if svc.timing != "manual":
                    raise CommandError("step is for manual timing only")
                k = svc.step(int(msg["n"]))
                self._reply(mid, k=k, value=k)
            elif op == "store":
                req = decode_command(msg["req"])
                if not isinstance(req, StoreRequest):
                    raise ValueError(f"{type(req).__name__} is not a run recorder request")
                value = await self._store_op(req)
                self._reply(mid, k=svc.k, value=value)
            elif op == "status":
                self._reply(mid, k=svc.k, value=None)
            else:
                raise ValueError(f"unknown operation {op!r}")
        except Exception as exc:
            self._reply(mid, error=exc)

    async def _store_op(self, req: StoreRequest[Any]) -> Any:
        store = None if self.runs is None else self.runs.store
        if store is None:
            raise RuntimeError("the run store is not open")
        match req:
            case FlushRecorder(timeout_s=timeout_s):
                self.hub.pump()  # everything the loop emitted so far goes to the writer first
                return await asyncio.to_thread(store.flush, float(timeout_s))
            case DeleteRun(run_id=run_id):
                return await asyncio.wrap_future(store.delete_run(run_id))
            case SetRunSummary(run_id=run_id, summary=summary):
                await asyncio.wrap_future(store.set_summary(run_id, dict(summary)))
                return None
            case SetRunMeta(run_id=run_id, changes=changes):
                self.hub.pump()  # a run just started is the writer's before its label
                return await asyncio.wrap_future(store.set_meta(run_id, dict(changes)))
            case AddAnnotation(text=text, run_id=run_id, t=t, k=k, by=by):
                fut = store.add_annotation(text, run_id=run_id, t=t, k=k, by=by)
                return await asyncio.wrap_future(fut)
            case SetMetaOfRun(svc_run=svc_run, changes=changes):  # never waits for the id
                rec = None if self.runs is None else self.runs.recorder
                if rec is None:
                    raise RuntimeError("the run recorder is not open")
                self.hub.pump()  # the run's start reaches the recorder first
                return await asyncio.wrap_future(rec.set_meta_of_run(svc_run, dict(changes)))
        raise ValueError(f"{type(req).__name__} is not a run recorder request")

    def _track(self, handle: OpenLoopHandle | StageHandle) -> dict[str, Any]:
        self._next_handle += 1
        hid = self._next_handle
        self._handles[hid] = handle
        stage = isinstance(handle, StageHandle)

        def done(fut: asyncio.Future[Any]) -> None:
            self._handles.pop(hid, None)
            if fut.cancelled():
                self.out.send({"type": "open_loop", "hid": hid, "error": {"type": "Cancelled"}})
            elif fut.exception() is not None:
                err = encode_error(fut.exception())  # type: ignore[arg-type]
                self.out.send({"type": "open_loop", "hid": hid, "error": err})
            elif stage:  # a commissioning stage's outcome (its records: plain floats)
                self.out.send({"type": "open_loop", "hid": hid, "outcome": encode(fut.result())})
            else:
                self.out.send({"type": "open_loop", "hid": hid, "k_end": fut.result()})

        handle.done.add_done_callback(done)
        return {"hid": hid, "k_start": handle.k_start, "n": handle.n, "stage": stage}

    # -- replies and status ------------------------------------------------------------------------
    def _status_msg(self) -> dict[str, Any]:
        svc = self.svc
        assert svc is not None
        self._status_seq += 1
        extra: dict[str, Any] = {
            "run_counter": svc.run_counter,
            "orphaned": svc.orphaned,
            "clock": dict(svc.clock_applied),
            # the shared-memory e-stops this status already shows (the web side marks a status
            # older than an e-stop it has seen applied as safe until the next one arrives)
            "estop_applied": svc.estop_applied,
        }
        runs = self.runs
        if runs is not None and runs.store is not None and runs.recorder is not None:
            # Whatever the recorder's state, the reply and the status go out: a failure here
            # would hold every command's answer (a refused run's id is None, not an int).
            try:
                extra["recorder"] = runs.store.status()
                ids: dict[str, int | None] = {}
                sent = self._db_ids_sent
                for rid, fut in list(runs.recorder.db_ids.items()):
                    if not fut.done() or fut.exception() is not None:
                        continue
                    value = fut.result()
                    dbid = None if value is None else int(value)
                    if rid not in sent or sent[rid] != dbid:
                        ids[str(rid)] = dbid
                        sent[rid] = dbid
                if len(sent) > 1000:
                    for rid in sorted(sent)[:-1000]:
                        del sent[rid]
                if ids:
                    extra["db_ids"] = ids
            except Exception:  # pragma: no cover - a bug here must not hold the replies
                log.exception("recorder status failed")
        return {"seq": self._status_seq, "status": encode(svc.status_body()), "extra": extra}

    def _push_status(self, force: bool = False) -> None:
        svc = self.svc
        now = time.monotonic()
        # A change is pushed at once, but not more often than STATUS_MIN_S: an experiment's
        # events (16 a tick at most) each set ``changed``, and a status costs ~1 ms to encode.
        # A command's reply carries its own status, so no reply waits for this.
        changed = svc is not None and svc.changed and now - self._last_push >= STATUS_MIN_S
        if force or changed or now - self._last_push >= STATUS_EVERY_S:
            if svc is not None:
                svc.changed = False
            self._last_push = now
            self.out.send_status({"type": "status", **self._status_msg()})

    def _reply(
        self,
        mid: int,
        *,
        k: int | None = None,
        value: Any = None,
        handle: dict[str, Any] | None = None,
        error: BaseException | None = None,
    ) -> None:
        msg: dict[str, Any] = {"type": "reply", "id": mid}
        try:
            status = self._status_msg()
        except Exception:  # pragma: no cover - the answer goes out without a fresh status
            log.exception("status snapshot failed")
            status = {}
        if error is not None:
            msg["error"] = encode_error(error)
        else:
            msg["k"] = k
            try:
                msg["value"] = encode(value)
            except TypeError as exc:
                msg.pop("k")
                msg["error"] = encode_error(exc)
            if handle is not None:
                msg["handle"] = handle
        msg.update(status)
        self.out.send(msg)

    async def _pump_loop(self) -> None:
        period = 1.0 / CHILD_PUMP_HZ
        hub = self.hub
        while True:
            await asyncio.sleep(period)
            try:
                hub.pump()
                if self.writer is not None:
                    self.writer.check_stall()  # a writer stuck in SQLite cannot say so itself
                self._push_status()
            except Exception:  # pragma: no cover - a bug here must not stop the pump
                log.exception("loop process pump failed")


def child_main(spec: ChildSpec, cmd: Connection, out: Connection) -> None:
    """The loop process's entry point (``multiprocessing`` spawn target)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the process group: the web side
    # shuts this process down in order
    code = 1
    try:
        code = asyncio.run(LoopChild(spec, cmd, out).run())
    finally:
        logging.shutdown()
    if code:
        sys.exit(code)
