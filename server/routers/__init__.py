"""One router per resource; ``server.app`` includes them all in one place."""

from . import (
    controller,
    experiments,
    health,
    load,
    metrics,
    reference,
    run,
    safety,
    samples,
    status,
    stream,
    web,
)

#: In the order they are included.
ROUTERS = (
    health.router,
    status.router,
    run.router,
    controller.router,
    reference.router,
    load.router,
    experiments.router,
    safety.router,
    samples.router,
    metrics.router,
    stream.router,
    web.router,
)

__all__ = ["ROUTERS"]
