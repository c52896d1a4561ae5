"""``GET /metrics``: Prometheus text format (ticks, lateness, overruns, clients, command health,
link)."""

from __future__ import annotations

import contextlib
import math
import re
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from server.api.deps import HubDep
from server.api.estop_port import EstopListener
from server.loop.hub import Hub
from server.loop.remote import RemoteLoopService
from server.loop.wire import LoopUnavailableError

router = APIRouter(tags=["metrics"])

#: ``pam_command_health_level``'s values, in order.
HEALTH_LEVELS = ("ok", "amber", "red")

_NAME_BAD = re.compile(r"[^a-zA-Z0-9_]")


def _num(v: float) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, int):
        return str(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(float(v))


def render_metrics(hub: Hub, estop_listener: EstopListener | None = None) -> str:
    """The metrics page as text (while the loop process is down: the loop's gauges only)."""
    svc = hub.service
    lines: list[str] = []

    def metric(name: str, kind: str, help_: str, value: float) -> None:
        lines.append(f"# HELP {name} {help_}")
        lines.append(f"# TYPE {name} {kind}")
        lines.append(f"{name} {_num(value)}")

    remote: Any = svc
    alive, restarts = (
        (bool(remote.alive), int(remote.restarts))
        if isinstance(remote, RemoteLoopService)
        else (True, 0)
    )
    metric("pam_loop_up", "gauge", "1 while the control loop runs (its process alive).", alive)
    metric(
        "pam_loop_restarts_total",
        "counter",
        "Loop processes started after one died (POST /api/loop/restart).",
        restarts,
    )
    if estop_listener is not None:
        metric(
            "pam_estop_port_requests_total",
            "counter",
            "E-stops requested on the dedicated e-stop port.",
            estop_listener.requests,
        )
    if not alive:
        return "\n".join(lines) + "\n"
    with contextlib.suppress(LoopUnavailableError):  # it died while this page was made
        _loop_metrics(svc, hub, metric, lines)
    return "\n".join(lines) + "\n"


def _loop_metrics(
    svc: Any, hub: Hub, metric: Callable[[str, str, str, float], None], lines: list[str]
) -> None:
    st = svc.stats
    snap = svc.timing_snapshot()
    now = svc.status()

    metric("pam_ticks_total", "counter", "Loop ticks executed.", st.ticks)
    metric(
        "pam_overruns_total", "counter", "Wake-ups that found whole deadlines passed.", st.overruns
    )
    metric(
        "pam_ticks_skipped_total", "counter", "Deadlines skipped after overruns.", st.ticks_skipped
    )
    metric(
        "pam_tick_errors_total",
        "counter",
        "Ticks that raised (turned into trips).",
        now.tick_errors,
    )
    lines.append("# HELP pam_tick_lateness_seconds Wake-up time minus the tick's deadline.")
    lines.append("# TYPE pam_tick_lateness_seconds histogram")
    for le, count in st.histogram():
        le_s = "+Inf" if math.isinf(le) else repr(le)
        lines.append(f'pam_tick_lateness_seconds_bucket{{le="{le_s}"}} {count}')
    lines.append(f"pam_tick_lateness_seconds_sum {_num(st.lateness_sum_ns / 1e9)}")
    lines.append(f"pam_tick_lateness_seconds_count {st.ticks}")
    metric(
        "pam_tick_compute_seconds_total",
        "counter",
        "Time spent computing ticks.",
        st.compute_sum_ns / 1e9,
    )
    lines.append("# HELP pam_tick_lateness_window_seconds Lateness quantiles over the window.")
    lines.append("# TYPE pam_tick_lateness_window_seconds gauge")
    for q, v in (
        ("0.5", snap.lateness_p50_ms),
        ("0.99", snap.lateness_p99_ms),
        ("1", snap.lateness_max_ms),
    ):
        lines.append(f'pam_tick_lateness_window_seconds{{quantile="{q}"}} {_num(v / 1e3)}')
    lines.append(
        "# HELP pam_tick_compute_window_seconds Tick compute-time quantiles over the window."
    )
    lines.append("# TYPE pam_tick_compute_window_seconds gauge")
    for q, v in (
        ("0.5", snap.compute_p50_ms),
        ("0.99", snap.compute_p99_ms),
        ("1", snap.compute_max_ms),
    ):
        lines.append(f'pam_tick_compute_window_seconds{{quantile="{q}"}} {_num(v / 1e3)}')
    metric("pam_tick_rate_hz", "gauge", "Ticks per second over the window.", snap.rate_hz)
    metric("pam_ws_clients", "gauge", "Connected WebSocket clients.", len(hub.clients))
    metric("pam_ws_connects_total", "counter", "WebSocket connections accepted.", hub.connects)
    metric("pam_ws_frames_total", "counter", "Samples frames built.", hub.frames)
    metric(
        "pam_ws_dropped_samples",
        "gauge",
        "Samples dropped for the connected clients (slow readers).",
        sum(c.dropped_samples for c in hub.clients),
    )
    metric("pam_running", "gauge", "1 while a run is in progress.", now.state == "running")
    metric(
        "pam_safe_state", "gauge", "1 while in the safe state after an alarm.", now.state == "safe"
    )
    metric("pam_alarms_active", "gauge", "Active alarms.", len(now.alarms))
    metric("pam_tick", "gauge", "Index of the next tick.", now.k)
    metric("pam_load_kg", "gauge", "Load mass in force (kg).", now.load_kg)
    health = now.command_health
    window = f"over the last {health['window_s']:g} s"
    metric(
        "pam_command_saturated_fraction",
        "gauge",
        f"Fraction of ticks whose command the law asked beyond u_max, {window}.",
        float(health["saturated_fraction"]),
    )
    metric(
        "pam_command_mean_abs_du_v",
        "gauge",
        f"Mean |u_k - u_k-1| per tick (V), {window}.",
        float(health["mean_abs_du_v"]),
    )
    metric(
        "pam_command_du_flips_per_s",
        "gauge",
        f"Reversals of the command's direction per second as the valve sees them, {window}.",
        float(health["du_flips_per_s"]),
    )
    metric(
        "pam_command_health_level",
        "gauge",
        "Command health: 0 ok, 1 amber, 2 red.",
        HEALTH_LEVELS.index(str(health["level"])),
    )
    for key, value in now.link.items():
        if isinstance(value, bool | int | float):
            name = "pam_link_" + _NAME_BAD.sub("_", str(key))
            metric(name, "gauge", f"Rig link: {key}.", value)


@router.get("/metrics", response_class=PlainTextResponse)
async def get_metrics(hub: HubDep, request: Request) -> PlainTextResponse:
    """Prometheus text exposition format 0.0.4."""
    listener = getattr(request.app.state, "estop_listener", None)
    return PlainTextResponse(render_metrics(hub, listener), media_type="text/plain; version=0.0.4")
