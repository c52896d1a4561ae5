"""``/api/runs/{id}/frequency-response``: a recorded run's measured responses beside the model's.

For a run that followed a chirp from its start: the closed loop r -> theta and the plant
u -> theta estimated by :func:`pam_control.freqresp.run_response` on the run's samples (up to the
first reference change, if any), and the design model's plant response on the same frequencies
-- the run's own (``settings.model``), or the server's current one for a run recorded without
it. For an open-loop run (an identification run: PRBS or multisine commands), the plant
only, over the driven ticks, at the excited frequencies up to the references' 5 Hz.

The numerics are all in :mod:`pam_control.freqresp`; this module reads the samples, picks the
window and says why a run cannot give a response (422 naming ``run_id``, 404 for no run).
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter
from fastapi import Path as PathParam

from pam_control import freqresp
from pam_control.model import ArxModel
from pam_control.references import FREQ_MAX_HZ, Reference, ReferenceError
from pam_control.runs import data as rundata
from pam_control.simulate import Trace
from server.api.errors import FieldError
from server.api.routers.runs import run_read_errors
from server.jsonenc import clean
from server.runs.context import RunsContext, RunsDep

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["runs"])

RunId = Annotated[int, PathParam(ge=1, le=2**62, description="run id, >= 1")]


def _load(ctx: RunsContext, run_id: int) -> Trace:
    with run_read_errors(ctx.db_path, run_id):
        return rundata.load_run_trace(str(ctx.db_path), run_id)


def _refuse(run_id: int, why: str) -> FieldError:
    return FieldError("run_id", f"run {run_id} {why}", "path")


def _model(ctx: RunsContext, settings: dict[str, Any], Ts: float) -> tuple[ArxModel, str] | None:
    """The run's design model, else the server's current one (with where it came from)."""
    m = settings.get("model")
    if isinstance(m, dict) and m.get("a") and m.get("b"):
        try:
            return ArxModel(a=tuple(m["a"]), b=tuple(m["b"]), Ts=float(m.get("Ts") or Ts)), "run"
        except (TypeError, ValueError):
            pass
    svc = ctx.service
    if svc is not None:
        return svc.status().model, "server"
    return None


def _window(trace: Trace, k_end: int | None) -> tuple[int, int]:
    """``[i0, i1)`` rows of the trace from its first tick up to tick ``k_end`` (excluded)."""
    k = np.asarray(trace.columns["k"])
    i1 = len(k) if k_end is None else int(np.searchsorted(k, k_end, side="left"))
    return 0, i1


@router.get(
    "/runs/{run_id}/frequency-response",
    responses={
        404: {"description": "no such run"},
        422: {"description": "the run did not follow a chirp, or is too short"},
    },
)
def get_frequency_response(ctx: RunsDep, run_id: RunId) -> dict[str, Any]:
    """The run's measured frequency responses (``pam_control.freqresp``) and the model's.

    Reply: ``run_id``, ``kind`` (``chirp`` or ``open_loop``), ``reference``, ``Ts``, ``n`` (samples
    used from the run's first tick, ``k_first``..``k_last``), ``band_hz``, ``taper_s``, and
    ``closed_loop`` (r -> theta, deg/deg; null for an open-loop run), ``plant`` (u -> theta,
    deg/V) -- each ``{freq_hz, magnitude_db, phase_deg, coherence}`` -- and ``model`` (the design
    model's plant response at the plant's frequencies, with ``a``, ``b``, ``source`` and
    ``from``: ``run`` or ``server``; null when no model is known).
    """
    trace = _load(ctx, run_id)
    params = trace.params
    settings = params.get("settings") or {}
    events = params.get("events") or []
    cols = trace.columns
    if len(trace) == 0:
        raise _refuse(run_id, "holds no samples")
    k = np.asarray(cols["k"], dtype=np.int64)
    if np.any(np.diff(k) != 1):
        raise _refuse(run_id, "has gaps in its samples (ticks lost): no spectrum of it")
    k_first = int(k[0])
    open_loop = [ev for ev in events if ev.get("kind") == "open_loop"]
    out: dict[str, Any] = {"run_id": run_id, "Ts": trace.Ts, "method": "etfe"}
    try:
        if open_loop:
            starts = [int(ev["k"]) for ev in open_loop if ev.get("action") == "start"]
            ends = [int(ev["k"]) for ev in open_loop if ev.get("action") == "end"]
            k0 = starts[0] if starts else k_first
            k1 = ends[0] if ends else int(k[-1]) + 1
            i0 = int(np.searchsorted(k, k0))
            i1 = int(np.searchsorted(k, k1))
            u = cols["u"][i0:i1]
            theta = cols["theta"][i0:i1]
            taper = round(freqresp.TAPER_FRACTION * len(u)) * trace.Ts
            plant = freqresp.estimate(u, theta, trace.Ts, None, taper)
            keep = plant.freq_hz <= FREQ_MAX_HZ
            plant = freqresp.FrequencyResponse(
                plant.freq_hz[keep],
                plant.response[keep],
                None if plant.coherence is None else plant.coherence[keep],
            )
            if len(plant.freq_hz) < freqresp.MIN_BINS:
                raise freqresp.FrequencyResponseError("samples", "too few excited frequencies")
            out.update(
                kind="open_loop",
                reference=None,
                n=i1 - i0,
                k_first=int(k[i0]),
                k_last=int(k[i1 - 1]),
                band_hz=[float(plant.freq_hz[0]), float(plant.freq_hz[-1])],
                taper_s=taper,
                closed_loop=None,
                plant=plant,
            )
        else:
            raw = settings.get("reference")
            try:
                ref = Reference(**raw) if isinstance(raw, dict) else None
            except (TypeError, ReferenceError):
                ref = None
            if ref is None:
                raise _refuse(run_id, "has no recorded reference")
            if ref.kind != "chirp":
                raise _refuse(
                    run_id,
                    f"followed a {ref.kind} reference: a frequency response needs a chirp "
                    "(or an open-loop identification run)",
                )
            # A reference changed during the run ends the chirp there.
            changes = [int(ev["k"]) for ev in events if ev.get("kind") == "reference"]
            later = [kk for kk in changes if kk > k_first]
            _, i1 = _window(trace, min(later) if later else None)
            rr = freqresp.run_response(cols, trace.Ts, ref, n=i1)
            out.update(
                kind="chirp",
                reference=ref.to_dict(),
                n=rr.n,
                k_first=k_first,
                k_last=int(k[rr.n - 1]) if rr.n else None,
                band_hz=list(rr.band_hz),
                taper_s=rr.taper_s,
                closed_loop=rr.closed_loop,
                plant=rr.plant,
            )
    except freqresp.FrequencyResponseError as exc:
        raise _refuse(run_id, f"cannot give a frequency response: {exc}") from None
    plant = out["plant"]
    model = _model(ctx, settings, trace.Ts)
    if model is not None:
        m, where = model
        mr = freqresp.model_response(m, plant.freq_hz)
        src = settings.get("model", {}).get("source") if where == "run" else None
        if where == "server" and ctx.service is not None:
            src = ctx.service.status().model_source
        out["model"] = {
            **mr.to_dict(),
            "a": list(m.a),
            "b": list(m.b),
            "Ts": m.Ts,
            "source": src,
            "from": where,
        }
    else:
        out["model"] = None
    out["plant"] = plant.to_dict()
    if out["closed_loop"] is not None:
        out["closed_loop"] = out["closed_loop"].to_dict()
    return clean(out)
