"""The loop's events as types: one TypedDict per kind and the :data:`Event` union.

An event is a plain dict (what the WebSocket sends as ``{"type": "event", ...}`` and the run
database stores), so these are TypedDicts, not classes: mypy checks every field name and type
where an event is made (:class:`server.loop.core.LoopService`, :mod:`server.loop.remote`) and read
(the hub, the run recorder), and the wire form is the dict itself. Every event carries the stamp
``kind``, ``k`` (the tick it applies before), ``t`` (``k * Ts``, s) and ``wall_time`` (epoch s);
the rest is the kind's (docs/server.md, "Events and runs").

Extensions may emit kinds of their own (``LoopService.emit(kind, **fields)``, e.g. the run API's
``identify``): those are :data:`OtherEvent`, a dict with at least the stamp.
"""

# No ``from __future__ import annotations``: Python 3.11 reads ``NotRequired`` only from real
# annotations, and the tests check events against ``__required_keys__``.
from typing import Any, Literal, NotRequired, TypedDict

__all__ = [
    "EVENT_TYPES",
    "AlarmEvent",
    "AnyEvent",
    "ControllerEvent",
    "Event",
    "EventStamp",
    "LoadEvent",
    "LoopEvent",
    "ModelEvent",
    "OpenLoopEvent",
    "OtherEvent",
    "ReferenceEvent",
    "RunAction",
    "RunEvent",
    "RunSettings",
    "SafetyEvent",
]

#: How a run event comes about: a run starts, ends (stop, e-stop, trip, shutdown) or is reset.
RunAction = Literal["start", "stop", "estop", "trip", "shutdown", "reset"]


class EventStamp(TypedDict):
    """Where an event sits: before tick ``k``, at run time ``t`` (s since the run's start, or
    the last one's while none is in progress), ``wall_time`` (epoch s); ``by``: who made the
    change (``{"role", "session", "name"}``), on an event a request's command made."""

    k: int
    t: float
    wall_time: float
    by: NotRequired[dict[str, str]]


class RunSettings(TypedDict):
    """What a run starts with (``LoopService.settings_snapshot``; a run start event's fields)."""

    plant: str
    simulated: bool
    controller: dict[str, object]
    preset: str | None
    model: dict[str, object]
    reference: dict[str, object]
    load_kg: float


class RunEvent(EventStamp):
    """``run``: a run starts (with its settings) or ends (with ``reason`` and ``ticks``), or a
    reset (``run_id`` None)."""

    kind: Literal["run"]
    action: RunAction
    run_id: int | None
    starts_run: bool
    ends_run: bool
    # A start: the run's settings.
    open_loop: NotRequired[bool]
    plant: NotRequired[str]
    simulated: NotRequired[bool]
    controller: NotRequired[dict[str, object]]
    preset: NotRequired[str | None]
    model: NotRequired[dict[str, object]]
    reference: NotRequired[dict[str, object]]
    load_kg: NotRequired[float]
    label: NotRequired[str]
    #: A run an experiment started: its body, each event with its run tick ``k``, and ``Ts``.
    experiment: NotRequired[dict[str, object]]
    # An end.
    reason: NotRequired[str]
    ticks: NotRequired[int]
    #: Deadlines the loop skipped during the run: ticks missing from its time (a hole).
    ticks_skipped: NotRequired[int]


class ControllerEvent(EventStamp):
    """``controller``: the configuration now in force, the fields that changed, its preset."""

    kind: Literal["controller"]
    controller: dict[str, object]
    changed: list[str]
    preset: str | None
    #: An experiment's change applied after its tick (carried over a boundary's bound): the
    #: tick it was scheduled for (``k`` is the tick it applied at).
    scheduled_k: NotRequired[int]


class SafetyEvent(EventStamp):
    """``safety``: the safe-state policy now in force; ``changed``: the fields given."""

    kind: Literal["safety"]
    estop: str
    ramp_s: float
    start_ramp_s: float
    per_cause: dict[str, str]
    changed: list[str]


class ReferenceEvent(EventStamp):
    """``reference``: the reference now followed (its ``to_dict`` form)."""

    kind: Literal["reference"]
    reference: dict[str, object]
    #: An experiment's change applied after its tick (carried over a boundary's bound): the
    #: tick it was scheduled for (``k`` is the tick it applied at).
    scheduled_k: NotRequired[int]


class LoadEvent(EventStamp):
    """``load``: the load mass now (kg) and before (kg); ``reason`` "reset" when a reset
    restored it."""

    kind: Literal["load"]
    mass_kg: float
    previous_kg: float
    reason: NotRequired[str]
    #: An experiment's change applied after its tick (carried over a boundary's bound): the
    #: tick it was scheduled for (``k`` is the tick it applied at).
    scheduled_k: NotRequired[int]


class ModelEvent(EventStamp):
    """``model``: the design model now in force (``a``, ``b``, ``Ts``, ``source``)."""

    kind: Literal["model"]
    model: dict[str, object]


class AlarmEvent(EventStamp):
    """``alarm``: ``raise`` (``alarm_id``, ``source``, ``reason``) or ``clear`` (``alarm_ids``,
    ``reason``)."""

    kind: Literal["alarm"]
    action: Literal["raise", "clear"]
    reason: str
    alarm_id: NotRequired[int]
    source: NotRequired[str]
    alarm_ids: NotRequired[list[int]]


class OpenLoopEvent(EventStamp):
    """``open_loop``: ``start`` (``n``, ``label``), ``end`` (``n``) or ``abort`` (``reason``,
    ``ticks_done``)."""

    kind: Literal["open_loop"]
    action: Literal["start", "end", "abort"]
    n: NotRequired[int]
    label: NotRequired[str]
    reason: NotRequired[str]
    ticks_done: NotRequired[int]


class LoopEvent(EventStamp):
    """``loop`` (web process, with the loop process only): the loop went ``down`` (``reason``,
    ``exitcode``) or was restarted (``reason``: why it was down, ``pid``, ``restarts``)."""

    kind: Literal["loop"]
    action: Literal["down", "restart"]
    alive: bool
    reason: str
    exitcode: NotRequired[int | None]
    pid: NotRequired[int | None]
    restarts: NotRequired[int]


#: Every event kind the server itself makes.
Event = (
    RunEvent
    | ControllerEvent
    | SafetyEvent
    | ReferenceEvent
    | LoadEvent
    | ModelEvent
    | AlarmEvent
    | OpenLoopEvent
    | LoopEvent
)

#: An event of a kind an extension emits (``kind``, the stamp and its own fields).
OtherEvent = dict[str, Any]

#: What crosses the outbox, the hub and the recorder: a server event or an extension's.
AnyEvent = Event | OtherEvent

#: The type of each server event kind, by ``kind`` (the one list: tests check events against it).
EVENT_TYPES: dict[str, type] = {
    "run": RunEvent,
    "controller": ControllerEvent,
    "safety": SafetyEvent,
    "reference": ReferenceEvent,
    "load": LoadEvent,
    "model": ModelEvent,
    "alarm": AlarmEvent,
    "open_loop": OpenLoopEvent,
    "loop": LoopEvent,
}
