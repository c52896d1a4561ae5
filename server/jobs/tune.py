"""The auto-tuning job behind ``/api/tune``: one tuner process at a time, its progress and result.

:class:`TuneJobs` (``app.state.tune``) starts :mod:`server.jobs.tune_worker` as a child process
(``python -m server.jobs.tune_worker --nice N``), hands it the tune's arguments on stdin, and a
reader
thread folds the JSON lines it prints into the job's state: ``running`` with its progress, then
``done`` with the result, ``failed`` with the reason, or ``cancelled``. Nothing of the tune runs
in the web process: the event loop only reads a snapshot under a lock.

Why a process and not a thread (docs/tuning.md): the tuner is pure Python and numpy for minutes;
a thread of the web process would take that process's interpreter lock for most of the time, and
the event loop, the e-stop port's listener and the web side's heartbeat to the loop process
would wait behind it. Its own process, at a lower priority, leaves the web process (and the loop
process, which has its own priority and clock) as they were.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import IO, Any, Literal

from server.jsonenc import clean

__all__ = ["TUNE_NICE", "TuneBusyError", "TuneJob", "TuneJobs"]

#: Niceness increment of the tuner's process: below the web process (and far below the loop).
TUNE_NICE = 10

#: Finished jobs kept for ``GET /api/tune/{id}``, newest last.
KEEP_JOBS = 8

State = Literal["running", "done", "failed", "cancelled"]


class TuneBusyError(RuntimeError):
    """A tune is already running (the route answers 409)."""


@dataclass
class TuneJob:
    """One tune: its request, its process, what it has reported.

    Attributes
    ----------
    id : int
        The job's number (1, 2, ... for the server's life).
    request : dict
        The validated body of ``POST /api/tune``.
    state : {"running", "done", "failed", "cancelled"}
    phase : str
        ``starting`` (the process imports), ``tuning``, ``table3`` (the optional summary), or
        the final state.
    evaluations : int
        Candidates scored so far (the start included).
    budget : int
        The most there will be.
    iteration : int
        The optimiser's completed iterations.
    best_cost, last_cost, start_cost : float or None
        The lowest cost so far, the newest evaluation's, the start's (the first evaluation).
    best_params : dict or None
        The tuned fields of the best candidate so far.
    result : dict or None
        When done: :meth:`pam_control.tune.TuneResult.to_dict` (the CLI's ``--json``).
    error : str or None
        Why it failed.
    started_at, ended_at : float or None
        Wall-clock times (s since the epoch).
    """

    id: int
    request: dict[str, Any]
    state: State = "running"
    phase: str = "starting"
    evaluations: int = 0
    budget: int = 0
    iteration: int = 0
    best_cost: float | None = None
    last_cost: float | None = None
    start_cost: float | None = None
    best_params: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    started_at: float | None = None
    ended_at: float | None = None
    proc: subprocess.Popen[str] | None = field(default=None, repr=False)
    cancel_requested: bool = field(default=False, repr=False)
    ended: threading.Event = field(default_factory=threading.Event, repr=False)

    def view(self) -> dict[str, Any]:
        """The reply body: ``id, state, phase, request, progress, error, result``, the tuner
        process's ``pid`` and the times.

        ``progress``: ``evaluations``, ``budget``, ``fraction`` (evaluations / budget; 1 once
        done, also when the search converged early), ``iteration``, ``best_cost``, ``last_cost``,
        ``start_cost``, ``best_params``. Once done, the result's ``controller``, ``cost`` and
        ``start_cost`` are also at the top level.
        """
        end = self.ended_at if self.ended_at is not None else time.time()
        fraction = 1.0 if self.state == "done" else self.evaluations / max(self.budget, 1)
        body: dict[str, Any] = {
            "id": self.id,
            "state": self.state,
            "phase": self.phase,
            "request": self.request,
            "progress": {
                "evaluations": self.evaluations,
                "budget": self.budget,
                "fraction": fraction,
                "iteration": self.iteration,
                "best_cost": self.best_cost,
                "last_cost": self.last_cost,
                "start_cost": self.start_cost,
                "best_params": self.best_params,
            },
            "pid": None if self.proc is None else self.proc.pid,
            "started_at": self.started_at,
            "ended_at": self.ended_at,
            "elapsed_s": None if self.started_at is None else end - self.started_at,
            "error": self.error,
            "result": self.result,
        }
        if self.result is not None:
            for k in ("controller", "cost", "start_cost"):
                body[k] = self.result[k]
        return body

    def apply_message(self, msg: dict[str, Any]) -> None:
        """Fold one line of the tuner's output into the state (the reader thread's work)."""
        kind = msg.get("type")
        if kind == "progress":
            self.phase = "tuning"
            self.evaluations = int(msg["n"])
            self.budget = int(msg.get("budget", self.budget))
            self.iteration = int(msg.get("iteration", self.iteration))
            self.last_cost = float(msg["cost"])
            if self.start_cost is None:
                self.start_cost = self.last_cost
            if self.best_cost is None or self.last_cost < self.best_cost:
                self.best_params = dict(msg.get("params", {}))
            self.best_cost = float(msg.get("best_cost", self.last_cost))
        elif kind == "phase":
            self.phase = str(msg.get("phase", self.phase))
        elif kind == "done":
            self.result = clean(msg["result"])
            self._end("done")
        elif kind == "failed":
            self.error = str(msg.get("error", "the tuner failed"))
            self._end("failed")

    def _end(self, state: State) -> None:
        if self.state == "running":
            self.state = state
            self.phase = state
            self.ended_at = time.time()


class TuneJobs:
    """The server's tunes: at most one running, the last few kept (``app.state.tune``).

    Parameters
    ----------
    nice : int
        Niceness increment of each tuner process (:data:`TUNE_NICE`).
    """

    def __init__(self, nice: int = TUNE_NICE) -> None:
        self.nice = nice
        self.lock = threading.Lock()
        self.jobs: OrderedDict[int, TuneJob] = OrderedDict()
        self._next_id = 1
        self._closed = False

    @property
    def current(self) -> TuneJob | None:
        """The running job, else the newest one, else None."""
        with self.lock:
            return next(reversed(self.jobs.values()), None)

    def get(self, job_id: int) -> TuneJob | None:
        """Job ``job_id`` if it is still kept."""
        with self.lock:
            return self.jobs.get(job_id)

    def view(self, job: TuneJob) -> dict[str, Any]:
        """``job.view()`` taken under the lock (the reader thread writes the job)."""
        with self.lock:
            return job.view()

    def start(self, request: dict[str, Any]) -> TuneJob:
        """Start a tuner process for ``request`` (a validated body); returns the running job.

        Raises
        ------
        TuneBusyError
            While another tune runs.
        """
        with self.lock:
            if self._closed:
                raise TuneBusyError("the server is shutting down")
            running = [j for j in self.jobs.values() if j.state == "running"]
            if running:
                j = running[0]
                raise TuneBusyError(
                    f"tune {j.id} is running ({j.evaluations}/{j.budget} evaluations): "
                    f"wait for it or cancel it (DELETE /api/tune/{j.id})"
                )
            job = TuneJob(
                id=self._next_id,
                request=dict(request),
                budget=int(request["budget"]),
                started_at=time.time(),
            )
            self._next_id += 1
            self.jobs[job.id] = job
            while len(self.jobs) > KEEP_JOBS:
                self.jobs.popitem(last=False)
            # Started under the lock: a second POST cannot slip in before the process exists.
            err: IO[str] = tempfile.TemporaryFile("w+")  # noqa: SIM115 - the reader closes it
            env = dict(os.environ)
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                env[var] = "1"  # one core for the tuner: the other one stays the loop's
            try:
                job.proc = subprocess.Popen(
                    [sys.executable, "-m", "server.jobs.tune_worker", "--nice", str(self.nice)],
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    stderr=err,
                    text=True,
                    env=env,
                )
                assert job.proc.stdin is not None
                job.proc.stdin.write(json.dumps(request) + "\n")
                job.proc.stdin.flush()
            except OSError as exc:
                err.close()
                job.error = f"cannot start the tuner: {exc}"
                job._end("failed")
                job.ended.set()
                return job
        threading.Thread(
            target=self._read, args=(job, err), name=f"pam-tune-{job.id}", daemon=True
        ).start()
        return job

    def _read(self, job: TuneJob, err: IO[str]) -> None:
        proc = job.proc
        assert proc is not None and proc.stdout is not None
        try:
            for line in proc.stdout:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                if isinstance(msg, dict):
                    with self.lock:
                        job.apply_message(msg)
            code = proc.wait()
            with self.lock:
                if job.cancel_requested and job.state == "running":
                    job.error = "cancelled"
                    job._end("cancelled")
                elif job.state == "running":
                    err.seek(0)
                    tail = err.read()[-2000:].strip()
                    job.error = f"the tuner exited with status {code}" + (
                        f": {tail}" if tail else ""
                    )
                    job._end("failed")
        finally:
            err.close()
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
            job.ended.set()

    def cancel(self, job: TuneJob, timeout_s: float = 10.0) -> bool:
        """Stop ``job``'s process (SIGTERM, then SIGKILL) and wait for its end; False if done.

        Blocking (up to ``timeout_s`` per signal): call it from a thread.
        """
        with self.lock:
            if job.state != "running":
                return False
            job.cancel_requested = True
            proc = job.proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
        job.ended.wait(timeout_s)
        return True

    def close(self) -> None:
        """Cancel a running tune and refuse new ones (the app's shutdown)."""
        with self.lock:
            self._closed = True
            running = [j for j in self.jobs.values() if j.state == "running"]
        for j in running:
            self.cancel(j, timeout_s=5.0)
