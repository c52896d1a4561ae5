"""The web side of the loop process: its :class:`~server.port.port.LoopPort`, and its supervision.

:class:`RemoteLoopService` is the port the app holds (``app.state.service``) when the loop runs
in its own process: the routers, the hub and the jobs send it the same command objects
(:mod:`server.port.commands`) and read the same :class:`~server.port.port.LoopStatus` as from
the loop in this process, and get the same replies and the same exceptions (so the same HTTP
codes). Underneath:

- **Commands** go to the loop process (:mod:`server.loop.process`) through the one codec
  (:mod:`server.loop.wire`), on a pipe written by a sender thread; the loop process executes
  them with the same core method as in this process. The event loop never blocks on the pipe,
  at most :data:`MAX_IN_FLIGHT` wait for an answer (beyond: 503), and each is acknowledged
  with the k it was applied at and a fresh status.
- **E-stop** first increments a counter in shared memory, which the loop reads at every tick
  boundary ahead of everything else; the acknowledged command that follows only fetches the k.
- **Samples** come from the shared-memory ring and **events** from the event ring
  (:mod:`server.loop.shm`), merged back into tick order; the hub drains them at its frame rate like
  the in-process outbox. Timing percentiles are computed here from the shared timing window.
- **Status** is the loop's last pushed snapshot (on every change and five times a second) with
  k, timing and the process's figures read at the time of the request: a request flood costs
  the loop process nothing.
- **Supervision**: a reader thread gets end-of-file on the pipe the moment the loop process
  dies; from then on ``/api/status`` and the command routes answer 503 with the reason, every
  WebSocket client gets a ``loop`` event, and ``POST /api/loop/restart`` starts a new loop
  process, which continues the tick numbering in the safe state with an alarm.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, TypeVar, cast

from pam_control.loop import Sample
from server.loop.core import CommandError, OpenLoopAbortedError, ServiceStoppedError
from server.loop.process import ChildSpec, child_main
from server.loop.shm import (
    H_BEAT_NS,
    H_ESTOP_DONE,
    H_ESTOP_DONE_K,
    H_ESTOP_REQ,
    H_ESTOP_REQ_K,
    H_K_DONE,
    H_PID,
    H_WEB_BEAT_NS,
    EventReader,
    LoopShm,
    SampleReader,
    ShmTimingStats,
)
from server.loop.wire import LoopUnavailableError, decode, decode_error, encode_command
from server.port.commands import (
    ACTOR,
    AddAnnotation,
    Applied,
    Command,
    DeleteRun,
    EStop,
    FlushRecorder,
    OpenLoopHandle,
    SetMetaOfRun,
    SetRunMeta,
    SetRunSummary,
    StageHandle,
    StoreRequest,
)
from server.port.events import AnyEvent, LoopEvent
from server.port.port import Listener, LoopStatus
from server.port.timing import SnapshotCache, TimingStats
from server.settings import Settings

__all__ = [
    "MAX_IN_FLIGHT",
    "LoopBusyError",
    "LoopStartError",
    "RemoteLoopService",
    "loop_process_enabled",
    "start_loop_process",
]

log = logging.getLogger("pam_control.server.loop")

R = TypeVar("R")

#: Commands waiting for the loop's answer, at most (an e-stop always goes through).
MAX_IN_FLIGHT = 64
#: Rows of the sample ring (60 s at 200 Hz): how long the web side may stall without a loss.
RING_ROWS = 12_000


class LoopBusyError(ServiceStoppedError):
    """The command channel is full (HTTP 503): too many commands wait for the loop."""

    status_code = 503


class LoopStartError(RuntimeError):
    """The loop process could not start (its message says why)."""


def loop_process_enabled(settings: Settings, plant: object | None = None) -> bool:
    """Whether the app runs the loop in its own process.

    ``settings.loop_process`` if set; by default yes with ``timing="thread"`` when no plant
    object is handed in (a plant object cannot cross to another process).

    Raises
    ------
    ValueError
        If ``loop_process`` is on and a plant object is given.
    """
    if settings.loop_process is None:
        return settings.timing == "thread" and plant is None
    if settings.loop_process and plant is not None:
        raise ValueError(
            "loop_process is on: the loop process builds its own plant from the settings "
            "(a plant object cannot be handed to it)"
        )
    return bool(settings.loop_process)


async def start_loop_process(settings: Settings) -> RemoteLoopService:
    """Start the loop process and return its proxy (ready: the plant is built, not ticking)."""
    svc = RemoteLoopService(settings)
    await svc.launch()
    return svc


def _describe_exit(code: int | None, bye: str | None) -> str:
    if code is None:
        return "loop process did not exit"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"loop process killed by {name}"
    if bye:
        return f"loop process exited ({bye})"
    return f"loop process exited with code {code}"


class RemoteRunWriter:
    """The recorder port's :class:`~server.port.recorder.RunWriter` when the loop process
    records: its writer, reached by commands, its state read from the process's status."""

    def __init__(self, svc: RemoteLoopService, path: Path) -> None:
        self._svc = svc
        self.path = path

    def _rec(self) -> dict[str, Any]:
        rec = self._svc._extra.get("recorder")
        return rec if isinstance(rec, dict) else {}

    @property
    def current_run_id(self) -> int | None:
        rid = self._rec().get("run_id")
        return None if rid is None else int(rid)

    @property
    def recording(self) -> bool:
        return bool(self._rec().get("recording", False))

    def status(self) -> dict[str, Any]:
        out = dict(self._rec())
        out.setdefault("db", str(self.path))
        out["writer"] = "loop process"
        return out

    def delete_run(self, run_id: int) -> concurrent.futures.Future[bool]:
        return self._svc._store_request(DeleteRun(int(run_id)))

    def set_summary(
        self, run_id: int, summary: Mapping[str, Any]
    ) -> concurrent.futures.Future[Any]:
        return self._svc._store_request(SetRunSummary(int(run_id), dict(summary)))

    def set_meta(
        self, run_id: int, changes: Mapping[str, str | None]
    ) -> concurrent.futures.Future[dict[str, Any]]:
        return self._svc._store_request(SetRunMeta(int(run_id), dict(changes)))

    def add_annotation(
        self,
        text: str,
        *,
        run_id: int | None = None,
        t: float | None = None,
        k: int | None = None,
        by: Mapping[str, str] | None = None,
    ) -> concurrent.futures.Future[dict[str, Any]]:
        return self._svc._store_request(
            AddAnnotation(text, run_id, t, k, None if by is None else dict(by))
        )

    def flush(self, timeout_s: float = 5.0) -> bool:
        try:
            fut = self._svc._store_request(FlushRecorder(timeout_s))
            return bool(fut.result(timeout_s + 5.0))
        except Exception:
            return False

    def close(self) -> None:
        """Nothing: the loop process closes its store when it stops."""


class RemoteRunIds:
    """The recorder port's :class:`~server.port.recorder.RunIds` when the loop process records:
    the run ids it reported in its status."""

    def __init__(self, svc: RemoteLoopService) -> None:
        self._svc = svc
        self.db_ids = svc._db_ids

    def set_meta_of_run(
        self, svc_run: int, changes: Mapping[str, str | None]
    ) -> concurrent.futures.Future[dict[str, Any] | None]:
        """``label`` / ``notes`` of the service's run ``svc_run``, in order after its start:
        the loop process's recorder writes them without waiting for the run's id."""
        return self._svc._store_request(SetMetaOfRun(int(svc_run), dict(changes)))


class RemoteLoopService(SnapshotCache):
    """The loop service's API for a loop running in its own process (see the module docstring).

    Parameters
    ----------
    settings : Settings
        The app's settings; the loop process builds its plant, controller and service from them.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.timing = settings.timing
        self.Ts = 0.005
        self.period_ns = round(self.Ts * 1e9)
        self.listeners: list[Listener] = []
        self.stats: Any = TimingStats(self.Ts, 1)
        self.alive = False
        self.reason: str | None = "not started"
        self.pid: int | None = None
        self.exitcode: int | None = None
        self.restarts = 0
        self.started_at: float | None = None
        self.down_at: float | None = None
        self.db_path: Path | None = None
        self._status: dict[str, Any] = {}
        self._status_seq = 0
        self._extra: dict[str, Any] = {}
        self._status_cache: tuple[int, bool, LoopStatus] | None = None
        self._db_ids: dict[int, concurrent.futures.Future[int | None]] = {}
        self._pending: dict[int, tuple[concurrent.futures.Future[Any], Callable[..., Any]]] = {}
        self._next_id = 0
        self._lock = threading.Lock()
        self._handles: dict[int, asyncio.Future[Any]] = {}
        self._early: dict[int, dict[str, Any]] = {}
        self._mem: LoopShm | None = None
        self._samples: SampleReader | None = None
        self._events: EventReader | None = None
        self._backlog: list[Sample | AnyEvent] = []
        self._down_event: LoopEvent | None = None
        self._gen = 0
        self._proc: Any = None
        self._gone: threading.Event | None = None
        self._outq: queue.SimpleQueue[dict[str, Any] | None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started_wall = time.time()
        self._ticking = False
        self._accepting = True
        self._shutting_down = False
        self._restart_lock: asyncio.Lock | None = None
        self.samples_lost = 0
        self.events_lost = 0
        self.estop_requests = 0
        #: E-stops that came through the dedicated listener (:mod:`server.api.estop_port`).
        self.estop_direct_requests = 0
        # The e-stop counter is written from the event loop and from the listener's thread; the
        # block is closed only under this lock, so that thread never reads a closed block.
        self._mem_lock = threading.Lock()

    # -- the process ---------------------------------------------------------------------------
    async def launch(
        self, k0: int = 0, run_id0: int = 0, restart_reason: str | None = None
    ) -> None:
        """Start a loop process and wait until it is ready (its plant built, not ticking yet).

        Raises
        ------
        LoopStartError
            If it fails to build its plant or service, or is not ready in time.
        """
        self._loop = asyncio.get_running_loop()
        st = self.settings
        window = max(1, round(st.timing_window_s / self.Ts))
        mem = LoopShm.create(ring_rows=RING_ROWS, window=window)
        ctx = mp.get_context("spawn")  # a fresh interpreter: never fork a threaded process
        cmd_r, cmd_w = ctx.Pipe(duplex=False)
        out_r, out_w = ctx.Pipe(duplex=False)
        # The fields that were given (some settings depend on which were: the preset or the
        # paper's law), without the tokens: the loop process serves no requests. They are given
        # as None, not left out: left out, the child would read PAM_TOKEN / PAM_VIEWER_TOKEN
        # from the environment it inherits (a viewer token from there beside --token T made
        # the child's settings invalid: "viewer_token needs an operator token").
        dump = st.model_dump(exclude_unset=True)
        for secret in ("token", "viewer_token"):
            dump[secret] = None
        spec = ChildSpec(
            settings=dump,
            layout=mem.layout,
            parent_pid=os.getpid(),
            k0=int(k0),
            run_id0=int(run_id0),
            restart_reason=restart_reason,
        )
        proc = ctx.Process(target=child_main, args=(spec, cmd_r, out_w), name="pam-loop")
        proc.daemon = True
        proc.start()
        cmd_r.close()  # ours are the other ends: EOF on out_r means the process is gone
        out_w.close()
        self._gen += 1
        gen = self._gen
        ready: concurrent.futures.Future[dict[str, Any]] = concurrent.futures.Future()
        outq: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()
        gone = threading.Event()  # set by the reader once the process is reaped (its only join)
        threading.Thread(
            target=self._reader,
            args=(gen, out_r, proc, ready, gone),
            name="pam-loop-rx",
            daemon=True,
        ).start()
        threading.Thread(
            target=self._sender, args=(cmd_w, outq), name="pam-loop-tx", daemon=True
        ).start()
        try:
            msg = await asyncio.wait_for(asyncio.wrap_future(ready), st.loop_start_timeout_s)
        except BaseException as exc:
            if not gone.is_set():
                proc.kill()
            await asyncio.to_thread(gone.wait, 10.0)
            outq.put(None)
            mem.close()
            mem.unlink()
            if isinstance(exc, TimeoutError):
                raise LoopStartError(
                    f"the loop process was not ready within {st.loop_start_timeout_s:g} s"
                ) from None
            raise
        if msg.get("type") == "failed":
            outq.put(None)
            await asyncio.to_thread(gone.wait, 10.0)
            mem.close()
            mem.unlink()
            raise LoopStartError(f"the loop process could not start: {msg.get('error')}")
        old = self._mem
        if old is not None:
            self._backlog.extend(self._read_ring())
            self._close_mem()
        self._mem = mem
        self._samples = SampleReader(mem)
        self._events = EventReader(mem)
        self.stats = ShmTimingStats(mem, float(msg.get("Ts", self.Ts)))
        self.Ts = float(msg.get("Ts", self.Ts))
        self.period_ns = round(self.Ts * 1e9)
        self._snap = None
        self._proc = proc
        self._gone = gone
        self._outq = outq
        self.pid = int(msg["pid"])
        self.exitcode = None
        self.started_at = time.time()
        self.reason = None
        self.alive = True
        self._ticking = False

    def _sender(self, conn: Connection, q: queue.SimpleQueue[dict[str, Any] | None]) -> None:
        while True:
            msg = q.get()
            if msg is None:
                with contextlib.suppress(OSError):
                    conn.close()
                return
            try:
                conn.send(msg)
            except (OSError, ValueError, EOFError):
                with contextlib.suppress(OSError):
                    conn.close()
                return  # the reader sees the end and reports it

    def _reader(
        self,
        gen: int,
        conn: Connection,
        proc: Any,
        ready: concurrent.futures.Future[dict[str, Any]],
        gone: threading.Event,
    ) -> None:
        bye: str | None = None
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # a message that cannot be read: log it, never stop reading
                log.exception("unreadable message from the loop process")
                continue
            try:
                bye = self._on_message(msg, ready) or bye
            except Exception:
                log.exception("message from the loop process failed: %.200r", msg)
        with contextlib.suppress(OSError):
            conn.close()
        proc.join(5.0)  # the only join of this process (two threads must not reap it)
        code = proc.exitcode
        if code is None:  # pragma: no cover - the pipe ended but the process lives on: end it
            proc.kill()
            proc.join(5.0)
            code = proc.exitcode
        gone.set()
        reason = _describe_exit(code, bye)
        if not ready.done():
            ready.set_exception(LoopStartError(reason))
        self._on_down(gen, reason, code)

    def _on_message(
        self, msg: dict[str, Any], ready: concurrent.futures.Future[dict[str, Any]]
    ) -> str | None:
        """One message from the loop process (reader thread); a ``bye`` returns its reason."""
        kind = msg.get("type")
        if kind in ("ready", "failed"):
            if kind == "ready":
                self._apply_status(msg)
            if not ready.done():
                ready.set_result(msg)
        elif kind == "reply":
            self._on_reply(msg)
        elif kind == "status":
            self._apply_status(msg)
        elif kind == "open_loop":
            self._on_open_loop(msg)
        elif kind == "bye":
            return str(msg.get("reason"))
        return None

    def _on_down(self, gen: int, reason: str, code: int | None) -> None:
        """The loop process is gone (reader thread)."""
        if gen != self._gen:
            return
        was_alive = self.alive
        self.alive = False
        self.reason = "server shutdown" if self._shutting_down else reason
        self.exitcode = code
        self.down_at = time.time()
        err = LoopUnavailableError(self.reason, self.down_body())
        with self._lock:
            pending = list(self._pending.values())
            self._pending.clear()
        for fut, _ in pending:
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                fut.set_exception(err)
        if was_alive and not self._shutting_down:
            log.error("%s: the control loop is down; POST /api/loop/restart to restart", reason)
            k = self.k
            ev: LoopEvent = {
                "kind": "loop",
                "action": "down",
                "alive": False,
                "reason": reason,
                "exitcode": code,
                "k": k,
                "t": k * self.Ts,
                "wall_time": self.down_at,
            }
            loop = self._loop
            if loop is not None:
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._down_on_loop, ev)

    def _down_on_loop(self, ev: LoopEvent) -> None:
        self._down_event = ev
        handles = list(self._handles.values())
        self._handles.clear()
        for fut in handles:
            if not fut.done():
                fut.set_exception(OpenLoopAbortedError(f"the loop process died: {ev['reason']}"))

    def down_body(self) -> dict[str, Any]:
        """What ``/api/status`` answers while the loop is down (with HTTP 503)."""
        reason = self.reason or "not running"
        return {
            "state": "down",
            "running": False,
            "holding": True,
            "k": self.k,
            "loop": {
                "alive": False,
                "reason": reason,
                "mode": "process",
                "process": {
                    "pid": self.pid,
                    "exitcode": self.exitcode,
                    "restarts": self.restarts,
                    "down_at": self.down_at,
                    "restart": "POST /api/loop/restart",
                },
            },
            "alarms": [
                {"id": 0, "source": "loop", "reason": reason, "k": self.k, "t": self.k * self.Ts}
            ],
        }

    async def restart(self) -> dict[str, Any]:
        """Start a new loop process after one died: it continues k and starts in the safe state.

        Raises
        ------
        CommandError
            (409) If the loop process is running.
        ServiceStoppedError
            (503) While the server shuts down.
        LoopStartError
            If the new process fails to start.
        """
        if self._restart_lock is None:
            self._restart_lock = asyncio.Lock()
        async with self._restart_lock:
            if not self._accepting:
                raise ServiceStoppedError("the server is shutting down")
            if self.alive:
                raise CommandError("the loop process is running: nothing to restart")
            reason = self.reason or "unknown"
            k0 = self.k
            run0 = int(self._extra.get("run_counter", 0))
            self._backlog.extend(self._read_ring())
            if self._down_event is not None:
                self._backlog.append(self._down_event)
                self._down_event = None
            await self.launch(k0=k0, run_id0=run0, restart_reason=reason)
            self.restarts += 1
            restarted: LoopEvent = {
                "kind": "loop",
                "action": "restart",
                "alive": True,
                "reason": reason,
                "pid": self.pid,
                "restarts": self.restarts,
                "k": k0,
                "t": k0 * self.Ts,
                "wall_time": time.time(),
            }
            self._backlog.append(restarted)
            log.warning("loop process restarted (pid %s) after: %s", self.pid, reason)
            self.start_ticking()
            return self.info()

    def info(self) -> dict[str, Any]:
        """``GET /api/loop``: where the loop runs and how it is."""
        return {
            "mode": "process",
            "alive": self.alive,
            "reason": self.reason,
            "pid": self.pid,
            "exitcode": self.exitcode,
            "restarts": self.restarts,
            "started_at": self.started_at,
            "down_at": self.down_at,
            "start_method": "spawn",
            "clock": self._extra.get("clock") or {"clock": self.settings.loop_clock},
            "restart": "POST /api/loop/restart",
        }

    # -- messages --------------------------------------------------------------------------------
    def _apply_status(self, msg: dict[str, Any]) -> None:
        seq = int(msg.get("seq", 0))
        if seq <= self._status_seq and msg.get("type") != "ready":
            return
        self._status_seq = seq
        status = msg.get("status")
        if isinstance(status, dict):
            self._status = status
        extra = msg.get("extra")
        if isinstance(extra, dict):
            self._extra = extra
            for rid, dbid in (extra.get("db_ids") or {}).items():
                # None: the database refused the run (the recorder's alarm says why); an id may
                # follow if it recovers during the run
                fut: concurrent.futures.Future[int | None] = concurrent.futures.Future()
                fut.set_result(None if dbid is None else int(dbid))
                self._db_ids[int(rid)] = fut
                if len(self._db_ids) > 1000:
                    del self._db_ids[min(self._db_ids)]

    def _on_reply(self, msg: dict[str, Any]) -> None:
        self._apply_status(msg)
        with self._lock:
            entry = self._pending.pop(int(msg.get("id", -1)), None)
        if entry is None:
            return  # timed out here meanwhile
        fut, transform = entry
        try:
            if "error" in msg:
                fut.set_exception(decode_error(msg["error"]))
            else:
                fut.set_result(transform(msg))
        except concurrent.futures.InvalidStateError:  # cancelled meanwhile
            pass

    def _on_open_loop(self, msg: dict[str, Any]) -> None:
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._settle_handle, msg)

    def _settle_handle(self, msg: dict[str, Any]) -> None:
        hid = int(msg["hid"])
        fut = self._handles.pop(hid, None)
        if fut is None:
            self._early[hid] = msg  # before its reply (not expected; kept to be safe)
            return
        if fut.done():
            return
        if "error" in msg:
            err = decode_error(msg["error"])
            if not isinstance(err, OpenLoopAbortedError):
                err = OpenLoopAbortedError(str(err))
            fut.set_exception(err)
        elif "outcome" in msg:
            fut.set_result(decode(msg["outcome"]))
        else:
            fut.set_result(int(msg["k_end"]))

    def _send(
        self,
        msg: dict[str, Any],
        *,
        urgent: bool = False,
        transform: Callable[[dict[str, Any]], Any] = lambda m: m,
    ) -> concurrent.futures.Future[Any]:
        """Queue ``msg`` for the loop process; the future gets ``transform(reply)``."""
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        if not self.alive or self._outq is None:
            fut.set_exception(LoopUnavailableError(self.reason or "not running", self.down_body()))
            return fut
        with self._lock:
            if not urgent and len(self._pending) >= MAX_IN_FLIGHT:
                raise LoopBusyError(
                    f"the loop's command channel is full ({MAX_IN_FLIGHT} commands wait for an "
                    "answer); try again"
                )
            self._next_id += 1
            msg = {**msg, "id": self._next_id}
            self._pending[self._next_id] = (fut, transform)
        self._outq.put(msg)
        return fut

    def _forget(self, fut: concurrent.futures.Future[Any]) -> None:
        with self._lock:
            for mid, (f, _) in list(self._pending.items()):
                if f is fut:
                    del self._pending[mid]

    async def _command(self, msg: dict[str, Any], *, urgent: bool = False) -> Applied:
        if not self._accepting:
            raise ServiceStoppedError("the control loop is shutting down")
        fut = self._send(msg, urgent=urgent)
        timeout = self.settings.loop_command_timeout_s
        try:
            reply = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(fut)), timeout)
        except TimeoutError:
            self._forget(fut)
            raise ServiceStoppedError(
                f"the loop did not acknowledge the command within {timeout:g} s"
            ) from None
        k = int(reply["k"])
        if "handle" in reply:
            return Applied(k, self._new_handle(reply["handle"]))
        return Applied(k, decode(reply.get("value")))

    def _new_handle(self, h: dict[str, Any]) -> OpenLoopHandle | StageHandle:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        hid = int(h["hid"])
        self._handles[hid] = fut
        early = self._early.pop(hid, None)
        if early is not None:
            self._settle_handle(early)
        if h.get("stage"):
            return StageHandle(int(h["k_start"]), int(h["n"]), fut)
        return OpenLoopHandle(int(h["k_start"]), int(h["n"]), fut)

    def _store_request(self, req: StoreRequest[Any]) -> concurrent.futures.Future[Any]:
        return self._send(
            {"op": "store", "req": encode_command(req)},
            transform=lambda m: decode(m.get("value")),
        )

    # -- the loop port ---------------------------------------------------------------------------
    async def send(self, cmd: Command[R]) -> Applied[R]:
        """Send ``cmd`` to the loop process, which executes it at a tick boundary like the loop
        in this process does (:meth:`LoopService.execute`); its tick and reply, or its error
        as the same type.

        An e-stop first increments the shared counter (applied at the loop's next boundary,
        ahead of every queued command), then the acknowledged command brings back its k.
        """
        by = ACTOR.get()
        if isinstance(cmd, EStop):
            n = self._request_estop()
            self.estop_requests += 1
            msg = {"op": "cmd", "cmd": encode_command(EStop(request=n))}
            if by:
                msg["by"] = dict(by)
            return cast(Applied[R], await self._command(msg, urgent=True))
        msg = {"op": "cmd", "cmd": encode_command(cmd)}
        if by:
            msg["by"] = dict(by)
        return cast(Applied[R], await self._command(msg))

    def _request_estop(self) -> int:
        """Increment the shared e-stop counter (any thread); the request's number."""
        with self._mem_lock:
            mem = self._mem
            if not self.alive or mem is None:
                raise LoopUnavailableError(self.reason or "not running", self.down_body())
            hdr = mem.header
            hdr[H_ESTOP_REQ_K] = int(hdr[H_K_DONE])
            n = int(hdr[H_ESTOP_REQ]) + 1
            hdr[H_ESTOP_REQ] = n
            return n

    def estop_direct(self, timeout_s: float = 0.5) -> dict[str, Any]:
        """E-stop from a thread that is not the event loop (the e-stop listener).

        Increments the shared counter and waits, polling the block every 0.5 ms, until the loop
        has applied it at a tick boundary: no command pipe, no event loop involved.

        Parameters
        ----------
        timeout_s : float
            How long to wait for the loop to apply it (s).

        Returns
        -------
        dict
            The ``POST /api/estop`` reply: ``k`` (the first tick in the safe state), ``state``
            (``"safe"``), ``changed``, ``run_id`` (None: an e-stop ends the run).

        Raises
        ------
        LoopUnavailableError
            The loop process is not running.
        TimeoutError
            It did not apply the request within ``timeout_s`` (stopped, wedged).
        """
        n = self._request_estop()
        with self._mem_lock:
            self.estop_direct_requests += 1
        deadline = time.monotonic() + timeout_s
        while True:
            with self._mem_lock:
                mem = self._mem
                if not self.alive or mem is None:
                    raise LoopUnavailableError(self.reason or "not running", self.down_body())
                hdr = mem.header
                if int(hdr[H_ESTOP_DONE]) >= n:
                    k = int(hdr[H_ESTOP_DONE_K])
                    return {"k": k, "state": "safe", "changed": True, "run_id": None}
                beat = int(hdr[H_BEAT_NS])
            now = time.monotonic()
            if now > deadline:
                raise TimeoutError(f"the loop did not apply the e-stop within {timeout_s:g} s")
            # Asleep until just after the next boundary (the last one + a period): every wake-up
            # has to win the interpreter lock back, so as few as possible.
            wait_ns = beat + self.period_ns + 200_000 - time.monotonic_ns()
            time.sleep(min(max(wait_ns, 200_000), 2 * self.period_ns) / 1e9)

    def step(self, n: int = 1) -> int:
        """Run ``n`` ticks now (manual timing, tests; from a thread other than the event loop)."""
        fut = self._send({"op": "step", "n": int(n)}, transform=lambda m: int(m["k"]))
        return int(fut.result(60.0))

    def sync(self, timeout_s: float = 10.0) -> None:
        """Wait until the loop process has pumped what it has (tests; not the event loop)."""
        self._send({"op": "status"}).result(timeout_s)

    def start_ticking(self) -> None:
        """Tell the loop process to start keeping time."""
        self._ticking = True
        if self._outq is not None and self.alive:
            self._outq.put({"op": "start_ticking"})

    async def shutdown(self) -> None:
        """Stop the loop process in order (the run ends with ``shutdown``, the recorder closes)."""
        self._accepting = False
        self._disarm_heartbeat()
        proc = self._proc
        if self.alive and proc is not None:
            self._shutting_down = True
            fut = self._send({"op": "shutdown"}, urgent=True)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.wrap_future(fut), 30.0)
        gone = self._gone
        stopped = gone is None or await asyncio.to_thread(gone.wait, 10.0)
        if proc is not None and gone is not None and not stopped:  # pragma: no cover - wedged
            log.error("the loop process did not stop; killing it")
            proc.kill()
            await asyncio.to_thread(gone.wait, 5.0)
        self._shutting_down = True
        self.alive = False
        if self.reason is None:
            self.reason = "server shutdown"
        if self._outq is not None:
            self._outq.put(None)
        self._ticking = False
        # What the loop wrote last (the run's shutdown event) goes to the hub's final pump.
        self._backlog.extend(self._read_ring())
        self._close_mem()

    def _disarm_heartbeat(self) -> None:
        """The loop stops watching the web side's heartbeat (an orderly stop may take a while)."""
        mem = self._mem
        if mem is not None:
            mem.header[H_WEB_BEAT_NS] = 0

    def _close_mem(self) -> None:
        with self._mem_lock:
            self._close_mem_locked()

    def _close_mem_locked(self) -> None:
        mem = self._mem
        if mem is None:
            return
        st = self.stats
        frozen = TimingStats(self.Ts, 1)
        if isinstance(st, ShmTimingStats):
            frozen.ticks, frozen.overruns = st.ticks, st.overruns
            frozen.ticks_skipped = st.ticks_skipped
            frozen.lateness_sum_ns, frozen.compute_sum_ns = st.lateness_sum_ns, st.compute_sum_ns
            frozen.lateness_max_total_ns = st.lateness_max_total_ns
        del st  # its views of the block must go before the block can close
        self.stats = frozen
        self._last_k = int(mem.header[H_K_DONE])
        self._samples = None
        self._events = None
        self._mem = None
        mem.close()
        mem.unlink()

    # -- what the loop reports -----------------------------------------------------------------
    @property
    def k(self) -> int:
        """Index of the next tick to run."""
        mem = self._mem
        if mem is not None:
            return int(mem.header[H_K_DONE])
        return int(getattr(self, "_last_k", self._status.get("k", 0)))

    @property
    def ticking(self) -> bool:
        """True once the loop process keeps time."""
        return self._ticking and self.alive

    def status(self) -> LoopStatus:
        """The loop's last reported state with the k of now (``down`` while it is not running).

        Rebuilt only when the loop pushed a new status; never raises for a loop that is down
        (its last settings stay readable).
        """
        alive = self.alive
        hit = self._status_cache
        stale = self._estop_newer()
        if hit is None or hit[0] != self._status_seq or hit[1] != alive or stale:
            hit = (
                self._status_seq,
                alive,
                LoopStatus.from_body(self._pushed_status(stale), self.Ts, alive=alive),
            )
            self._status_cache = None if stale else hit
        return dataclasses.replace(hit[2], k=self.k)

    def _estop_newer(self) -> bool:
        """True while the last status pushed predates an e-stop the shared block says applied.

        The e-stop port's reply comes from the block as soon as the loop has applied it; the
        status snapshot that shows it follows through the pipe a few ms later. Until it does,
        ``/api/status`` must not say "running" after the reply said "safe".
        """
        mem = self._mem
        if mem is None or not self.alive:
            return False
        shown = self._extra.get("estop_applied")
        return isinstance(shown, int) and int(mem.header[H_ESTOP_DONE]) > shown

    def _pushed_status(self, stale: bool) -> dict[str, Any]:
        """The last pushed status; with an e-stop applied since, in the safe state it caused."""
        if not stale:
            return self._status
        st = dict(self._status)
        st.update(
            state="safe", running=False, safe_state=True, holding=True, run_id=None, open_loop=False
        )
        return st

    def add_listener(self, listener: Listener) -> None:
        """Register a sample/event listener (called by the hub in tick order)."""
        self.listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        """Unregister a listener."""
        if listener in self.listeners:
            self.listeners.remove(listener)

    def estop_figures(self) -> dict[str, Any]:
        """The e-stop path: requests made here, the last one applied, and the ticks involved."""
        mem = self._mem
        if mem is None:
            return {"requests": self.estop_requests, "direct": self.estop_direct_requests}
        h = mem.header
        return {
            "requests": self.estop_requests,
            "direct": self.estop_direct_requests,
            "requested": int(h[H_ESTOP_REQ]),
            "applied": int(h[H_ESTOP_DONE]),
            "request_k": int(h[H_ESTOP_REQ_K]),
            "applied_k": int(h[H_ESTOP_DONE_K]),
        }

    def status_body(self) -> dict[str, Any]:
        """The ``/api/status`` body except the hub's fields.

        Raises
        ------
        LoopUnavailableError
            While the loop process is not running (503 with the reason).
        """
        if not self.alive:
            raise LoopUnavailableError(self.reason or "not running", self.down_body())
        st = dict(self._pushed_status(self._estop_newer()))
        k = self.k
        st["k"] = k
        st["t"] = (k - int(st.get("t_origin_k") or 0)) * self.Ts
        loop = dict(st.get("loop") or {})
        loop.update(self.timing_snapshot().to_dict())
        mem = self._mem
        beat_age = None
        if mem is not None and int(mem.header[H_BEAT_NS]):
            beat_age = (time.monotonic_ns() - int(mem.header[H_BEAT_NS])) / 1e6
        loop.update(
            {
                "alive": True,
                "reason": None,
                "mode": "process",
                "process": {
                    "pid": self.pid if mem is None else int(mem.header[H_PID]),
                    "restarts": self.restarts,
                    "started_at": self.started_at,
                    "last_boundary_age_ms": beat_age,
                    "samples_lost": self.samples_lost,
                    "events_lost": self.events_lost,
                    "commands_waiting": len(self._pending),
                    "clock": self._extra.get("clock"),
                    "estop": self.estop_figures(),
                },
            }
        )
        st["loop"] = loop
        rec = self._extra.get("recorder")
        if isinstance(rec, dict):
            # the run recorder's figures (its losses too: visible even if the file takes none)
            st["recorder"] = rec
        st["uptime_s"] = time.time() - self._started_wall
        return st

    # -- samples and events --------------------------------------------------------------------
    def _read_ring(self) -> list[Sample | AnyEvent]:
        sr, er = self._samples, self._events
        if sr is None or er is None:
            return []
        avail = sr.available()  # first: every event stamped up to here is already written
        events = er.read(avail)
        first, rows = sr.read(avail)
        self.samples_lost = sr.lost
        self.events_lost = er.lost
        out: list[Sample | AnyEvent] = []
        i = 0
        n = len(rows)
        for stamp, ev in events:
            while i < n and first + i < stamp:
                r = rows[i]
                out.append(Sample(int(r[0]), *r[1:]))
                i += 1
            out.append(ev)
        while i < n:
            r = rows[i]
            out.append(Sample(int(r[0]), *r[1:]))
            i += 1
        return out

    def drain(self) -> list[Sample | AnyEvent]:
        """Everything new, in tick order (the hub calls this at its frame rate)."""
        out = self._backlog
        self._backlog = []
        mem = self._mem
        if mem is not None and self._ticking and not self._shutting_down:
            # the heartbeat: this event loop is alive (the loop goes safe when it falls silent)
            mem.header[H_WEB_BEAT_NS] = time.monotonic_ns()
        out.extend(self._read_ring())
        if self._down_event is not None:
            out.append(self._down_event)
            self._down_event = None
        return out

    # -- run storage -------------------------------------------------------------------------------
    def runs_context(self) -> Any:
        """The :class:`server.runs.context.RunsContext` for this app: the loop process records."""
        from pam_control.runs import data as rundata
        from server.runs.context import RunsContext

        db = self.settings.db
        path = rundata.resolve_db_path(None if db is None else str(db))
        self.db_path = path
        ctx = RunsContext(path, service=self)
        if self.settings.record:
            ctx.store = RemoteRunWriter(self, path)
            ctx.recorder = RemoteRunIds(self)
        return ctx
