"""The loop's commissioning stage (``RunStage``, ``CancelStage``): a stage driver in place of the
controller, through the loop's own tick and guards, as a run of its own.

A loop service in this process with manual ticks; each test checks the stage against an
independent account of what it must do (the command it applies, the run's events, the safe state
it leaves, the guard that trips it).
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from pam_control.commissioning.drivers import Window
from pam_control.commissioning.stages import StageReference, StageSpec
from pam_control.controllers import make_controller, preset
from pam_control.plants.registry import make_plant
from pam_control.plants.rigfaults import InvertTheta
from pam_control.references import Reference
from server.loop.core import CommandError, LoopService
from server.port.commands import CancelStage, EStop, RunStage, SetOpenLoop, StageHandle, Start


class _Listen:
    def __init__(self) -> None:
        self.samples: list[Any] = []
        self.events: list[dict[str, Any]] = []


def _service(plant: Any = None) -> LoopService:
    return LoopService(
        plant if plant is not None else make_plant("twin", seed=0),
        make_controller(preset("hardware").config),
        Reference("constant", 0.0),
        timing="manual",
    )


def _drain(svc: LoopService, out: _Listen) -> None:
    for it in svc.drain():
        if isinstance(it, dict):
            out.events.append(dict(it))
        else:
            out.samples.append(it)


def _pulses(bias: float = 0.1) -> StageSpec:
    offsets = (0.0,) * 20 + (0.1,) * 100 + (0.0,) * 100
    return StageSpec(
        "polarity", "sequence", StageReference(0.0), Window(0.0, 10.0, bias, 0.3), bias,
        offsets_v=offsets,
    )  # fmt: skip


def test_a_sequence_stage_applies_bias_plus_offsets_as_a_run_then_holds_the_bias() -> None:
    async def go() -> None:
        svc = _service()
        svc.step(10)
        spec = _pulses(0.1)
        applied = await svc.send(RunStage(spec.to_dict(), label="commission"))
        h = applied.value
        assert isinstance(h, StageHandle) and h.k_start == 10 and h.n == 220
        assert svc.stage_active == "polarity" and svc.state == "running"
        with pytest.raises(CommandError, match="commissioning stage"):
            await svc.send(SetOpenLoop((0.0,)))
        assert (await svc.send(Start())).value["changed"] is False
        svc.step(220)
        assert h.done.done()
        out = h.done.result()
        assert out["end"] == "done" and out["aborted"] is None and out["stopped"] is None
        assert out["k_start"] == 10 and out["k_end"] == 230
        assert out["u"] == [0.1 + v for v in spec.offsets_v]
        assert len(out["theta"]) == 220 and out["hold_v"] == 0.1
        assert svc.stage_active is None and svc.state == "stopped"
        listen = _Listen()
        _drain(svc, listen)
        stage_rows = [s for s in listen.samples if 10 <= s.k < 230]
        assert [s.u for s in stage_rows] == out["u"]
        assert [s.theta for s in stage_rows] == out["theta"]
        runs = [e for e in listen.events if e["kind"] == "run" and e.get("run_id") == out["run"]]
        assert [e["action"] for e in runs] == ["start", "stop"]
        assert runs[0]["label"] == "commission:polarity" and runs[0]["open_loop"] is True
        assert runs[1]["ticks"] == 220
        svc.step(30)  # held at the window's bias, not vented
        _drain(svc, listen)
        assert {s.u for s in listen.samples if s.k >= 230} == {0.1}
        assert svc.safety()["active"]["mode"] == "hold"

    asyncio.run(go())


def test_a_stage_starts_only_from_rest() -> None:
    async def go() -> None:
        svc = _service()
        await svc.send(Start())
        with pytest.raises(CommandError, match="starts from rest"):
            await svc.send(RunStage(_pulses().to_dict()))

    asyncio.run(go())


def test_estop_aborts_the_stage_at_once_into_the_estop_safe_state_from_the_bias() -> None:
    async def go() -> None:
        svc = _service()
        h = (await svc.send(RunStage(_pulses(0.1).to_dict()))).value
        svc.step(60)  # inside the pulse: u = 0.2
        await svc.send(EStop())
        out = h.done.result()
        assert out["end"] == "estop" and out["aborted"] == "e-stop"
        assert out["k_end"] == 60 and len(out["u"]) == 60
        assert svc.state == "safe" and svc.stage_active is None
        active = svc.safety()["active"]
        assert active["mode"] == "hold" and active["u_start"] == 0.1  # the bias, not 0.2
        listen = _Listen()
        svc.step(5)
        _drain(svc, listen)
        assert {s.u for s in listen.samples if s.k >= 60} == {0.1}

    asyncio.run(go())


def test_cancel_stops_the_stage_at_the_boundary_and_holds_the_bias() -> None:
    async def go() -> None:
        svc = _service()
        h = (await svc.send(RunStage(_pulses(0.1).to_dict()))).value
        svc.step(50)
        assert (await svc.send(CancelStage("cancelled by the operator"))).value is True
        out = h.done.result()
        assert out["end"] == "stop" and out["aborted"] == "cancelled by the operator"
        assert svc.state == "stopped" and svc.safety()["active"]["u_start"] == 0.1
        assert (await svc.send(CancelStage())).value is False  # nothing left to cancel

    asyncio.run(go())


def test_a_closed_loop_stage_on_a_wrong_way_rig_is_tripped_by_the_live_guard() -> None:
    # No window (as after the verified loop): only the guards stand between the joint and the
    # end stop; the loop's own trip ends the stage, the run and the driver.
    async def go() -> None:
        svc = _service(InvertTheta(make_plant("twin", seed=0)))
        spec = StageSpec(
            "verification",
            "closed_loop",
            StageReference(0.0, Reference("step", 10.0), 0.0, 0.5),
            None,
            0.0,
            controller=preset("hardware").config,
            n_ticks=4000,
        )
        h = (await svc.send(RunStage(spec.to_dict()))).value
        for _ in range(4000):
            if h.done.done():
                break
            svc.step(1)
        out = h.done.result()
        # the driver's own guard and the loop's live guard see it at the same tick; the loop trips
        assert out["end"] == "trip" and "live guard" in out["aborted"]
        assert "live guard" in out["reason"]
        assert out["k_end"] < 4000  # before its length
        assert out["k_end"] == svc.k  # the tripping tick is the stage's last
        assert len(out["u"]) == out["k_end"] - out["k_start"]
        assert svc.state == "safe"
        assert any(a["source"] == "trip" for a in svc.alarms)

    asyncio.run(go())


def test_a_stage_spec_the_loop_cannot_build_is_refused_naming_the_field() -> None:
    bad = {**_pulses().to_dict(), "n_ticks": 0, "kind": "closed_loop"}
    with pytest.raises(ValueError, match="controller"):
        RunStage(bad)
    with pytest.raises(ValueError, match="offsets_v"):
        RunStage({**_pulses().to_dict(), "offsets_v": []})


def test_after_an_estop_between_stages_no_later_stage_runs_and_the_safe_state_stays() -> None:
    # CI found it: an e-stop between two stages reached the job's listener after the job had
    # sent the next stage, which then ran from the safe state (the joint moved after an
    # E-STOP) and ended "stopped". A later stage now says it must not start from "safe".
    async def go() -> None:
        svc = _service()
        h = (await svc.send(RunStage(_pulses(0.1).to_dict(), from_safe=True))).value
        svc.step(220)
        assert h.done.done() and svc.state == "stopped"
        await svc.send(EStop())
        svc.step(5)
        assert svc.state == "safe"
        listen = _Listen()
        _drain(svc, listen)
        with pytest.raises(CommandError, match=r"safe state .*the stage is not run"):
            await svc.send(RunStage(_pulses(0.1).to_dict(), from_safe=False))
        assert (await svc.send(CancelStage("commissioning failed"))).value is False
        svc.step(40)
        _drain(svc, listen)
        assert svc.state == "safe" and svc.stage_active is None
        held = {s.u for s in listen.samples if s.k >= 226}
        assert len(held) == 1  # nothing moved: the e-stop's command held
        # a sequence's first stage may start from the safe state (commissioning from rest)
        h2 = (await svc.send(RunStage(_pulses(0.1).to_dict()))).value
        assert isinstance(h2, StageHandle) and svc.stage_active == "polarity"

    asyncio.run(go())


def test_from_safe_must_be_a_bool() -> None:
    with pytest.raises(ValueError, match=r"^from_safe must be true or false"):
        RunStage(_pulses().to_dict(), from_safe="no")  # type: ignore[arg-type]
