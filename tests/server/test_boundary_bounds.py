"""Bounded work at a tick boundary (issue 19, item 2), deterministic: manual ticks, k counts.

The loop service with ``timing="manual"`` and ``step()``; the boundary's time budget is read on
``_clock_ns``, which these tests replace by a fake clock (one that never moves: only the count
bounds apply; or one that moves 400 us at each reading: the budget cuts after three items), so
every figure below is exact. What it checks: e-stops first, the commands and an experiment's
events at one boundary bounded in count and in time, the rest carried in order to the following
ticks and recorded as late (``scheduled_k``, ``late_ticks``), and the hardware law's gain change
no longer redesigning its observer (the same design, so the same ticks).
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from pam_control.controllers import HardwareConfig, make_controller, preset
from pam_control.controllers import hardware as hw
from pam_control.experiments import make_plant
from pam_control.loop import tick
from pam_control.references import Reference
from pam_control.scenario import EVENTS_PER_TICK_MAX, Event, Experiment
from server.loop.core import (
    BOUNDARY_BUDGET_NS,
    BOUNDARY_MAX_COMMANDS,
    BOUNDARY_MAX_EVENTS,
    LoopService,
)
from server.port.commands import PatchController


def _service() -> LoopService:
    svc = LoopService(
        make_plant("twin", seed=0),
        make_controller(preset("hardware").config),
        Reference("constant", 0.0),
        timing="manual",
    )
    svc.step(5)
    return svc


def _still_clock() -> Callable[[], int]:
    """A clock that never moves: only the count bounds cut a boundary."""
    return lambda: 0


def _clock_moving(step_ns: int) -> Callable[[], int]:
    """A clock that moves ``step_ns`` at each reading (ns)."""
    it: Iterator[int] = iter(range(0, 1 << 62, step_ns))
    return lambda: next(it)


def _run_experiment(svc: LoopService, exp: Experiment) -> None:
    async def go() -> None:
        await svc.apply(lambda s: s._do_experiment(exp, {"events": []}))

    asyncio.run(go())


def _lam_events(n: int, k: int) -> tuple[Event, ...]:
    """``n`` controller events at run tick ``k``, lam 1, 2, ... (each a real change)."""
    return tuple(Event(k, "controller", {"lam": float(i + 1)}) for i in range(n))


def _experiment(events: tuple[Event, ...]) -> Experiment:
    return Experiment(
        controller=preset("hardware").config,
        reference=Reference("constant", 0.0),
        duration_s=1.0,
        events=events,
        preset="hardware",
        start_ramp_s=0.0,
    )


def test_the_bounds_are_what_one_tick_may_hold() -> None:
    assert BOUNDARY_MAX_EVENTS == EVENTS_PER_TICK_MAX == 16
    assert BOUNDARY_MAX_COMMANDS == 16
    assert BOUNDARY_BUDGET_NS == 1_000_000  # a fifth of the 5 ms period


def test_events_beyond_the_count_bound_are_carried_in_order_and_recorded_late() -> None:
    svc = _service()
    svc._clock_ns = _still_clock()
    # 40 events at one tick: more than the parser lets through (the loop's bound is tested
    # here, so the Experiment is built directly).
    _run_experiment(svc, _experiment(_lam_events(40, 5)))
    k0 = svc._exp.k_start if svc._exp is not None else -1
    svc.drain()
    svc.step(5)
    assert svc.controller.config.lam == 12.0  # nothing before run tick 5
    svc.step(1)
    assert svc.controller.config.lam == 16.0  # the first 16, in order
    svc.step(2)
    assert svc.controller.config.lam == 40.0
    st = svc.experiment_status()
    assert st is not None
    applied = [e["applied_k"] for e in st["events"]]
    assert applied == [5] * 16 + [6] * 16 + [7] * 8
    assert [e["late_ticks"] for e in st["events"]] == [0] * 16 + [1] * 16 + [2] * 8
    assert st["events_late"] == 24
    evs = [e for e in svc.drain() if isinstance(e, dict) and e["kind"] == "controller"]
    assert [e["controller"]["lam"] for e in evs] == [float(i + 1) for i in range(40)]
    assert [e["k"] - k0 for e in evs] == applied
    assert [e.get("scheduled_k") for e in evs] == [None] * 16 + [k0 + 5] * 24
    fig = svc.boundary_figures()
    assert fig["items_max"] == 16 and fig["cut"] == 2 and fig["events_late"] == 24


def test_the_time_budget_cuts_a_boundary_and_the_rest_follows_in_order() -> None:
    svc = _service()
    _run_experiment(svc, _experiment(_lam_events(10, 5)))
    # 400 us at each reading of the clock: the boundary's start, then one reading before each
    # further event; 0.4 and 0.8 ms are within the 1 ms budget, 1.2 ms is not: three a tick.
    svc._clock_ns = _clock_moving(400_000)
    svc.step(9)
    st = svc.experiment_status()
    assert st is not None
    assert [e["applied_k"] for e in st["events"]] == [5, 5, 5, 6, 6, 6, 7, 7, 7, 8]
    assert svc.controller.config.lam == 10.0
    assert svc.boundary_figures()["cut"] == 3


def test_an_estop_is_applied_first_and_ends_the_schedule() -> None:
    svc = _service()
    svc._clock_ns = _still_clock()
    _run_experiment(svc, _experiment(_lam_events(16, 5) + _lam_events(16, 6)))
    svc.step(5)
    seen: list[str] = []

    async def go() -> None:
        loop = asyncio.get_running_loop()
        futs = []
        for _ in range(3):  # ordinary commands queued before the e-stop
            fut = loop.create_future()
            svc._cmds.append((lambda s: seen.append(s.state), fut))
            futs.append(fut)
        efut = loop.create_future()
        svc._urgent.append((lambda s: s._do_estop(), efut))
        svc.step(1)
        assert (await efut).k == svc.k - 1
        for f in futs:
            await f

    asyncio.run(go())
    assert seen == ["safe", "safe", "safe"]  # the e-stop ran before every other command
    st = svc.experiment_status()
    assert st is not None and st["ended"] == "estop"
    assert all(e["applied_k"] is None for e in st["events"])  # none applied after the e-stop
    assert svc.state == "safe" and svc.controller.config.lam == 12.0


def test_commands_beyond_the_count_bound_wait_for_the_next_boundary_in_order() -> None:
    svc = _service()
    svc._clock_ns = _still_clock()
    done: list[tuple[int, int]] = []

    async def go() -> None:
        loop = asyncio.get_running_loop()
        futs = []
        for i in range(40):
            fut = loop.create_future()
            svc._cmds.append((lambda s, i=i: done.append((i, s.k)), fut))
            futs.append(fut)
        k0 = svc.k
        svc.step(3)
        ks = [(await f).k - k0 for f in futs]
        assert ks == [0] * 16 + [1] * 16 + [2] * 8

    asyncio.run(go())
    assert [i for i, _k in done] == list(range(40))
    assert svc.boundary_figures()["items_max"] == 16


def test_apply_in_manual_timing_still_applies_at_once() -> None:
    svc = _service()

    async def go() -> None:
        for lam in (3.0, 4.0, 5.0):
            k = svc.k
            applied = await svc.send(PatchController({"lam": lam}))
            assert applied.k == k and svc.controller.config.lam == lam

    asyncio.run(go())


def test_a_gain_change_of_the_hardware_law_keeps_its_observer_design(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cfg = HardwareConfig()
    ctrl = make_controller(cfg)
    before = ctrl.design  # type: ignore[attr-defined]

    def no_design(*_a: Any) -> Any:
        raise AssertionError("the observer was designed again for a gain change")

    monkeypatch.setattr(hw, "design_observer", no_design)
    for lam in (10.0, 11.0, 12.0, 10.0):
        ctrl.configure(dataclasses.replace(cfg, lam=lam))  # type: ignore[attr-defined]
        assert ctrl.design is before  # type: ignore[attr-defined]


def test_a_cached_design_gives_the_same_ticks_as_a_fresh_one() -> None:
    """Cross-check: a law patched live (cached design) and one designed from scratch."""
    cfg = HardwareConfig()
    new = dataclasses.replace(cfg, lam=10.0, noise_deg=0.07)
    fresh = hw.design_observer(hw.PAPER_MODEL, new.noise_deg, new.dist_rate, new.model_rate)
    patched = make_controller(cfg)
    patched.configure(dataclasses.replace(cfg, noise_deg=0.07))  # type: ignore[attr-defined]
    patched.configure(new)  # type: ignore[attr-defined]
    assert patched.design == fresh  # type: ignore[attr-defined]
    direct = make_controller(new)
    ref = Reference("pure_sine", 20.0, 0.5)
    out = []
    for c in (patched, direct):
        c.reset()
        plant = make_plant("twin", seed=3)
        out.append([tick(k, plant, c, ref).u for k in range(400)])
    assert out[0] == out[1]  # bit for bit
