"""The loop's commands as data: one small frozen type per thing the loop can be asked to do.

Everything outside the loop (the routers, the jobs, the hub, the run recorder, the e-stop
paths) changes it by handing one of these to a :class:`~server.port.port.LoopPort`
(``await port.send(cmd)``), wherever the loop runs. Each type says what it carries, checks
what it can check on its own when it is made (the error names the field and its bounds, the
same error type as before, so the same HTTP code) and declares its reply type (``Command[R]``:
``send`` returns ``Applied[R]``). The loop executes every command at a tick boundary by one
code path (:meth:`server.loop.core.LoopService.execute`); across the process boundary the
same objects travel through one codec (:mod:`server.loop.wire`, the only place a command's
name is a string).

What depends on the loop's state (a gain patch on the kind in force, a plant's own load range,
an experiment on this plant and its trip limit) is checked where that state is: at the
boundary, or just before it in the loop's process.

Adding a command: a type here (with its checks and its reply type) and its case in
``LoopService.execute``; the codec's registry and the tests follow from :data:`COMMANDS`.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Mapping
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, Literal, NamedTuple, TypedDict, TypeVar

from pam_control.controllers import ConfigBase
from pam_control.model import ArxModel
from pam_control.plants.base import check_load
from pam_control.references import Reference
from pam_control.valves import U_MAX_V

__all__ = [
    "ACTOR",
    "ANNOTATION_MAX_CHARS",
    "COMMANDS",
    "STORE_REQUESTS",
    "AddAnnotation",
    "Annotate",
    "Applied",
    "CancelStage",
    "ChangedReply",
    "Command",
    "ControllerReply",
    "DeleteRun",
    "EStop",
    "Emit",
    "FlushRecorder",
    "LoadReply",
    "ModelReply",
    "OpenLoopHandle",
    "PatchController",
    "RaiseAlarm",
    "ReferenceReply",
    "Reset",
    "RunReply",
    "RunStage",
    "RunState",
    "SetController",
    "SetLoad",
    "SetMetaOfRun",
    "SetModel",
    "SetOpenLoop",
    "SetReference",
    "SetRunMeta",
    "SetRunSummary",
    "SetSafety",
    "StageHandle",
    "Start",
    "StartExperiment",
    "Stop",
    "StoreRequest",
    "check_annotation_text",
    "check_ramp_s",
]

#: Who is sending commands in this context: ``{"role", "session", "name"}`` of the web request
#: (set by the request checks, :class:`server.api.security.SecurityMiddleware`), or None (the
#: server itself: a job, the recorder). The port carries it with the command, and the loop
#: stamps the events the command makes with it (``by``): every change says who made it.
ACTOR: ContextVar[Mapping[str, str] | None] = ContextVar("pam_actor", default=None)

#: The loop's run state (``LoopService.state``).
RunState = Literal["stopped", "running", "safe"]

R = TypeVar("R")
R_co = TypeVar("R_co", covariant=True)


class Applied(NamedTuple, Generic[R]):
    """A command's answer: the tick it applied at (the first tick with it), and its reply."""

    k: int
    value: R


@dataclass
class OpenLoopHandle:
    """A running open-loop sequence (the reply of :class:`SetOpenLoop`).

    Attributes
    ----------
    k_start : int
        First tick driven by the sequence.
    n : int
        Length of the sequence (ticks).
    done : asyncio.Future
        Resolves to the first tick after the sequence (k_start + n) when it completes, or raises
        ``OpenLoopAbortedError`` if stopped early.
    """

    k_start: int
    n: int
    done: asyncio.Future[int]


@dataclass
class StageHandle:
    """A commissioning stage running in the loop (the reply of :class:`RunStage`).

    Attributes
    ----------
    k_start : int
        The stage's first tick.
    n : int
        Its ticks at most (a window stop ends it earlier).
    done : asyncio.Future
        Resolves, when the stage ends however it ends, to its outcome: ``k_start``, ``k_end``
        (the first tick after it), ``end`` (``done``: the driver finished, its window stop
        included; else the run's end action: ``stop``, ``estop``, ``trip``, ``shutdown``),
        ``reason``, the driver's ``stopped``, ``aborted``, ``max_excursion_deg``, ``clipped``,
        ``theta`` and ``u`` (what it saw and applied, one a tick: deg, V), ``hold_v`` (the
        command the loop holds after it), ``run`` (the loop's run counter) and the plant's
        ``link_before`` / ``link_after`` (``link_stats()``, None for a simulated plant).
    """

    k_start: int
    n: int
    done: asyncio.Future[dict[str, Any]]


class ChangedReply(TypedDict):
    """Whether anything changed."""

    changed: bool


class RunReply(TypedDict):
    """Run control's reply: changed, and the state and run in force right after it."""

    changed: bool
    state: RunState
    run_id: int | None


class ControllerReply(TypedDict):
    """The controller settings in force after the change, and the preset they come from."""

    controller: ConfigBase
    preset: str | None


class ReferenceReply(TypedDict):
    """The reference in force after the change, and whether it changed."""

    reference: Reference
    changed: bool


class LoadReply(TypedDict):
    """The load in force (kg), whether it changed, and whether the plant is simulated."""

    mass_kg: float
    changed: bool
    simulated: bool


class ModelReply(TypedDict):
    """The design model in force and where it came from."""

    model: ArxModel
    source: str


class Command(Generic[R_co]):
    """Base of the loop's commands (``R_co``: the reply type).

    ``urgent`` commands (the e-stop) are executed first at every tick boundary, outside the
    boundary's bound.
    """

    __slots__ = ()
    urgent: ClassVar[bool] = False


def check_ramp_s(name: str, value: object) -> float:
    """A duration in [0, 60] s (``start_ramp_s``, ``reference_blend_s``), as a float.

    Raises
    ------
    ValueError
        Naming ``name`` and the bounds.
    """
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and 0.0 <= value <= 60.0)
    ):
        raise ValueError(f"{name} must be in [0, 60] s (got {value!r})")
    return float(value)


# -- run control --------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Start(Command[RunReply]):
    """Start a run, bumpless (the law from the command applied, the reference ramped in)."""


@dataclass(frozen=True, slots=True)
class Stop(Command[RunReply]):
    """Stop the run: the safe state for a stop."""


@dataclass(frozen=True, slots=True)
class Reset(Command[RunReply]):
    """Stop any run, plant and controller to rest, clear alarms; stays stopped."""


@dataclass(frozen=True, slots=True)
class EStop(Command[RunReply]):
    """E-stop: the e-stop's safe state at once, an alarm, the run ends.

    Attributes
    ----------
    request : int
        The number of the shared-memory e-stop request this acknowledges (the process
        transport increments the counter first; the loop applied it at the first boundary
        after); 0: none, the command itself is the e-stop.
    """

    urgent: ClassVar[bool] = True
    request: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.request, bool) or not isinstance(self.request, int) or self.request < 0:
            raise ValueError(f"request must be an integer >= 0 (got {self.request!r})")


# -- settings -----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SetController(Command[ControllerReply]):
    """Switch to a whole configuration, of any kind (bumpless).

    Attributes
    ----------
    config : ConfigBase
        The configuration (validated when it was made).
    preset : str or None
        The preset it comes from (shown in the status).
    confirm_paper : bool
        Allow the paper's mode on a plant that is not simulated.
    """

    config: ConfigBase
    preset: str | None = None
    confirm_paper: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.config, ConfigBase):
            raise TypeError(f"config must be a controller configuration (got {self.config!r})")


@dataclass(frozen=True, slots=True)
class PatchController(Command[ControllerReply]):
    """Change some fields of the configuration in force (``type``: of another kind).

    The fields are checked against the kind in force at the boundary (a ``GainError`` naming
    the field and its bounds; nothing changes). ``kind`` is taken as ``type``.
    """

    changes: Mapping[str, Any]
    confirm_paper: bool = False

    def __post_init__(self) -> None:
        ch = dict(self.changes)
        if "kind" in ch:
            ch["type"] = ch.pop("kind")
        object.__setattr__(self, "changes", ch)


#: The fields of :class:`SetSafety`.
_SAFETY_FIELDS = ("estop", "ramp_s", "start_ramp_s")


@dataclass(frozen=True, slots=True)
class SetSafety(Command[dict[str, Any]]):
    """Change ``estop`` (mode), ``ramp_s`` (s) and/or ``start_ramp_s`` (s); the reply is the
    ``/api/safety`` body. The mode and ``ramp_s`` are checked by the safe policy at the
    boundary (a ValueError naming the field)."""

    changes: Mapping[str, Any]

    def __post_init__(self) -> None:
        ch = dict(self.changes)
        unknown = sorted(set(ch) - set(_SAFETY_FIELDS))
        if unknown:
            raise ValueError(
                f"{unknown[0]} is not a safety field (one of {', '.join(_SAFETY_FIELDS)})"
            )
        if "start_ramp_s" in ch:
            check_ramp_s("start_ramp_s", ch["start_ramp_s"])
        object.__setattr__(self, "changes", ch)


@dataclass(frozen=True, slots=True)
class SetReference(Command[ReferenceReply]):
    """Switch the reference, on the run's clock (blended in during a run)."""

    reference: Reference

    def __post_init__(self) -> None:
        if not isinstance(self.reference, Reference):
            raise TypeError(f"reference must be a Reference (got {self.reference!r})")


@dataclass(frozen=True, slots=True)
class SetLoad(Command[LoadReply]):
    """Load step to ``mass_kg`` (kg), effective at the next tick (a plant may narrow the range
    at the boundary; the same ValueError)."""

    mass_kg: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "mass_kg", check_load(self.mass_kg))


@dataclass(frozen=True, slots=True)
class SetModel(Command[ModelReply]):
    """Switch the controller's design model (ValueError at the boundary if the law cannot
    use it)."""

    model: ArxModel
    source: str = "custom"

    def __post_init__(self) -> None:
        if not isinstance(self.model, ArxModel):
            raise TypeError(f"model must be an ArxModel (got {self.model!r})")
        if not isinstance(self.source, str):
            raise ValueError(f"source must be a string (got {self.source!r})")


@dataclass(frozen=True, slots=True)
class SetOpenLoop(Command["OpenLoopHandle | None"]):
    """Drive the plant open loop with ``u_sequence`` (V, one value per tick), then hold;
    ``None`` cancels a running sequence (the run stops).

    Raises
    ------
    ValueError
        The sequence is empty, or a value is non-finite or beyond +/-U_MAX_V.
    """

    u_sequence: tuple[float, ...] | None
    label: str = "open_loop"

    def __post_init__(self) -> None:
        if self.u_sequence is None:
            return
        seq = tuple(float(u) for u in self.u_sequence)
        if not seq:
            raise ValueError("u_sequence must hold at least one value")
        for i, u in enumerate(seq):
            if not math.isfinite(u) or abs(u) > U_MAX_V:
                raise ValueError(f"u_sequence[{i}] must be finite within +/-{U_MAX_V} V (got {u})")
        object.__setattr__(self, "u_sequence", seq)


@dataclass(frozen=True, slots=True)
class RunStage(Command[StageHandle]):
    """Run one commissioning stage's driver (:class:`pam_control.commissioning.stages.StageSpec`,
    as its ``to_dict`` data) in place of the controller, as a run of its own labelled
    ``label:name``; from rest only (409 while a run is in progress). The driver goes through the
    same guarded tick as the law; a closed-loop stage also through the live guard. It ends when
    the driver finishes, or at a stop, an e-stop, a trip or a :class:`CancelStage`; the loop
    then holds the stage's hold command (the window's bias).

    Raises
    ------
    ValueError
        A field of the stage that does not hold (named).
    """

    spec: Mapping[str, Any]
    label: str = "commission"
    #: May the stage start from the safe state? Only a sequence's first stage: a later one
    #: finds the loop holding the last stage's bias ("stopped"), and "safe" then means an
    #: e-stop or a trip since -- the stage is refused, nothing moves.
    from_safe: bool = True

    def __post_init__(self) -> None:
        from pam_control.commissioning.stages import StageSpec

        if not isinstance(self.spec, Mapping):
            raise ValueError(f"spec must be an object (got {type(self.spec).__name__})")
        StageSpec.from_dict(self.spec)  # its checks, by name
        if not isinstance(self.label, str) or not 0 < len(self.label) <= 40:
            raise ValueError(f"label must be a string of 1 to 40 characters (got {self.label!r})")
        if not isinstance(self.from_safe, bool):
            raise ValueError(f"from_safe must be true or false (got {self.from_safe!r})")
        object.__setattr__(self, "spec", dict(self.spec))


@dataclass(frozen=True, slots=True)
class CancelStage(Command[bool]):
    """Stop the commissioning stage in progress at this boundary: the run ends (``stop``,
    ``reason``) and the loop holds the stage's hold command (the window's bias); the reply says
    whether a stage was running."""

    reason: str = "cancelled"

    def __post_init__(self) -> None:
        if not isinstance(self.reason, str) or len(self.reason) > 200:
            raise ValueError("reason must be a string of at most 200 characters")


@dataclass(frozen=True, slots=True)
class StartExperiment(Command[dict[str, Any]]):
    """Start an experiment (:class:`pam_control.scenario.Experiment`'s body) as a new run.

    Parsed and checked against the loop's plant and trip limit where the loop runs, before
    anything is applied (an ``ExperimentError`` naming the entry); the reply is the
    experiment's status. ``user_presets`` holds the user preset the body names, resolved by
    the caller (the loop reads no file).
    """

    body: Mapping[str, Any]
    user_presets: Mapping[str, ConfigBase] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.body, Mapping):
            raise ValueError(f"body must be an object (got {type(self.body).__name__})")
        object.__setattr__(self, "body", dict(self.body))
        object.__setattr__(self, "user_presets", dict(self.user_presets or {}))


# -- events and alarms --------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Emit(Command[dict[str, Any]]):
    """Emit an event of ``kind`` with ``fields`` at the boundary's tick (an extension's event,
    e.g. ``identify``); the reply is the event."""

    kind: str
    fields: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or not self.kind:
            raise ValueError(f"kind must be a non-empty string (got {self.kind!r})")
        object.__setattr__(self, "fields", dict(self.fields))


#: The longest note (characters) an ``annotation`` event holds.
ANNOTATION_MAX_CHARS = 500


def check_annotation_text(text: object) -> str:
    """``text`` if it is a note (1 to :data:`ANNOTATION_MAX_CHARS` characters, not all blank);
    else ValueError naming ``text``."""
    if not isinstance(text, str):
        raise ValueError(f"text: a string of 1 to {ANNOTATION_MAX_CHARS} characters")
    if not text.strip() or len(text) > ANNOTATION_MAX_CHARS:
        raise ValueError(
            f"text: 1 to {ANNOTATION_MAX_CHARS} characters, not all blank (got {len(text)})"
        )
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("text: not valid Unicode (a lone surrogate)") from None
    return text


def _check_k(value: object) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 2**62:
        raise ValueError(f"k: an integer tick in [0, 2^62] (got {value!r})")
    return value


@dataclass(frozen=True, slots=True)
class Annotate(Command[dict[str, Any]]):
    """A note in the run in progress: an ``annotation`` event at tick ``k`` (None: the
    boundary's tick) with ``text``; the reply is the event.

    ``k`` must lie in the run, from its start tick to the boundary's tick (a note is about
    what has happened); the loop refuses it otherwise (ValueError naming ``k``), and when no
    run is in progress. The event's ``k`` is the noted tick, its ``t`` that tick's run time;
    ``noted_k`` the boundary it was made at.
    """

    text: str
    k: int | None = None

    def __post_init__(self) -> None:
        check_annotation_text(self.text)
        _check_k(self.k)


@dataclass(frozen=True, slots=True)
class RaiseAlarm(Command[None]):
    """Raise an alarm from ``source``; with ``update``, an active alarm of that source is
    updated in place instead (its ``reason``, ``updates``, ``updated_k``): the recorder's
    loss count follows its growth instead of piling up alarms."""

    source: str
    reason: str
    update: bool = False

    def __post_init__(self) -> None:
        for name in ("source", "reason"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be a string (got {getattr(self, name)!r})")


# -- requests to the loop process's run recorder --------------------------------------------------
class StoreRequest(Generic[R_co]):
    """Base of the requests to the run recorder of the loop process (``R_co``: the reply type).

    Not loop commands: the recorder answers them (a database write), not the loop at a tick
    boundary; they cross the same codec.
    """

    __slots__ = ()


def _check_id(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0 (got {value!r})")
    return value


@dataclass(frozen=True, slots=True)
class DeleteRun(StoreRequest[Any]):
    """Delete run ``run_id`` (its database id)."""

    run_id: int

    def __post_init__(self) -> None:
        _check_id("run_id", self.run_id)


@dataclass(frozen=True, slots=True)
class SetRunSummary(StoreRequest[None]):
    """Store ``summary`` on run ``run_id`` (its database id)."""

    run_id: int
    summary: Mapping[str, Any]

    def __post_init__(self) -> None:
        _check_id("run_id", self.run_id)
        object.__setattr__(self, "summary", dict(self.summary))


@dataclass(frozen=True, slots=True)
class SetRunMeta(StoreRequest[Any]):
    """Change ``label`` / ``notes`` of run ``run_id`` (its database id)."""

    run_id: int
    changes: Mapping[str, str | None]

    def __post_init__(self) -> None:
        _check_id("run_id", self.run_id)
        object.__setattr__(self, "changes", dict(self.changes))


@dataclass(frozen=True, slots=True)
class SetMetaOfRun(StoreRequest[Any]):
    """Change ``label`` / ``notes`` of the loop's run ``svc_run`` (its counter, not its database
    id), in order after its start: never waits for the id."""

    svc_run: int
    changes: Mapping[str, str | None]

    def __post_init__(self) -> None:
        _check_id("svc_run", self.svc_run)
        object.__setattr__(self, "changes", dict(self.changes))


@dataclass(frozen=True, slots=True)
class FlushRecorder(StoreRequest[bool]):
    """Wait until the recorder has written everything the loop emitted so far (s)."""

    timeout_s: float = 5.0

    def __post_init__(self) -> None:
        t = self.timeout_s
        if isinstance(t, bool) or not isinstance(t, int | float) or not 0.0 < t <= 600.0:
            raise ValueError(f"timeout_s must be in (0, 600] s (got {t!r})")


@dataclass(frozen=True, slots=True)
class AddAnnotation(StoreRequest[Any]):
    """Add a note to a recorded run (not the one being recorded): an ``annotation`` event.

    Where: ``run_id`` with ``t`` (run time, s, from the run's first tick) or ``k`` (a tick of
    the run); or ``k`` alone: the newest recorded run whose ticks hold it. ``by`` is who
    (``{"role", "session", "name"}``). The reply is the stored event with its ``run_id``; a
    ValueError names the field (``run_id``, ``t``, ``k``) when there is no such run or the time
    lies outside it.
    """

    text: str
    run_id: int | None = None
    t: float | None = None
    k: int | None = None
    by: Mapping[str, str] | None = None

    def __post_init__(self) -> None:
        check_annotation_text(self.text)
        if self.run_id is not None:
            _check_id("run_id", self.run_id)
        _check_k(self.k)
        t = self.t
        if t is not None and (
            isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t)
        ):
            raise ValueError(f"t: a finite run time in s (got {t!r})")
        if self.run_id is None and self.k is None:
            raise ValueError("run_id: give run_id (with t or k) or k")
        if self.t is not None and self.k is not None:
            raise ValueError("t: give t or k, not both")
        if self.by is not None:
            object.__setattr__(self, "by", dict(self.by))


#: Every recorder request type, by its wire name.
STORE_REQUESTS: dict[str, type[StoreRequest[Any]]] = {
    c.__name__: c
    for c in (DeleteRun, SetRunSummary, SetRunMeta, SetMetaOfRun, FlushRecorder, AddAnnotation)
}

#: Every command type, by its wire name (the codec's registry; a test checks it is complete).
COMMANDS: dict[str, type[Command[Any]]] = {
    c.__name__: c
    for c in (
        Start,
        Stop,
        Reset,
        EStop,
        SetController,
        PatchController,
        SetSafety,
        SetReference,
        SetLoad,
        SetModel,
        SetOpenLoop,
        StartExperiment,
        Emit,
        Annotate,
        RaiseAlarm,
        RunStage,
        CancelStage,
    )
}
