"""The commissioning job behind ``/api/commission``: the sequence run through the live loop's tick.

The sequence is :func:`pam_control.commissioning.sequence.commissioning_steps`, the very
generator the offline ``pam-control commission`` runs: it asks for one stage at a time (a
:class:`~pam_control.commissioning.stages.StageSpec`, plain data), and this job hands each to the
loop as a :class:`~server.port.commands.RunStage` command. The loop -- in this process or its
own -- builds the same driver from the same data and runs it in place of the controller through
the same guarded tick, recorded as a run of its own (``commission:<stage>``); its handle
resolves to the driver's record. The job collects the stage's samples (a listener, as the
identification job does), sends the record back into the generator -- in a worker thread
(``asyncio.to_thread``): the estimation and design between stages are up to a second of numpy,
and the web process's event loop stays free -- and so on to the end. The result is the CLI's
``--json``; on success the rig profile and its user preset are saved as the CLI saves them.

E-STOP (seen as the loop's ``run``/``estop`` event) aborts the stage in the loop at once (the
loop's safe state) and ends the job ``failed``, the stage's message saying e-stop. Cancel stops
the stage in progress at the next tick boundary (:class:`~server.port.commands.CancelStage`: the
loop holds the window's bias) and ends it ``cancelled``. The job never stays ``running``: every
failure ends in ``failed`` with the reason.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import math
import multiprocessing
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, Literal, cast

from pam_control.commissioning.robust import robust_design
from pam_control.commissioning.sequence import STAGES, CommissionSettings, commissioning_steps
from pam_control.commissioning.stages import StageRecord, StageSpec
from pam_control.loop import Sample
from server.jobs.base import db_run_id
from server.jsonenc import clean
from server.port.commands import CancelStage, Emit, RunStage, StageHandle
from server.port.events import AnyEvent
from server.port.port import LoopPort
from server.runs.context import RunsContext

__all__ = [
    "KEEP_JOBS",
    "TRACE_POINTS",
    "CommissionJob",
    "CommissionJobs",
    "decimate",
    "run_commission",
    "stage_of",
]

#: Finished jobs kept for ``GET /api/commission/{id}``, newest last.
KEEP_JOBS = 8
#: Points of a stage's trace in the job's view, at most.
TRACE_POINTS = 400

State = Literal["running", "done", "failed", "cancelled"]

#: The result's stage a driver belongs to (the verification runs three drivers, and
#: ``verification_smoothed_N`` when the designed command is busier than the preset's; the
#: identification a second, ``identification_smaller``, when the window stopped the first).
_STAGE_OF = {
    "verification_small": "verification",
    "preset_hardware": "verification",
    "identification_smaller": "identification",
}


def stage_of(driver_name: str) -> str:
    """The result's stage (:data:`~pam_control.commissioning.sequence.STAGES`) of a driver."""
    if driver_name.startswith("verification_smoothed_"):
        return "verification"
    return _STAGE_OF.get(driver_name, driver_name)


def decimate(
    samples: list[Sample], Ts: float, k0: int, n_max: int = TRACE_POINTS
) -> dict[str, Any]:
    """``{"t", "theta", "u"}`` of ``samples`` (s from tick ``k0``, deg, V), at most ``n_max``
    points (every ``ceil(n / n_max)``-th sample, the first included)."""
    n = len(samples)
    step = max(1, math.ceil(n / n_max))
    picked = samples[::step]
    return {
        "t": [(s.k - k0) * Ts for s in picked],
        "theta": [s.theta for s in picked],
        "u": [s.u for s in picked],
    }


class _Collector:
    """The job's listener: the samples since a stage began, and whether an e-stop happened."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.last_k = -1
        self.estop = False
        self.collecting = False

    def on_samples(self, samples: list[Sample]) -> None:
        """Keep them while a stage runs (the hub's pump calls this every frame)."""
        if self.collecting:
            self.samples.extend(samples)
        self.last_k = samples[-1].k

    def on_event(self, event: AnyEvent) -> None:
        """Note an e-stop (the run's end by e-stop, or the e-stop's alarm)."""
        ev: dict[str, Any] = dict(event)
        if (ev.get("kind") == "run" and ev.get("action") == "estop") or (
            ev.get("kind") == "alarm" and ev.get("source") == "estop"
        ):
            self.estop = True


@dataclass
class CommissionJob:
    """One commissioning job: its request, the stages finished so far, its result.

    Attributes
    ----------
    id : str
        The job's id (``"1"``, ``"2"``, ... for the server's life).
    request : dict
        The validated body of ``POST /api/commission``.
    state : {"running", "done", "failed", "cancelled"}
    stages : list of dict
        The result's stage entries so far (``name, ok, figures, message, run_id``), each with
        its ``trace`` (``t`` s from the stage's first tick, ``theta`` deg, ``u`` V).
    window : dict or None
        The window, once the link stage has found the rest.
    result : dict or None
        Once ended: the result JSON (``pam-control commission --json``'s).
    error : str or None
        Why it failed or was cancelled.
    started_at, ended_at : float or None
        Wall-clock times (s since the epoch).
    """

    id: str
    request: dict[str, Any]
    state: State = "running"
    stages: list[dict[str, Any]] = field(default_factory=list)
    window: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    started_at: float = field(default_factory=time.time)
    ended_at: float | None = None
    cancel_requested: bool = field(default=False, repr=False)
    #: Stages handed to the loop so far (the first may start from the safe state).
    stages_sent: int = field(default=0, repr=False)
    task: asyncio.Task[None] | None = field(default=None, repr=False)
    #: the loop's run counter and database id of each driver run, by driver name
    runs: dict[str, dict[str, int | None]] = field(default_factory=dict, repr=False)
    traces: dict[str, dict[str, Any]] = field(default_factory=dict, repr=False)

    @property
    def stage(self) -> str | None:
        """The stage in progress (the next one not finished), or None once ended."""
        if self.state != "running":
            return None
        n = len(self.stages)
        return STAGES[n] if n < len(STAGES) else None

    def stage_view(self, entry: dict[str, Any]) -> dict[str, Any]:
        """A stage entry with its run id and trace (the verification's: the operator's
        reference run, else the small-amplitude one)."""
        name = entry["name"]
        drivers = {
            "verification": ["verification", "verification_small"],
            "identification": ["identification_smaller", "identification"],
        }.get(name, [name])
        out = dict(entry)
        out["run_id"] = None
        out["trace"] = {"t": [], "theta": [], "u": []}
        for d in drivers:
            if d in self.traces:
                out["trace"] = self.traces[d]
                out["run_id"] = self.runs.get(d, {}).get("run_id")
                break
        if name == "verification":
            out["run_ids"] = {
                d: r.get("run_id") for d, r in self.runs.items() if stage_of(d) == name
            }
        return out

    def view(self) -> dict[str, Any]:
        """The reply body (docs/server.md, "Commissioning as a job")."""
        body = {
            "id": self.id,
            "state": self.state,
            "stage": self.stage,
            "stages_planned": list(STAGES),
            "progress": min(1.0, len(self.stages) / len(STAGES)),
            "stages": [self.stage_view(e) for e in list(self.stages)],
            "window": self.window,
            "result": self.result,
            "error": self.error,
            "started_at": self.started_at,
            "ended_at": self.ended_at,
            "request": self.request,
        }
        out: dict[str, Any] = clean(body)
        return out


class CommissionJobs:
    """The app's commissioning jobs (``app.state.commission``): one at a time, a few kept."""

    def __init__(self) -> None:
        self._jobs: OrderedDict[str, CommissionJob] = OrderedDict()
        self._next = 0

    def current(self) -> CommissionJob | None:
        """The newest job, or None before any."""
        return next(reversed(self._jobs.values()), None)

    def running(self) -> CommissionJob | None:
        """The running job, or None."""
        job = self.current()
        return job if job is not None and job.state == "running" else None

    def get(self, job_id: str) -> CommissionJob | None:
        """Job ``job_id``, or None (unknown, or dropped from the kept ones)."""
        return self._jobs.get(job_id)

    async def close(self) -> None:
        """End a running job (the server shuts down): its task cancelled, the job ``failed``."""
        job = self.running()
        if job is None or job.task is None:
            return
        job.task.cancel()
        with contextlib.suppress(BaseException):
            await job.task
        if job.state == "running":
            job.state, job.error, job.ended_at = "failed", "server shutdown", time.time()

    def new(self, request: dict[str, Any]) -> CommissionJob:
        """A new running job (the caller checked none runs)."""
        self._next += 1
        job = CommissionJob(str(self._next), request)
        self._jobs[job.id] = job
        while len(self._jobs) > KEEP_JOBS:
            self._jobs.popitem(last=False)
        return job


Steps = Generator[StageSpec, StageRecord, dict[str, Any]]


def _advance(steps: Steps, rec: StageRecord | None) -> tuple[StageSpec | None, dict[str, Any]]:
    """One step of the generator (a worker thread): the next stage, or None and the result."""
    try:
        spec = next(steps) if rec is None else steps.send(rec)
    except StopIteration as stop:
        return None, stop.value
    return spec, {}


def tune_in_a_process(*args: Any) -> tuple[Any, dict[str, Any]]:
    """The design stage's robust tuner (:func:`~pam_control.commissioning.robust.robust_design`)
    in a worker process of its own, at nice 10, as the tune job's worker runs.

    Seconds of pure-Python simulation in the web process would hold its interpreter lock
    against the stream, the requests and the e-stop listener; the sequence's thread only waits
    here. Same arguments, same result (the tuner is a pure function of them).
    """
    return cast(tuple[Any, dict[str, Any]], in_a_process(robust_design, *args))


def in_a_process(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a worker process of its own at nice 10: the sequence's batch numerics
    between stages (the tuner, the delay and lag fit, the design's command-health predictions;
    :data:`~pam_control.commissioning.sequence.Offload`), off the web process's interpreter
    lock. ``fn`` and its arguments must pickle (module-level functions, plain data)."""
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx, initializer=_nice) as pool:
        return pool.submit(fn, *args).result()


def _nice() -> None:
    # A real-time parent (the command line's pacing thread) would hand its SCHED_FIFO down:
    # the tuner is batch work, below everything that keeps time.
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(10)


async def run_commission(
    ctx: RunsContext,
    port: LoopPort,
    job: CommissionJob,
    settings: CommissionSettings,
    bias_v: float,
    save: Callable[[dict[str, Any]], str | None] | None,
    invert_theta: bool,
) -> None:
    """Run the job to its end (a task); never leaves it ``running``.

    Parameters
    ----------
    ctx : RunsContext
        The app's run context (its recorder gives each stage run's database id).
    port : LoopPort
        The loop.
    job : CommissionJob
        The running job; filled as the stages finish.
    settings : CommissionSettings
        The operator's choices (window, command limit, reference, profile name).
    bias_v : float
        The command the loop holds at rest now, that holds the joint still (V).
    save : callable or None
        ``save(result) -> where`` saves the rig profile and its user preset (a worker thread;
        None: not saved).
    invert_theta : bool
        The server's sign setting in force (what the profile records).
    """
    Ts = port.Ts
    collector = _Collector()
    port.add_listener(collector)
    live: dict[str, Any] = {}
    steps = commissioning_steps(
        Ts,
        settings,
        bias_v,
        compare_preset=True,
        into=live,
        tuner=tune_in_a_process,
        offload=in_a_process,
    )
    reported = 0

    async def report_stages() -> None:
        nonlocal reported
        stages = live.get("stages") or []
        job.window = live.get("window")
        while reported < len(stages):
            e = stages[reported]
            job.stages.append(e)
            reported += 1
            await port.send(
                Emit(
                    "commission",
                    {"action": "stage", "id": job.id, "stage": e["name"], "ok": e["ok"]},
                )
            )

    try:
        await port.send(Emit("commission", {"action": "start", "id": job.id, "stage": None}))
        spec, result = await asyncio.to_thread(_advance, steps, None)
        while spec is not None:
            rec = await _run_stage(ctx, port, job, collector, spec)
            spec, result = await asyncio.to_thread(_advance, steps, rec)
            await report_stages()
        await report_stages()
        job.window = result.get("window")
        for st in result["stages"]:
            st["run_id"] = job.stage_view(st)["run_id"]
        result.pop("traces", None)
        result["sign_setting"] = {"invert_theta": bool(invert_theta)}
        if result.get("profile_data") is not None:
            result["profile_data"]["invert_theta"] = bool(invert_theta)
        result["saved"] = None
        state: State = "done"
        error: str | None = None
        if collector.estop:
            state, error = "failed", "e-stop"
        elif job.cancel_requested:
            state, error = "cancelled", "cancelled by the operator"
        elif result["ok"]:
            if save is not None:
                try:
                    result["saved"] = await asyncio.to_thread(save, result)
                except (ValueError, OSError) as exc:  # a profile or presets file refused
                    state = "failed"
                    error = f"the rig is ready but its profile was not saved: {exc}"
        else:  # the sequence's verdict: not ready, the failing stage says why
            last = result["stages"][-1] if result["stages"] else {"message": ""}
            error = f"stopped at stage {result.get('failed_stage')}: {last['message']}"
        # result first, then the state: a poll never sees an ended job without its result
        job.result = clean(result)
        job.error = error
        job.state = state
    except Exception as exc:  # report, never leave the job "running"
        job.state = "failed"
        job.error = f"{type(exc).__name__}: {exc}"
        with contextlib.suppress(Exception):
            await port.send(CancelStage("commissioning failed"))
    finally:
        port.remove_listener(collector)
        steps.close()
        job.ended_at = time.time()
        with contextlib.suppress(Exception):
            await port.send(
                Emit(
                    "commission",
                    {
                        "action": "end",
                        "id": job.id,
                        "state": job.state,
                        "stage": job.result.get("failed_stage") if job.result else None,
                        "ok": bool(job.result and job.result.get("ok")),
                    },
                )
            )


async def _run_stage(
    ctx: RunsContext,
    port: LoopPort,
    job: CommissionJob,
    collector: _Collector,
    spec: StageSpec,
) -> StageRecord:
    """Run one stage in the loop; its record (an aborted one, not run, after a cancel or an
    e-stop)."""
    if collector.estop:
        return StageRecord([], [], [], aborted="e-stop")
    if job.cancel_requested:
        return StageRecord([], [], [], aborted="cancelled by the operator")
    collector.samples = []
    collector.collecting = True
    first = not job.stages_sent
    job.stages_sent += 1
    try:
        try:
            applied = await port.send(RunStage(spec.to_dict(), label="commission", from_safe=first))
        except Exception:
            # refused (the loop's CommandError) in the safe state: an e-stop (or a trip)
            # between two stages, whose event may not have reached this listener yet
            for _ in range(100):
                if collector.estop:
                    return StageRecord([], [], [], aborted="e-stop")
                await asyncio.sleep(0.01)
            raise
        handle = applied.value
        assert isinstance(handle, StageHandle)
        if job.cancel_requested:  # asked while the stage was being installed
            await port.send(CancelStage("cancelled by the operator"))
        out = await handle.done
        k0, k_end = int(out["k_start"]), int(out["k_end"])
        # The hub hands samples to listeners every frame (20-50 Hz): wait for the last one.
        for _ in range(500):
            if collector.last_k >= k_end - 1:
                break
            await asyncio.sleep(0.01)
    finally:
        collector.collecting = False
    rows = [s for s in collector.samples if k0 <= s.k < k_end]
    collector.samples = []
    if len(rows) != k_end - k0:
        raise RuntimeError(f"stage {spec.name}: expected {k_end - k0} ticks, received {len(rows)}")
    aborted = out["aborted"]
    if out["end"] == "estop" or collector.estop:
        collector.estop = True
        aborted = "e-stop"
    elif job.cancel_requested and aborted is not None:
        aborted = "cancelled by the operator"
    rid = await db_run_id(ctx, out.get("run"))
    store = ctx.store
    if rid is not None and store is not None:  # the runs list names the stage
        label = f"commission:{spec.name}"
        with contextlib.suppress(Exception):
            await asyncio.to_thread(lambda: store.set_meta(rid, {"label": label}).result(30))
    job.runs[spec.name] = {"run": out.get("run"), "run_id": rid}
    job.traces[spec.name] = decimate(rows, port.Ts, k0)
    return StageRecord(
        samples=rows,
        theta=[float(x) for x in out["theta"]],
        u=[float(x) for x in out["u"]],
        stopped=out["stopped"],
        aborted=aborted,
        max_excursion_deg=float(out["max_excursion_deg"]),
        link_before=out.get("link_before"),
        link_after=out.get("link_after"),
    )


async def cancel_commission(port: LoopPort, job: CommissionJob) -> None:
    """Ask the job to stop: the stage in progress ends at the next boundary (the loop holds the
    bias), no further stage starts."""
    job.cancel_requested = True
    await port.send(CancelStage("cancelled by the operator"))
