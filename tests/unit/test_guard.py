"""The live guard (pam_control.guard): trips on a loop closed the wrong way, never on normal runs.

Offline, through the one tick (:func:`pam_control.loop.tick`) on the simulated plants, with the
plants wired wrong by :mod:`pam_control.plants.rigfaults`. No wall clock: time is k Ts.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from pam_control.controllers import make_controller, preset
from pam_control.guard import SaturationGuard
from pam_control.loop import hold_tick, tick
from pam_control.plants.base import Plant
from pam_control.plants.registry import make_plant
from pam_control.plants.rigfaults import InvertInput, InvertTheta, StuckSensor
from pam_control.references import RampIn, Reference

TS = 0.005
U_MAX = 2.0

REFERENCES = [
    Reference(),
    Reference("pure_sine", 20.0, 0.5),
    Reference("mixed_sine", 20.0, 0.25),
    Reference("square", 20.0, 0.25),
    Reference("step", 30.0, 0.1, step_time_s=1.0),
    Reference("triangle", 20.0, 0.25),
    Reference("chirp", 20.0, 0.1, freq_end_hz=1.0, chirp_duration_s=10.0),
]
PRESETS = ("hardware", "baseline", "safe", "paper", "paper_smc")


def _run(
    plant: Plant,
    preset_name: str,
    reference: Reference,
    n_ticks: int,
    events: Callable[[int, Plant], None] | None = None,
) -> tuple[int | None, str | None, float, float]:
    """Run from rest with the server's start ramp; (trip tick, reason, theta0, theta at trip)."""
    ctrl = make_controller(preset(preset_name).config)
    guard = SaturationGuard(TS)
    ref = RampIn(reference, plant.read(), 1.0)
    plant.reset()
    theta0 = theta = 0.0
    for k in range(n_ticks):
        if events is not None:
            events(k, plant)
        s = tick(k, plant, ctrl, ref)
        theta = s.theta
        if k == 0:
            theta0 = s.theta
        reason = guard.update(s.theta, s.ref, s.u, U_MAX)
        if reason is not None:
            return k, reason, theta0, theta
    return None, None, theta0, theta


# -- it trips in time on a loop closed the wrong way ----------------------------------------


@pytest.mark.parametrize("wrap", [InvertTheta, InvertInput], ids=["theta", "valves"])
@pytest.mark.parametrize("plant_name", ["twin", "twin-itv", "arx"])
@pytest.mark.parametrize("preset_name", ["hardware", "safe", "paper", "paper_smc"])
def test_an_inverted_sign_trips_within_half_a_second_before_15_deg(
    wrap: Callable[[Plant], Plant], plant_name: str, preset_name: str
) -> None:
    k, reason, theta0, theta = _run(wrap(make_plant(plant_name, seed=1)), preset_name,
                                    Reference(), 400)  # fmt: skip
    assert k is not None and reason is not None
    assert k < 100  # 0.5 s at Ts = 5 ms
    assert abs(theta - theta0) < 15.0
    assert "against the command" in reason


@pytest.mark.parametrize("load_kg", [0.0, 3.0])
def test_the_inverted_twin_with_a_load_trips_too(load_kg: float) -> None:
    k, _reason, theta0, theta = _run(InvertTheta(make_plant("twin", seed=3, load_kg=load_kg)),
                                    "hardware", Reference(), 400)  # fmt: skip
    assert k is not None and k < 100 and abs(theta - theta0) < 15.0


def test_the_reason_says_what_the_guard_saw() -> None:
    _, reason, _, _ = _run(InvertTheta(make_plant("twin", seed=1)), "hardware", Reference(), 400)
    assert reason is not None
    assert reason.startswith("saturated at ")
    assert " V for " in reason and "|e| grew " in reason and " deg" in reason


def test_the_baseline_saturates_late_and_trips_at_about_half_a_second() -> None:
    # The 2-DOF baseline is gentle: it reaches its limit only once theta has run ~15 deg.
    # Measured, not a target: the guard is a saturation guard.
    k, reason, _theta0, _theta = _run(InvertTheta(make_plant("twin", seed=1)), "baseline",
                                    Reference(), 400)  # fmt: skip
    assert k is not None and k < 120 and reason is not None


def test_a_valve_that_does_not_respond_trips_as_no_response() -> None:
    # A stuck sensor while the reference moves away: the command saturates, theta stays.
    plant = StuckSensor(make_plant("twin", seed=0), stuck_from=0)
    k, reason, _, _ = _run(plant, "hardware", Reference("step", 20.0, 0.1, step_time_s=0.5), 800)
    assert k is not None and reason is not None
    assert "no response" in reason


# -- it never trips in normal operation -----------------------------------------------------


def _load_steps(k: int, plant: Plant) -> None:
    if k == 800:
        plant.set_load(5.0)
    elif k == 1600:
        plant.set_load(0.0)


@pytest.mark.parametrize("reference", REFERENCES, ids=lambda r: f"{r.kind}-{r.freq_hz}")
@pytest.mark.parametrize("plant_name", ["twin", "arx"])
@pytest.mark.parametrize("preset_name", PRESETS)
def test_no_trip_tracking_with_load_steps(
    reference: Reference, plant_name: str, preset_name: str
) -> None:
    _k, reason, _, _ = _run(make_plant(plant_name, seed=2), preset_name, reference, 2400,
                           _load_steps)  # fmt: skip
    assert reason is None, reason


@pytest.mark.parametrize("reference", REFERENCES, ids=lambda r: f"{r.kind}-{r.freq_hz}")
@pytest.mark.parametrize("preset_name", ["hardware", "baseline"])
def test_no_trip_on_the_slow_valves_with_the_hardware_laws(
    reference: Reference, preset_name: str
) -> None:
    _k, reason, _, _ = _run(make_plant("twin-itv", seed=2), preset_name, reference, 2400,
                           _load_steps)  # fmt: skip
    assert reason is None, reason


@pytest.mark.parametrize("preset_name", ["hardware", "baseline", "safe"])
@pytest.mark.parametrize("estop_mode", ["hold", "ramp"])
def test_no_trip_across_an_estop_and_a_restart(preset_name: str, estop_mode: str) -> None:
    plant = make_plant("twin", seed=4, load_kg=2.0)
    ctrl = make_controller(preset(preset_name).config)
    guard = SaturationGuard(TS)
    base = Reference("pure_sine", 20.0, 0.25)
    ref = RampIn(base, plant.read(), 1.0)
    plant.reset()
    k_ref = 0
    u_last = 0.0
    for k in range(3000):
        if 700 <= k < 1100:  # E-STOP: the safe state, no law, the guard not fed
            ramp = max(0.0, 1.0 - (k - 700) / 400) if estop_mode == "ramp" else 1.0
            s = hold_tick(k, plant, ref, k_ref, u_last * ramp)
            if k == 1099:  # restart: a new run from where the joint is, bumpless
                ctrl.reset(u_prev=s.u)
                guard.reset()
                k_ref = 1100
                ref = RampIn(base, s.theta, 1.0)
            continue
        s = tick(k, plant, ctrl, ref, k_ref)
        u_last = s.u
        assert guard.update(s.theta, s.ref, s.u, U_MAX) is None


@pytest.mark.parametrize("amplitude", [30.0, 50.0])
@pytest.mark.parametrize("preset_name", ["hardware", "baseline"])
def test_no_trip_on_big_steps_that_saturate_while_the_error_shrinks(
    amplitude: float, preset_name: str
) -> None:
    plant = make_plant("twin", seed=5)
    ctrl = make_controller(preset(preset_name).config)
    guard = SaturationGuard(TS)
    ref = Reference("step", amplitude, 0.1, step_time_s=0.5)  # a raw step: no ramp
    saturated = 0
    for k in range(1200):
        s = tick(k, plant, ctrl, ref)
        saturated += abs(s.u) >= 0.98 * U_MAX
        assert guard.update(s.theta, s.ref, s.u, U_MAX) is None
    if preset_name == "baseline":
        assert saturated > 0  # it did saturate


# -- the logic on hand-made sequences --------------------------------------------------------


def test_chattering_between_the_limits_never_builds_an_episode() -> None:
    g = SaturationGuard(TS)
    for k in range(1000):
        u = U_MAX if k % 2 else -U_MAX
        assert g.update(-0.1 * k, 0.0, u, U_MAX) is None  # theta runs away, u flips
    assert g.saturated_ticks == 1


def test_a_step_whose_error_shrinks_does_not_trip() -> None:
    g = SaturationGuard(TS)
    for k in range(200):  # the joint approaches a 40 deg reference at full command
        assert g.update(0.2 * k, 40.0, U_MAX, U_MAX) is None


def test_acceleration_away_trips_and_stays_tripped_until_reset() -> None:
    g = SaturationGuard(TS)
    out = [g.update(-0.02 * k * k, 0.0, U_MAX, U_MAX) for k in range(40)]
    first = next(i for i, r in enumerate(out) if r)
    assert first == 13  # |e| grown >= 3 deg (theta -3.4), accelerating over the 10-tick window
    assert all(r == out[first] for r in out[first:])
    g.reset()
    assert g.tripped is None and g.update(0.0, 0.0, 0.0, U_MAX) is None


def test_deceleration_away_is_a_limit_cycle_and_does_not_trip() -> None:
    g = SaturationGuard(TS)
    # theta moves against the command but is being turned round: v falls linearly to 0
    th = 0.0
    for k in range(55):  # (stopped after 40 ticks; from 60 the no-response test would apply)
        th -= max(0.0, 1.0 - k / 40.0)
        assert g.update(th, 0.0, U_MAX, U_MAX) is None


def test_no_response_trips_after_stuck_s() -> None:
    g = SaturationGuard(TS, stuck_s=0.3)
    out = [g.update(0.0, 0.1 * k, U_MAX, U_MAX) for k in range(100)]  # r runs away, theta still
    first = next(i for i, r in enumerate(out) if r)
    assert first == 59  # the 60th saturated tick (0.3 s)
    reason = out[first]
    assert reason is not None and "no response" in reason


def test_the_other_limit_starts_a_new_episode() -> None:
    g = SaturationGuard(TS)
    for k in range(30):
        g.update(0.0, 0.1 * k, U_MAX, U_MAX)
    assert g.saturated_ticks == 30
    g.update(0.0, 0.0, -U_MAX, U_MAX)
    assert g.saturated_ticks == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"Ts": 0.0}, "Ts must be"),
        ({"window_s": 0.001}, "window_s must be"),
        ({"stuck_s": 0.01}, "stuck_s must be"),
        ({"against_deg": 0.0}, "against_deg must be"),
        ({"grow_deg": float("nan")}, "grow_deg must be"),
        ({"follow_deg": -1.0}, "follow_deg must be"),
        ({"sat_fraction": 1.5}, "sat_fraction must be"),
    ],
)
def test_bad_settings_are_rejected_by_name(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SaturationGuard(**kwargs)


def test_the_server_hook_holds_the_command_of_the_run_start_and_the_joint_comes_back() -> None:
    # What the live loop does (the hook the lead wires): after guarded_tick on a control tick,
    # feed the guard; on a reason, trip to the safe state *holding the command in force when the
    # run started* (the one that held the joint at rest), then hold-tick. Not a ramp from the
    # saturated command, nor a hold of the last commands' mean: those are what drives the joint
    # away (measured: a 2 s ramp from +2 V took the inverted twin from 10 deg to 57 deg).
    from pam_control.loop import CommandMean, SafeState, Trip, guarded_tick

    plant = InvertTheta(make_plant("twin", seed=1))
    ctrl = make_controller(preset("hardware").config)
    guard = SaturationGuard(TS)
    u_mean = CommandMean(20)
    u_run_start = 0.0  # the command applied when Start was pressed (here: at rest, P0)
    ref = RampIn(Reference(), plant.read(), 1.0)
    plant.reset()
    trip: Trip | None = None
    k_trip = -1
    worst = 0.0
    theta0 = math.nan
    for k in range(1200):
        if trip is None:
            s, t = guarded_tick(k, plant, ctrl, ref, 0, u_hold=u_mean.mean())
            assert t is None
            why = guard.update(s.theta, s.ref, s.u, ctrl.config.u_max)
            if why is not None:
                safe = SafeState("hold", u_run_start, k + 1, cause="runaway")
                trip = Trip(f"live guard: {why}", "runaway", safe)
                k_trip = k
        else:
            s = hold_tick(k, plant, ref, 0, trip.safe.command(k))
        if k == 0:
            theta0 = s.theta
        u_mean.push(s.u)
        worst = max(worst, abs(s.theta - theta0))
    assert trip is not None and 0 <= k_trip < 100
    assert worst < 25.0  # it coasts on past the trip point (measured 19 deg), then comes back
    assert abs(s.theta - theta0) < 1.0  # and is back at rest
