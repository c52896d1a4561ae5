"""The loop's events: each kind's fields match its type in server.port.events, and the wire is
pinned.

A short in-process run with manual timing (no wall clock) goes through every kind the loop
makes -- reference, load, controller, safety, model, run (start, end, reset, shutdown), alarm
(raise, clear), open_loop (start, end, abort) -- and the events the WebSocket client receives are
checked against their TypedDict: the required keys present, no key beyond the optional ones,
each value of its declared type. The keys' order on the wire is pinned separately.
"""

from __future__ import annotations

import asyncio
import json
import types
import typing
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import pytest

from pam_control.controllers import SlidingModeController
from pam_control.model import PAPER_MODEL
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from server.loop.core import LoopService, OpenLoopAbortedError
from server.loop.hub import Hub
from server.port.commands import (
    EStop,
    Reset,
    SetController,
    SetLoad,
    SetModel,
    SetOpenLoop,
    SetReference,
    SetSafety,
    Start,
)
from server.port.events import EVENT_TYPES, EventStamp, LoopEvent, RunSettings


class FaultyArx(ArxPlant):
    """The ARX plant with a settable ``fault``."""

    fault: str | None = None


class Recorder:
    """A listener: what the run recorder receives."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []

    def on_samples(self, samples: list[Any]) -> None:
        pass

    def on_event(self, event: Any) -> None:
        self.events.append(dict(event))


def run_every_kind() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The events of a short run, as the WebSocket sends them and as the recorder gets them."""

    async def main() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        plant = FaultyArx()
        svc = LoopService(
            plant, SlidingModeController(), Reference("constant", 5.0), timing="manual"
        )
        hub = Hub(svc, frame_hz=40.0, queue_s=10.0)
        rec = Recorder()
        svc.add_listener(rec)
        q = hub.connect({"k": 0})

        def tick(n: int = 5) -> None:
            svc.step(n)
            hub.pump()

        await svc.send(SetReference(Reference("constant", 10.0)))
        await svc.send(SetLoad(2.0))
        await svc.send(SetController(svc.controller.config))
        await svc.send(SetSafety({"ramp_s": 1.0}))
        await svc.send(SetModel(PAPER_MODEL, "paper"))
        tick()
        await svc.send(Start())
        tick()
        await svc.send(EStop())  # the run ends (estop), an alarm is raised
        tick()
        await svc.send(Start())  # the alarm is cleared, a run starts
        tick()
        plant.fault = "link stale"
        tick()  # a trip: the run ends, an alarm
        plant.fault = None
        await svc.send(Reset())  # run reset; the load back to its initial 0 kg (reason "reset")
        tick()
        applied = await svc.send(SetOpenLoop((0.1, 0.2, 0.3), label="steps"))
        tick()  # the sequence ends: open_loop end, the run stops
        assert applied.value is not None
        await applied.value.done
        applied = await svc.send(SetOpenLoop((0.1,) * 100))
        tick()
        await svc.send(SetOpenLoop(None))  # cancelled: open_loop abort, the run stops
        with pytest.raises(OpenLoopAbortedError):
            await applied.value.done
        await svc.send(Start())
        tick()
        await svc.shutdown()  # the run ends with shutdown
        hub.pump()
        wire = []
        while (msg := q.pop()) is not None:
            m = json.loads(msg)
            if m["type"] == "event":
                del m["type"]
                wire.append(m)
        return wire, rec.events

    return asyncio.run(main())


@pytest.fixture(scope="module")
def events() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    return run_every_kind()


def conforms(value: Any, tp: Any) -> bool:
    """``value`` (decoded JSON) is of type ``tp`` (as far as JSON can tell: an int is a float)."""
    origin = get_origin(tp)
    if tp is Any or tp is object:
        return True
    if origin is Literal:
        return value in get_args(tp)
    if origin in (Union, types.UnionType):
        return any(conforms(value, a) for a in get_args(tp))
    if tp is type(None):
        return value is None
    if tp is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is list:
        (item,) = get_args(tp)
        return isinstance(value, list) and all(conforms(v, item) for v in value)
    if origin is dict:
        kt, vt = get_args(tp)
        return isinstance(value, dict) and all(
            conforms(k, kt) and conforms(v, vt) for k, v in value.items()
        )
    return isinstance(value, tp)


def check_event(ev: dict[str, Any]) -> None:
    td = EVENT_TYPES[ev["kind"]]
    required: frozenset[str] = td.__required_keys__  # type: ignore[attr-defined]
    optional: frozenset[str] = td.__optional_keys__  # type: ignore[attr-defined]
    assert required <= set(ev), (ev["kind"], sorted(required - set(ev)))
    assert set(ev) <= required | optional, (ev["kind"], sorted(set(ev) - required - optional))
    hints = get_type_hints(td)
    for key, value in ev.items():
        assert conforms(value, hints[key]), (ev["kind"], key, value, hints[key])


def test_the_run_makes_every_kind_but_loop(events: Any) -> None:
    wire, _ = events
    assert {e["kind"] for e in wire} == set(EVENT_TYPES) - {"loop"}  # loop: the web process's
    assert {(e["kind"], e.get("action")) for e in wire} >= {
        ("run", "start"),
        ("run", "estop"),
        ("run", "trip"),
        ("run", "reset"),
        ("run", "stop"),
        ("run", "shutdown"),
        ("alarm", "raise"),
        ("alarm", "clear"),
        ("open_loop", "start"),
        ("open_loop", "end"),
        ("open_loop", "abort"),
    }
    assert any(e["kind"] == "load" and e.get("reason") == "reset" for e in wire)


def test_every_event_on_the_wire_and_to_the_recorder_matches_its_type(events: Any) -> None:
    wire, recorded = events
    assert wire == recorded  # the recorder gets what the clients get
    for ev in wire:
        check_event(ev)


def test_the_checker_catches_a_missing_an_extra_and_a_mistyped_key() -> None:
    ok = {"kind": "load", "k": 1, "t": 0.005, "wall_time": 1.0, "mass_kg": 1, "previous_kg": 0.0}
    check_event(ok)
    for bad in (
        {k: v for k, v in ok.items() if k != "previous_kg"},
        {**ok, "mass": 1.0},
        {**ok, "mass_kg": "1"},
    ):
        with pytest.raises(AssertionError):
            check_event(bad)


def test_a_loop_event_matches_its_type() -> None:
    down: LoopEvent = {
        "kind": "loop",
        "action": "down",
        "alive": False,
        "reason": "loop process exited with code -9",
        "exitcode": -9,
        "k": 10,
        "t": 0.05,
        "wall_time": 1.0,
    }
    check_event(dict(down))


def test_the_stamp_and_the_run_settings_are_each_kinds_prefix() -> None:
    stamp = set(EventStamp.__required_keys__)
    for td in EVENT_TYPES.values():
        assert stamp | {"kind"} <= td.__required_keys__  # type: ignore[attr-defined]
    run = EVENT_TYPES["run"]
    assert set(RunSettings.__required_keys__) <= run.__optional_keys__  # type: ignore[attr-defined]
    assert typing.get_type_hints(RunSettings).items() <= typing.get_type_hints(run).items()


#: The keys of each event shape on the wire, in order (what the server sent before the types).
WIRE_ORDER = {
    ("reference", None): ["reference"],
    ("load", None): ["mass_kg", "previous_kg"],
    ("load", "reset"): ["mass_kg", "previous_kg", "reason"],
    ("controller", None): ["controller", "changed", "preset"],
    ("safety", None): ["estop", "ramp_s", "start_ramp_s", "per_cause", "changed"],
    ("model", None): ["model"],
    ("run", "start"): ["action", "run_id", "starts_run", "ends_run", "open_loop", "plant",
                       "simulated", "controller", "preset", "model", "reference", "load_kg"],
    ("run", "start+label"): ["action", "run_id", "starts_run", "ends_run", "open_loop", "plant",
                             "simulated", "controller", "preset", "model", "reference",
                             "load_kg", "label"],
    ("run", "end"): ["action", "run_id", "starts_run", "ends_run", "reason", "ticks",
                     "ticks_skipped"],
    ("run", "reset"): ["action", "run_id", "starts_run", "ends_run"],
    ("alarm", "raise"): ["action", "alarm_id", "source", "reason"],
    ("alarm", "clear"): ["action", "alarm_ids", "reason"],
    ("open_loop", "start"): ["action", "n", "label"],
    ("open_loop", "end"): ["action", "n"],
    ("open_loop", "abort"): ["action", "reason", "ticks_done"],
}  # fmt: skip


def _shape(ev: dict[str, Any]) -> tuple[str, str | None]:
    kind, action = ev["kind"], ev.get("action")
    if kind == "load":
        return kind, ev.get("reason")
    if kind == "run" and action == "start":
        return kind, "start+label" if "label" in ev else "start"
    if kind == "run" and action != "reset":
        return kind, "end"
    return kind, action


def test_the_wire_form_keeps_its_keys_in_order(events: Any) -> None:
    wire, _ = events
    seen = set()
    for ev in wire:
        shape = _shape(ev)
        seen.add(shape)
        assert list(ev) == ["kind", "k", "t", "wall_time", *WIRE_ORDER[shape]], shape
    assert seen == set(WIRE_ORDER)
