"""``POST /api/experiments``, ``GET /api/experiments/current``: a declarative experiment live.

The body is :class:`pam_control.scenario.Experiment`'s (the TOML file's tables as JSON; one parser
for a file, this route and the offline runner). Everything is validated before anything is
applied; the loop then sets the controller and the reference, starts a run at t = 0, applies each
event at exactly its tick boundary (the loop itself, not this router, keeps the schedule) and
stops the run at ``duration_s``. The run's start event, and so the run database's settings of
the run, carry the experiment.
"""

from __future__ import annotations

import copy
from typing import Any

from fastapi import APIRouter, Body, Request

from pam_control.controllers import PRESETS
from pam_control.safeio import FileRefusedError, read_off_loop
from pam_control.scenario import Experiment, ExperimentError
from server.api.deps import PortDep
from server.api.errors import FieldError
from server.api.routers.controller import get_user_presets
from server.loop.core import check_experiment
from server.loop.wire import unicode_message
from server.port.commands import StartExperiment

__all__ = ["router"]

router = APIRouter(prefix="/api", tags=["experiments"])


def _example(duration_s: float, freq_hz: float, t_load: float, mass_kg: float) -> dict[str, Any]:
    """A load-and-gain experiment: a load step at ``t_load``, a gain change 3 s later (s)."""
    return {
        "name": "load-and-gain",
        "controller": {"preset": "hardware"},
        "reference": {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": freq_hz},
        "duration_s": duration_s,
        "events": [
            {"t": t_load, "load": {"mass_kg": mass_kg}},
            {"t": t_load + 3.0, "controller": {"lam": 10.0}},
        ],
    }


#: The OpenAPI example (the issue's: 5 kg at 5 s, a gain change at 8 s).
_EXAMPLE = _example(10.0, 0.1, 5.0, 5.0)
#: The dashboard's starting point (its experiment panel): 2 kg at 1 s, a gain change at 4 s.
_SHORT_EXAMPLE = _example(5.0, 0.5, 1.0, 2.0)


@router.get("/experiments/example")
async def get_experiment_example() -> dict[str, Any]:
    """A short experiment body to start from (the dashboard's experiment panel shows it)."""
    return copy.deepcopy(_SHORT_EXAMPLE)


def _db_run_id(request: Request, run_id: object) -> int | None:
    """The run database's id of the service's run ``run_id``, once the recorder has it."""
    ctx = getattr(request.app.state, "runs", None)
    recorder = getattr(ctx, "recorder", None)
    if recorder is None or not isinstance(run_id, int):
        return None
    fut = recorder.db_ids.get(run_id)
    if fut is None or not fut.done() or fut.exception() is not None:
        return None
    value = fut.result()
    return int(value) if value is not None else None


def _view(request: Request, status: dict[str, Any] | None) -> dict[str, Any] | None:
    if status is None:
        return None
    return {**status, "db_run_id": _db_run_id(request, status.get("run_id"))}


@router.post(
    "/experiments",
    responses={
        409: {"description": "a run or an experiment is in progress, another plant, a fault"},
        422: {"description": "an entry out of bounds, named (events[1].t, controller.lam, ...)"},
    },
)
async def post_experiment(
    request: Request,
    service: PortDep,
    body: dict[str, Any] = Body(..., examples=[_EXAMPLE]),  # noqa: B008 - FastAPI's idiom
) -> dict[str, Any]:
    """Start an experiment: ``controller`` (``{"preset": NAME}`` or a whole controller body),
    ``reference`` (as PUT /api/reference), ``duration_s``, ``events`` (each ``t`` (s) or ``k``
    (run tick) and one of ``load``, ``controller`` (a patch), ``reference``, ``estop: true``),
    and optionally ``plant`` (409 if the live plant differs), ``start_ramp_s``,
    ``reference_blend_s``, ``name``, ``label``, ``notes``.

    The reply: ``run_id``, ``k_start`` (the run's first tick: run tick 0), ``n_ticks``, each
    event's run tick ``k`` and loop tick ``k_abs``, and ``db_run_id`` (the ``/api/runs`` id,
    null until the recorder has opened the run).
    """
    users = get_user_presets(request)
    try:
        # Here first, so that a bad entry is named also when the loop runs in its own process
        # (which checks again: errors cross as text). A user preset is resolved here, its file
        # read off the event loop, and the loop gets its configuration: the loop reads no file.
        exp = await read_off_loop(
            Experiment.from_dict,
            body,
            service.Ts,
            users.path,
            path=users.path,
            what="presets file",
            timeout_s=users.timeout_s,
        )
        st = service.status()
        check_experiment(exp, st.theta_limit_deg, st.plant, st.simulated)
        resolved = (
            {} if exp.preset is None or exp.preset in PRESETS else {exp.preset: exp.controller}
        )
        applied = await service.send(StartExperiment(body, resolved))
    except FileRefusedError as exc:  # the file was not read in time
        raise FieldError(
            "controller.preset", f"must be in a readable presets file ({exc})"
        ) from None
    except ExperimentError as exc:
        raise FieldError(exc.field, f"must be {exc.bound} (got {exc.value!r})") from None
    except UnicodeError as exc:  # checked by the parser; never the codec's own text
        raise FieldError("body", unicode_message(exc)) from None
    except ValueError as exc:  # re-validated in the loop process: the same checks, as text
        raise FieldError("body", str(exc)) from None
    out = _view(request, applied.value)
    assert out is not None
    return out


@router.get("/experiments/current")
async def get_current_experiment(request: Request, service: PortDep) -> dict[str, Any]:
    """The experiment in progress, or the last one (``state``: ``running`` or ``ended``;
    ``ended``: ``done`` at its duration, else how its run ended), with each event's run tick
    ``k`` and ``applied_k`` (null until applied); ``experiment`` null if none has run."""
    st = service.status()
    return {"k": st.k, "experiment": _view(request, st.experiment)}
