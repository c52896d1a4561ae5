"""One router per resource; ``server.api.app`` includes them all in one place."""

from server.api.routers import (
    annotations,
    commission,
    control,
    controller,
    experiments,
    freqresp,
    health,
    identify,
    layouts,
    load,
    metrics,
    model,
    reference,
    replay,
    run,
    runs,
    safety,
    samples,
    status,
    stream,
    tune,
    web,
)

#: In the order they are included.
ROUTERS = (
    health.router,
    status.router,
    run.router,
    control.router,
    controller.router,
    reference.router,
    load.router,
    experiments.router,
    tune.router,
    safety.router,
    samples.router,
    layouts.router,
    metrics.router,
    stream.router,
    web.router,
)

#: The run storage's routers (recorded runs, the design model, identification); they need
#: ``app.state.runs`` (:mod:`server.runs.context`) and come after the loop API.
RUNS_ROUTERS = (
    runs.router,
    annotations.router,
    freqresp.router,
    replay.router,
    model.router,
    identify.router,
    commission.router,
)

__all__ = ["ROUTERS", "RUNS_ROUTERS"]
