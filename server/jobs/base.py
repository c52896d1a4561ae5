"""The identification job: collect the experiment's samples, fit, store, offer the law a model.

``POST /api/identify`` (:mod:`server.api.routers.identify`) validates the request, starts the
open-loop
excitation with a :class:`SampleCollector` listening, and hands the rest to
:func:`finish_identify`, a task that waits for the excitation to end, fits its samples
(:func:`pam_control.identify.identify_trace`), records the fit and the law's candidate models
(:func:`pam_control.identify.law_candidates`) with the run, tells every client, and switches
the law to the recommended model when asked. It never leaves the job ``running``: every failure
ends in ``failed`` with the reason.
"""

from __future__ import annotations

import asyncio
from typing import Any

from pam_control import identify as ident
from pam_control.loop import Sample
from pam_control.model import ArxModel
from pam_control.simulate import Trace
from server.jsonenc import clean
from server.port.commands import Emit, OpenLoopHandle, SetModel
from server.port.events import AnyEvent
from server.runs.context import IdentifyJob, RunsContext, require_service, wait_db_run_id

__all__ = ["SampleCollector", "db_run_id", "finish_identify"]


class SampleCollector:
    """A temporary listener keeping the samples of an identification run."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.last_k = -1

    def on_samples(self, samples: list[Sample]) -> None:
        """Keep them (the hub's pump calls this every frame)."""
        self.samples.extend(samples)
        self.last_k = samples[-1].k

    def on_event(self, event: AnyEvent) -> None:
        """Events are not needed."""


async def finish_identify(
    ctx: RunsContext,
    job: IdentifyJob,
    handle: OpenLoopHandle,
    svc_run: int | None,
    collector: SampleCollector,
) -> dict[str, Any]:
    """Wait for the excitation, fit, store and report; returns ``job.view()``.

    Parameters
    ----------
    ctx : RunsContext
        The app's run context (its service, store, recorder, model_info).
    job : IdentifyJob
        The running job; its ``request`` holds the experiment's settings (``na``, ``nb``,
        ``method``, ``excitation``, ``amplitude_v``, ``seed``, ``apply``).
    handle : OpenLoopHandle
        The open-loop excitation's handle (``k_start``, ``n``, ``done``).
    svc_run : int or None
        The service's counter of the run the experiment opened.
    collector : SampleCollector
        The listener collecting the samples; removed when done.
    """
    svc = require_service(ctx)
    req = job.request
    try:
        try:
            k_end = await handle.done
        except Exception as exc:  # OpenLoopAborted: stop, e-stop, trip
            job.state = "failed"
            job.error = f"the experiment was aborted: {exc}"
            return job.view()
        # The hub hands samples to listeners every frame (20-50 Hz): wait for the last one.
        for _ in range(500):
            if collector.last_k >= k_end - 1:
                break
            await asyncio.sleep(0.01)
        rows = [s for s in collector.samples if handle.k_start <= s.k < k_end]
        if len(rows) != handle.n:
            job.state = "failed"
            job.error = f"expected {handle.n} ticks, received {len(rows)}"
            return job.view()
        trace = Trace.from_samples(rows, svc.Ts)
        try:
            fit = await asyncio.to_thread(
                ident.identify_trace, trace, req["na"], req["nb"], 0.25, req["method"]
            )
        except ValueError as exc:
            job.state = "failed"
            job.error = f"fit: {exc}"
            return job.view()
        fit.extra.update({k: req[k] for k in ("excitation", "amplitude_v", "seed")})
        run_id = await db_run_id(ctx, svc_run)
        job.run_id = run_id
        fit_d = clean(fit.to_dict())
        # The raw fit, then the delay-free second-order model with the fit's (K, wn, zeta):
        # each with its validation for the law (pam_control.controllers.design_problems).
        candidates: list[dict[str, Any]] = clean(ident.law_candidates(fit, run_id))
        chosen = next((c for c in candidates if c["valid"]), None)
        result: dict[str, Any] = {
            "run_id": run_id,
            "k_start": handle.k_start,
            "k_end": k_end,
            "fit": fit_d,
            "models": candidates,
            "recommended": None if chosen is None else chosen["name"],
            "applied": None,
        }
        store = ctx.store
        if run_id is not None and store is not None:
            summary = {"identify": fit_d, "models": candidates}
            await asyncio.to_thread(lambda: store.set_summary(run_id, summary).result(30))
        for c in candidates:
            if c["valid"]:
                m = c["model"]
                ctx.model_info[(tuple(m["a"]), tuple(m["b"]))] = {
                    k: v for k, v in m.items() if k not in ("a", "b", "Ts", "source")
                }
        chosen_name = result["recommended"]
        await svc.send(
            Emit(
                "identify",
                {"action": "done", "run_id": run_id, "fit": fit_d, "recommended": chosen_name},
            )
        )
        if req["apply"] and chosen is not None:
            m = chosen["model"]
            model = ArxModel(a=tuple(m["a"]), b=tuple(m["b"]), Ts=svc.Ts)
            applied = await svc.send(SetModel(model, m["source"]))
            result["applied"] = {"k": applied.k, "model": chosen["name"]}
        job.result = result
        job.state = "done"
        return job.view()
    except Exception as exc:  # report, never leave the job "running"
        job.state = "failed"
        job.error = f"{type(exc).__name__}: {exc}"
        return job.view()
    finally:
        svc.remove_listener(collector)


async def db_run_id(ctx: RunsContext, svc_run: int | None) -> int | None:
    """The database id of the experiment's run, once all its data are committed."""
    rec, store = ctx.recorder, ctx.store
    if rec is None or store is None or svc_run is None:
        return None
    rid = await wait_db_run_id(rec, svc_run)
    if rid is None:
        return None
    for _ in range(500):  # ... and its end event after the last sample
        if store.current_run_id != rid:
            break
        await asyncio.sleep(0.01)
    await asyncio.to_thread(store.flush, 10.0)
    return rid
