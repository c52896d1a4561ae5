"""The loop port: what everything outside the loop depends on, wherever the loop runs.

The routers, the hub, the jobs, the run recorder, the e-stop paths and the app hold a
:class:`LoopPort`. Two classes implement it: :class:`~server.loop.core.LoopService` (the loop
core in this process: tests with manual ticks, ``PAM_LOOP_PROCESS=0``) and
:class:`~server.loop.remote.RemoteLoopService` (the default: the loop in its own process). A change
is
a command (:mod:`server.port.commands`) handed to :meth:`LoopPort.send`; what the loop is doing
is one :class:`LoopStatus` snapshot (:meth:`LoopPort.status`). Both ports build it from the same
status body by the same constructor, so a router reads the same thing in both modes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

from pam_control.controllers import ConfigBase
from pam_control.loop import Sample
from pam_control.model import ArxModel
from pam_control.references import Reference
from server.port.commands import Applied, Command
from server.port.events import AnyEvent
from server.port.timing import TimingSnapshot

__all__ = ["Listener", "LoopPort", "LoopStatus"]

R = TypeVar("R")


class Listener(Protocol):
    """Receives every sample and event, in tick order, from the hub (never blocks: enqueue only).

    ``on_samples`` gets consecutive ticks; an event with ``k`` arrives after the samples of the
    ticks before k and before sample k (a change applied at the boundary before tick k), or just
    after sample k for a trip detected during tick k.
    """

    def on_samples(self, samples: list[Sample]) -> None:
        """New ticks, in order."""

    def on_event(self, event: AnyEvent) -> None:
        """One event (``kind``, ``k``, ``t``, ``wall_time`` and the kind's fields)."""


@dataclass(frozen=True)
class LoopStatus:
    """One snapshot of the loop: what the routers read (never mirrored attributes).

    Attributes
    ----------
    state : str
        ``stopped``, ``running``, ``safe`` (``down`` while the loop process is not running).
    k : int
        Index of the next tick.
    run_id : int or None
        The loop's counter of the run in progress.
    plant, simulated, plant_fault, load_kg
        The plant's name, whether it is simulated, its fault (or None), the load in force (kg).
    controller : ConfigBase
        The controller settings in force; ``preset`` the preset they come from, or None.
    model : ArxModel
        The design model in force; ``model_source`` where it came from.
    reference : Reference
        The reference in force.
    theta_limit_deg : float
        The trip limit on theta (deg): no reference may peak beyond it.
    alarms : tuple of dict
        The active alarms.
    open_loop : bool
        An open-loop sequence drives the plant.
    safety : dict
        The ``/api/safety`` body.
    command_health : dict
        The command-health figures.
    link : dict
        The rig link's figures (empty for a simulated plant).
    experiment : dict or None
        The experiment in progress, or the last one.
    tick_errors, outbox_dropped : int
        Ticks that raised; samples and events the outbox dropped.
    alive : bool
        The loop runs (false while the loop process is down).
    body : dict
        The status body it was made from (plain data).
    """

    state: str
    k: int
    run_id: int | None
    plant: str
    simulated: bool
    plant_fault: str | None
    load_kg: float
    controller: ConfigBase
    preset: str | None
    model: ArxModel
    model_source: str
    reference: Reference
    theta_limit_deg: float
    alarms: tuple[dict[str, Any], ...]
    open_loop: bool
    safety: dict[str, Any]
    command_health: dict[str, Any]
    link: dict[str, Any]
    experiment: dict[str, Any] | None
    tick_errors: int
    outbox_dropped: int
    alive: bool = True
    body: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_body(
        cls, body: Mapping[str, Any], Ts: float, *, alive: bool = True, k: int | None = None
    ) -> LoopStatus:
        """The snapshot of a status body (``LoopService.status_body``, plain data).

        Parameters
        ----------
        body : mapping
            The body; its controller, model and reference are rebuilt (and so validated).
        Ts : float
            The loop's sample time (s): the model's.
        alive : bool
            Whether the loop runs.
        k : int, optional
            The tick index to report instead of the body's (a fresher one).
        """
        from pam_control.controllers.registry import config_from_dict

        m = body.get("model") or {}
        link = body.get("link")
        loop = body.get("loop") or {}
        fault = body.get("plant_fault")
        rid = body.get("run_id")
        exp = body.get("experiment")
        return cls(
            state=str(body.get("state", "stopped")) if alive else "down",
            k=int(body.get("k", 0) if k is None else k),
            run_id=None if rid is None else int(rid),
            plant=str(body.get("plant", "?")),
            simulated=bool(body.get("simulated", True)),
            plant_fault=None if fault is None else str(fault),
            load_kg=float(body.get("load_kg", 0.0)),
            controller=config_from_dict(body.get("controller") or {}),
            preset=None if body.get("preset") is None else str(body["preset"]),
            model=ArxModel(a=tuple(m.get("a", ())), b=tuple(m.get("b", ())), Ts=float(Ts)),
            model_source=str(m.get("source", "paper")),
            reference=Reference(**(body.get("reference") or {})),
            theta_limit_deg=float(body.get("theta_limit_deg", 0.0)),
            alarms=tuple(dict(a) for a in body.get("alarms") or ()),
            open_loop=bool(body.get("open_loop", False)),
            safety=dict(body.get("safety") or {}),
            command_health=dict(body.get("command_health") or {}),
            link=dict(link) if isinstance(link, Mapping) else {},
            experiment=None if exp is None else dict(exp),
            tick_errors=int(loop.get("tick_errors", 0)),
            outbox_dropped=int(loop.get("outbox_dropped", 0)),
            alive=alive,
            body=dict(body),
        )


class LoopPort(Protocol):
    """What the web side asks of the loop (see the module docstring).

    Attributes
    ----------
    Ts : float
        The sample time (s).
    timing : str
        ``thread``, ``asyncio`` or ``manual``.
    stats : object
        The timing statistics (``ticks``, ``overruns``, ``ticks_skipped``, the histogram).
    listeners : list
        The sample and event listeners the hub hands everything to.
    """

    @property
    def Ts(self) -> float:  # noqa: N802 - the sample time's name everywhere
        """The sample time (s)."""
        ...

    @property
    def timing(self) -> str:
        """``thread``, ``asyncio`` or ``manual``."""
        ...

    @property
    def stats(self) -> Any:
        """The timing statistics."""
        ...

    @property
    def listeners(self) -> list[Listener]:
        """The sample and event listeners."""
        ...

    async def send(self, cmd: Command[R]) -> Applied[R]:
        """Execute ``cmd`` at the loop's next tick boundary (urgent ones first); its tick and
        reply. The command's own errors are raised here with their types."""
        ...

    def estop_direct(self, timeout_s: float = 0.5) -> dict[str, Any]:
        """E-stop from a thread that is not the event loop; the ``POST /api/estop`` reply."""
        ...

    def status(self) -> LoopStatus:
        """The loop's state now (the last one the loop reported, with a fresh k)."""
        ...

    def status_body(self) -> dict[str, Any]:
        """The ``/api/status`` body except the hub's fields (503 while the loop is down)."""
        ...

    def add_listener(self, listener: Listener) -> None:
        """Register a sample/event listener."""
        ...

    def remove_listener(self, listener: Listener) -> None:
        """Unregister a listener (no error if absent)."""
        ...

    def drain(self) -> list[Sample | AnyEvent]:
        """Everything new, in tick order (the hub calls this at its frame rate)."""
        ...

    def timing_snapshot(self, max_age_s: float = 0.2) -> TimingSnapshot:
        """Timing figures, cached for ``max_age_s``."""
        ...

    def start_ticking(self) -> None:
        """Start keeping time (in the app's lifespan)."""
        ...

    async def shutdown(self) -> None:
        """Stop ticking, end a run with ``shutdown``, hold the plant."""
        ...

    def info(self) -> dict[str, Any]:
        """``GET /api/loop``: where the loop runs and how it is."""
        ...

    async def restart(self) -> dict[str, Any]:
        """Start a new loop after one died (409 where there is nothing to restart)."""
        ...
