"""The loop's commands as data: one type per command, one codec, one place that executes them.

- every command type crosses the codec and comes back equal (and the examples cover them all);
- the codec's registry is exactly the command types, the core executes each of them, and no
  port forwards by ``__getattr__``;
- the loop in this process and the loop in its own process answer a scripted session (start, a
  gain change, a load, a reference, an e-stop, a reset) with equal replies and statuses;
- a command checks itself when it is made: the error names the field and its bounds.
"""

from __future__ import annotations

import asyncio
import dataclasses
import inspect
import json
from collections.abc import Callable
from typing import Any

import pytest
from conftest import AppClient

from pam_control.commissioning.drivers import Window
from pam_control.commissioning.stages import StageReference, StageSpec
from pam_control.controllers import config_from_dict
from pam_control.model import PAPER_MODEL
from pam_control.references import Reference
from server.loop.core import LoopService
from server.loop.wire import WIRE_COMMANDS, decode_command, encode_command
from server.port import commands as loop_commands
from server.port.commands import (
    COMMANDS,
    STORE_REQUESTS,
    AddAnnotation,
    Annotate,
    CancelStage,
    Command,
    DeleteRun,
    Emit,
    EStop,
    FlushRecorder,
    PatchController,
    RaiseAlarm,
    Reset,
    RunStage,
    SetController,
    SetLoad,
    SetMetaOfRun,
    SetModel,
    SetOpenLoop,
    SetReference,
    SetRunMeta,
    SetRunSummary,
    SetSafety,
    Start,
    StartExperiment,
    Stop,
    StoreRequest,
)
from server.port.port import LoopPort, LoopStatus

#: One instance of every command type, with every kind of field it carries.
EXAMPLES: list[Command[Any]] = [
    Start(),
    Stop(),
    Reset(),
    EStop(),
    EStop(request=3),
    SetController(config_from_dict({"type": "smc", "k_sw": 0.5}), preset="x", confirm_paper=True),
    PatchController({"kind": "asmc", "alpha": 0.2}, confirm_paper=False),
    SetSafety({"estop": "vent", "ramp_s": 1.5, "start_ramp_s": 0.0}),
    SetReference(Reference("pure_sine", 10.0, 0.5)),
    SetLoad(2.5),
    SetModel(PAPER_MODEL, "paper"),
    SetOpenLoop((0.5, -0.25, 0.0), label="steps"),
    SetOpenLoop(None),
    StartExperiment(
        {"controller": {"preset": "mine"}, "reference": {"kind": "constant"}, "duration_s": 1},
        {"mine": config_from_dict({"type": "smc"})},
    ),
    Emit("note", {"text": "hello", "n": [1, 2.5, None]}),
    Annotate("valve 2 hisses"),
    Annotate("here", k=120),
    RaiseAlarm("recording", "disk full", update=True),
    RunStage(
        StageSpec(
            "sensor", "sequence", StageReference(1.5), Window(1.5), 0.1, offsets_v=(0.0, 0.05)
        ).to_dict(),
        label="commission",
    ),
    CancelStage("cancelled by the operator"),
]
#: One instance of every request to the loop process's run recorder (the same codec).
REQUESTS: list[StoreRequest[Any]] = [
    DeleteRun(3),
    SetRunSummary(3, {"identify": {"a": [-1.9, 0.95]}}),
    SetRunMeta(3, {"label": "x", "notes": None}),
    SetMetaOfRun(2, {"label": "y"}),
    FlushRecorder(2.5),
    AddAnnotation(
        "slack rope", run_id=3, t=1.5, by={"role": "operator", "session": "s", "name": "A"}
    ),
    AddAnnotation("by tick", k=400),
]


def _command_types(base: type = Command) -> set[type]:
    """Every concrete command type (or ``base`` type) defined in server.port.commands."""
    return {
        c
        for c in vars(loop_commands).values()
        if inspect.isclass(c) and issubclass(c, base) and c is not base
    }


@pytest.mark.parametrize("cmd", EXAMPLES + REQUESTS, ids=lambda c: type(c).__name__)
def test_every_command_round_trips_the_codec(cmd: Command[Any] | StoreRequest[Any]) -> None:
    wire = json.loads(json.dumps(encode_command(cmd)))  # plain JSON data only
    again = decode_command(wire)
    assert type(again) is type(cmd) and again == cmd


def test_the_examples_cover_every_command_type() -> None:
    assert {type(c) for c in EXAMPLES} == _command_types()
    assert {type(c) for c in REQUESTS} == _command_types(StoreRequest)


def test_a_command_is_one_type_and_the_cores_case() -> None:
    # The codec's registry is the command types (a new type is registered, nothing else is).
    assert set(COMMANDS.values()) == _command_types()
    assert set(STORE_REQUESTS.values()) == _command_types(StoreRequest)
    assert set(WIRE_COMMANDS.values()) == _command_types() | _command_types(StoreRequest)
    assert all(name == cls.__name__ for name, cls in WIRE_COMMANDS.items())
    # Nothing forwards by attribute name.
    from server.loop.process import ProcessLoopService
    from server.loop.remote import RemoteLoopService

    for cls in (LoopService, ProcessLoopService, RemoteLoopService):
        assert "__getattr__" not in {k for c in cls.__mro__ for k in vars(c)}, cls
    # The core's one dispatch has a case for each type (the fallthrough names "not a loop
    # command"; a command of a known type refused by the state it meets says something else).
    src = inspect.getsource(LoopService._execute_command)
    for cls in _command_types():
        assert f"case {cls.__name__}(" in src, cls.__name__


def test_a_command_that_is_not_one_is_refused_by_the_codec_and_the_core() -> None:
    with pytest.raises(TypeError, match="not a loop command"):
        encode_command(lambda s: s)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a loop command"):
        decode_command({"cmd": "Shutdown", "f": {}})
    from server.loop.build import build_service
    from server.rig.plants import make_live_plant
    from server.settings import Settings

    settings = Settings(plant="arx", timing="manual", record=False)
    svc = build_service(settings, make_live_plant(settings))

    @dataclasses.dataclass(frozen=True)
    class Unknown(Command[None]):
        pass

    with pytest.raises(TypeError, match="Unknown is not a loop command"):
        svc.execute(Unknown())


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: SetLoad(25.0), r"mass_kg must be in \[0, 20.0\] kg"),
        (lambda: SetLoad(float("nan")), r"mass_kg must be in"),
        (lambda: SetOpenLoop(()), "u_sequence must hold at least one value"),
        (lambda: SetOpenLoop((0.0, 9.0)), r"u_sequence\[1\] must be finite within"),
        (lambda: SetSafety({"start_ramp_s": 61}), r"start_ramp_s must be in \[0, 60\] s"),
        (lambda: SetSafety({"colour": "red"}), "colour is not a safety field"),
        (lambda: EStop(request=-1), "request must be an integer >= 0"),
        (lambda: Emit(""), "kind must be a non-empty string"),
    ],
)
def test_a_command_checks_itself_naming_the_field_and_its_bounds(
    make: Callable[[], Command[Any]], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        make()


def test_a_command_is_frozen_and_keeps_no_caller_state() -> None:
    changes = {"kind": "smc", "k_sw": 0.4}
    cmd = PatchController(changes)
    changes["k_sw"] = 9.0  # the caller's dict is not the command's
    assert cmd.changes == {"type": "smc", "k_sw": 0.4}
    with pytest.raises(dataclasses.FrozenInstanceError):
        cmd.confirm_paper = True  # type: ignore[misc]


# -- the two ports, the same answers -------------------------------------------------------------
#: The scripted session: (command, ticks run after it).
SESSION: list[tuple[Command[Any], int]] = [
    (Start(), 20),
    (PatchController({"alpha": 0.2}), 10),
    (SetLoad(2.0), 10),
    (SetLoad(2.0), 1),  # the load in force again: nothing changes
    (SetReference(Reference("constant", 5.0)), 10),
    (SetSafety({"ramp_s": 1.0}), 5),
    (EStop(), 5),
    (EStop(), 2),  # in the safe state already
    (Reset(), 3),
    (SetController(config_from_dict({"type": "smc"})), 3),
    (Start(), 5),
    (Stop(), 2),
]


def _play(ac: AppClient) -> tuple[list[Any], list[LoopStatus]]:
    portal = ac.client.portal
    assert portal is not None
    port: LoopPort = ac.service
    replies: list[Any] = []
    statuses: list[LoopStatus] = []
    for cmd, ticks in SESSION:
        replies.append(portal.call(port.send, cmd))
        ac.step(ticks)
        if hasattr(port, "sync"):
            port.sync()  # the loop process's status after the ticks has reached this side
        statuses.append(port.status())
    return replies, statuses


def _timeless(st: LoopStatus) -> LoopStatus:
    """The snapshot without the wall clock (when each alarm was raised)."""
    alarms = tuple({k: v for k, v in a.items() if k != "wall_time"} for a in st.alarms)
    return dataclasses.replace(st, alarms=alarms)


def test_the_process_port_answers_as_the_loop_in_this_process(
    app_client_factory: Callable[..., AppClient],
) -> None:
    settings = {"controller": "asmc", "start_ramp_s": 0.0}
    here = app_client_factory(**settings)
    there = app_client_factory(loop_process=True, **settings)
    assert type(here.service) is not type(there.service)
    replies_here, status_here = _play(here)
    replies_there, status_there = _play(there)
    for (cmd, _), a, b in zip(SESSION, replies_here, replies_there, strict=True):
        assert a == b, type(cmd).__name__
    for (cmd, _), a, b in zip(SESSION, status_here, status_there, strict=True):
        assert _timeless(a) == _timeless(b), type(cmd).__name__
    # The replies say what changed without another read.
    k_start, start = replies_here[0]
    assert k_start == 0
    assert start == {"changed": True, "state": "running", "run_id": 1}
    assert replies_here[1].value["controller"].alpha == 0.2
    assert replies_here[3].value == {"mass_kg": 2.0, "changed": False, "simulated": True}
    assert replies_here[6].value == {"changed": True, "state": "safe", "run_id": None}
    assert status_here[6].state == "safe" and status_here[6].alarms[-1]["source"] == "estop"


def test_a_send_from_another_thread_is_the_estop_direct(
    app_client_factory: Callable[..., AppClient],
) -> None:
    ac = app_client_factory(timing="asyncio")
    port: LoopPort = ac.service
    reply = port.estop_direct(5.0)
    assert reply["state"] == "safe" and reply["changed"] is True and reply["run_id"] is None
    assert port.status().alarms[-1]["source"] == "estop"
    assert asyncio.iscoroutinefunction(port.send)
