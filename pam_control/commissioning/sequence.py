"""The commissioning sequence: the stages in order, offline against a plant, and its result.

Stages (names as in the result's ``stages``), each run through the one tick
(:func:`pam_control.loop.guarded_tick`) by a driver of :mod:`.drivers`, each stoppable on any
tick by the ``abort`` callback, each judged from its own recording by :mod:`.estimators`:

1. ``link``: holding at the bias; packet rate, loss, jitter, round trip.
2. ``sensor``: at rest, then a small dither (``dither_v``); noise, quantum, drift; a stuck
   sensor stops here.
3. ``polarity``: one small pulse of each sign; the sign of dtheta/du and the bias. An inverted
   sign stops here, before any loop is closed, with the fix.
4. ``dead_time``: pulses of both signs, sized from stage 3's gain to stay inside the window;
   dead time (ms, ticks) and static gain.
5. ``identification``: a PRBS inside the window; ARX(2, 2) with the dead time as its input
   delay.
6. ``design``: the ``hardware`` controller on the identified model with the measured dead time
   and noise, beside the built-in preset, both predicted on the identified model.
7. ``verification``: the designed controller closed at small amplitude inside the window
   (gates: saturated fraction and mean |du|), then the operator's reference with the live guard,
   beside the prediction on the identified model.

:func:`run_commissioning` returns the result as plain data (the CLI's ``--json`` and the REST
job's result). Stage runs are returned as :class:`~pam_control.simulate.Trace` objects in
``traces`` (not JSON); a server stores them as runs and fills each stage's ``run_id``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from ..controllers import HardwareConfig, make_controller, preset
from ..controllers.base import Controller
from ..identify import design_excitation
from ..loop import Sample, guarded_tick, hold_tick, tick
from ..metrics import chattering_index, rmse, saturated_fraction
from ..model import ArxModel, zoh
from ..plants.arx import ArxPlant
from ..plants.base import Plant
from ..plants.rigfaults import InputDelay
from ..references import RampIn, Reference, Trajectory
from ..simulate import Trace
from .drivers import Window
from .estimators import (
    dead_time_figures,
    delay_lag_figures,
    identify_delayed,
    link_figures,
    pulse_figures,
    sensor_figures,
)
from .robust import RobustSettings, robust_design
from .stages import StageRecord, StageReference, StageSpec

#: What runs the design stage's robust tuner: called as
#: ``tuner(start, K, wn, zeta, nk, noise_deg, Ts, settings) -> (settings to verify, figures)``,
#: like :func:`~pam_control.commissioning.robust.robust_design`.
Tuner = Callable[..., tuple[Any, dict[str, Any]]]

#: What runs the sequence's batch numerics between stages (the delay and lag fit, the design
#: stage's command-health predictions; pure functions of their arguments): called as
#: ``offload(fn, *args) -> fn(*args)``. None: here; the live job passes one that runs it in a
#: worker process.
Offload = Callable[..., Any]

__all__ = ["STAGES", "CommissionSettings", "commissioning_steps", "run_commissioning"]

#: The stages, in order.
STAGES: tuple[str, ...] = (
    "link",
    "sensor",
    "polarity",
    "dead_time",
    "identification",
    "design",
    "verification",
)

#: What a lab does about an inverted sign (the message of the polarity stage).
SIGN_FIX = (
    "theta moves against the command: the measured angle is inverted or the valves are swapped. "
    "The loop was not closed. Fix: the server-side sign setting (serve --invert-theta, or "
    "PAM_INVERT_THETA=1; the rig profile keeps it), or swap the valves' connections (u1 <-> u2), "
    "or rewire the potentiometer; then commission again"
)


@dataclass(frozen=True)
class CommissionSettings:
    """The operator's choices for a commissioning sequence.

    Parameters
    ----------
    half_width_deg : float
        The window: theta within +/- this of where the joint rests at the start (deg).
    du_limit_v : float
        |u - bias| within this until the loop is verified (V).
    link_s, rest_s, dither_s : float
        Durations of the link stage, of the sensor stage's rest and dither (s).
    dither_v : float
        The sensor stage's dither (V), a 2 Hz square.
    polarity_v : float
        Height of the polarity pulses (V).
    pulse_s : float
        Each pulse's length, and the rest after it (s).
    ident_s : float
        Identification's length (s).
    small_amplitude_deg, small_freq_hz, small_s : float
        The small-amplitude verification: a sine inside the window.
    reference : Reference
        The operator's reference for the last verification.
    verify_s : float
        Its length (s).
    max_sat_fraction : float
        Gate: saturated fraction at most this.
    max_mean_abs_du_v : float
        Gate: mean |du| per tick at most this (V).
    profile : str
        The rig profile's name.
    seed : int
        The PRBS's seed, and the robust tuner's.
    tune_budget : int
        Candidates the design stage's robust tuner scores on variants of the identified model
        (:mod:`~pam_control.commissioning.robust`), in [0, 400]; 0: the tuner is off and the
        designed settings are verified as they are.
    """

    half_width_deg: float = 10.0
    du_limit_v: float = 0.3
    link_s: float = 2.0
    rest_s: float = 2.0
    dither_s: float = 1.0
    dither_v: float = 0.05
    polarity_v: float = 0.1
    pulse_s: float = 1.25
    ident_s: float = 30.0
    small_amplitude_deg: float = 5.0
    small_freq_hz: float = 0.25
    small_s: float = 8.0
    reference: Reference = field(default_factory=Reference)
    verify_s: float = 20.0
    max_sat_fraction: float = 0.01
    max_mean_abs_du_v: float = 0.05
    profile: str = "rig"
    seed: int = 0
    tune_budget: int = 16

    def __post_init__(self) -> None:
        if not (isinstance(self.tune_budget, int) and 0 <= self.tune_budget <= 400):
            raise ValueError(
                f"tune_budget must be an integer in [0, 400] (got {self.tune_budget!r})"
            )


def _pulse_train(heights: list[float], n_on: int, n_off: int, n_lead: int) -> list[float]:
    seq = [0.0] * n_lead
    for h in heights:
        seq += [h] * n_on + [0.0] * n_off
    return seq


def _stage(name: str, ok: bool, figures: dict[str, Any], message: str) -> dict[str, Any]:
    return {"name": name, "ok": bool(ok), "figures": figures, "message": message, "run_id": None}


def _seq(
    name: str, offsets: list[float], window: Window | None, bias_v: float, ref: StageReference
) -> StageSpec:
    return StageSpec(name, "sequence", ref, window, bias_v, offsets_v=tuple(offsets))


def _window_message(d: StageRecord) -> str | None:
    if d.aborted is not None:
        return d.aborted
    if d.stopped is not None:
        return d.stopped
    return None


def _predict(
    controller: Controller,
    model: ArxModel,
    nk: int,
    reference: Trajectory,
    n: int,
    y0: float,
    noise_deg: float = 0.0,
    seed: int = 0,
) -> Trace:
    """The designed loop on the identified model with its dead time (no load; the sensor's
    noise ``noise_deg``, 1 sigma, drawn with ``seed``, none by default)."""
    plant = InputDelay(ArxPlant(model, noise_std_deg=noise_deg, seed=seed, theta0_deg=y0), nk)
    ref = RampIn(reference, y0, 1.0)
    out = []
    for k in range(n):
        out.append(tick(k, plant, controller, ref))
    return Trace.from_samples(out, model.Ts)


def _noisy_figures(
    conf: Any,
    model: ArxModel,
    nk: int,
    reference: Trajectory,
    n: int,
    noise_deg: float,
    seed: int,
) -> dict[str, float]:
    """RMSE (deg), saturated fraction and mean |du| per tick (V) of ``conf`` predicted on the
    identified model with its dead time and the measured sensor noise (seeded), from 2 s on."""
    tr = _predict(make_controller(conf, model), model, nk, reference, n, 0.0, noise_deg, seed)
    m = tr.metrics(2.0, float(conf.u_max))
    return {
        "rmse_deg": m["rmse_deg"],
        "saturated_fraction": m["saturated_fraction"],
        "mean_abs_du_v": m["chattering_v"],
    }


#: The design stage's smoother designs, tried in order when the designed controller's command
#: health is worse than the preset's: the observer designed for this many times the measured
#: noise (a lower-gain observer, a smoother command).
SMOOTHER_NOISE_FACTORS: tuple[float, ...] = (1.5, 2.0, 3.0, 4.0)


def command_health(
    hw: Any,
    model: ArxModel,
    nk: int,
    reference: Trajectory,
    n: int,
    noise_deg: float,
    seed: int,
) -> tuple[Any, dict[str, Any]]:
    """The design stage's choice by command health, on the identified model with noise.

    The designed controller ``hw`` and the built-in ``hardware`` preset predicted on ``model``
    with ``nk`` ticks of delay and the measured sensor noise (:func:`_noisy_figures`). The
    design is kept if no worse than the preset in saturation and mean |du| (the RMSE of a slow
    reference is the noise's, either way); else the first smoother design (the observer
    designed for :data:`SMOOTHER_NOISE_FACTORS` times the noise) no worse in those and in RMSE;
    else the preset.

    Returns
    -------
    (config, dict)
        The controller chosen and the figures: ``designed``, ``preset``, one per smoother
        design tried (``noise xF``), and ``chosen`` (``"designed"``, ``"smoothed (noise xF)"``
        or ``"preset"``).
    """
    preset_conf = preset("hardware").config
    health: dict[str, Any] = {
        "designed": _noisy_figures(hw, model, nk, reference, n, noise_deg, seed),
        "preset": _noisy_figures(preset_conf, model, nk, reference, n, noise_deg, seed),
    }
    pf = health["preset"]

    def no_worse(f: dict[str, float], keys: tuple[str, ...] = tuple(pf)) -> bool:
        return all(f[key] <= pf[key] for key in keys)

    chosen, out = "designed", hw
    if not no_worse(health["designed"], ("saturated_fraction", "mean_abs_du_v")):
        chosen, out = "preset", preset_conf
        for factor in SMOOTHER_NOISE_FACTORS:
            cand = hw.with_changes(noise_deg=noise_deg * factor)
            label = f"noise x{factor:g}"
            health[label] = _noisy_figures(cand, model, nk, reference, n, noise_deg, seed)
            if no_worse(health[label]):
                chosen, out = f"smoothed ({label})", cand
                break
    health["chosen"] = chosen
    return out, health


def _loop_figures(
    samples: list[Sample], u_max: float, start: int, r_log: list[float] | None = None
) -> dict[str, float]:
    e = np.array([s.e for s in samples[start:]])
    u = np.array([s.u for s in samples[start:]])
    ur = np.array([s.u_raw for s in samples[start:]])
    return {
        "rmse_deg": rmse(e) if e.size else math.nan,
        "saturated_fraction": saturated_fraction(ur, 0.98 * u_max) if ur.size else math.nan,
        "mean_abs_du_v": chattering_index(u) if u.size > 1 else math.nan,
    }


def commissioning_steps(
    Ts: float,
    settings: CommissionSettings | None = None,
    bias_v: float = 0.0,
    compare_preset: bool = True,
    confirm: Callable[[str, str], bool] | None = None,
    into: dict[str, Any] | None = None,
    tuner: Tuner | None = None,
    offload: Offload | None = None,
) -> Generator[StageSpec, StageRecord, dict[str, Any]]:
    """The sequence, step by step: yields each stage to run, receives its record, returns the
    result.

    All the estimation and design between stages happens here (pure numerics); the caller only
    runs each :class:`~.stages.StageSpec` through the one tick and sends back its
    :class:`~.stages.StageRecord` -- offline (:func:`run_commissioning`) or in the live
    server's loop (``server.jobs.commission``). The parameters are :func:`run_commissioning`'s
    (``Ts``: the plant's sample time, s); the return value is its result without ``traces``
    (an empty dict the caller fills). ``into``: a dict the result is built in, in place, as the
    stages finish (a live job shows ``stages`` and ``window`` from it while the sequence runs).
    ``tuner``: what runs the design stage's robust tuner, called like
    :func:`~pam_control.commissioning.robust.robust_design` (default: that, here; the live job
    passes one that runs it in a worker process). ``offload``: what runs the batch numerics
    between stages (:data:`Offload`; default: here).
    """
    run: Offload = offload if offload is not None else (lambda fn, *args: fn(*args))
    cfg = settings if settings is not None else CommissionSettings()
    stages: list[dict[str, Any]] = []
    result: dict[str, Any] = into if into is not None else {}
    result.update(
        {
            "ok": False,
            "stages": stages,
            "sign": None,
            "dead_time_ms": None,
            "model": None,
            "controller": None,
            "verification": None,
            "window": None,
            "profile": cfg.profile,
            "profile_data": None,
            "traces": {},
            "failed_stage": None,
        }
    )

    def fail(name: str, figures: dict[str, Any], message: str) -> dict[str, Any]:
        stages.append(_stage(name, False, figures, message))
        result["failed_stage"] = name
        return result

    def declined(name: str, what: str) -> bool:
        return confirm is not None and not confirm(name, what)

    def n(t_s: float) -> int:
        return max(1, round(t_s / Ts))

    # -- 1. link -----------------------------------------------------------------------------
    Window(0.0, cfg.half_width_deg, bias_v, cfg.du_limit_v)  # the settings' checks
    # no window: it is centred on where the joint rests, known after this stage
    d = yield _seq("link", [0.0] * n(cfg.link_s), None, bias_v, StageReference(0.0))
    samples = d.samples
    if d.aborted is not None:
        return fail("link", {}, d.aborted)
    center = float(np.mean([s.theta for s in samples]))
    at_center = StageReference(center)
    win = Window(center, cfg.half_width_deg, bias_v, cfg.du_limit_v)
    result["window"] = win.to_dict()
    stats0, stats1 = d.link_before, d.link_after
    k_arr = np.array([s.k for s in samples])
    if stats0 is None or stats1 is None:
        lf = link_figures(k_arr * Ts, k_arr, Ts)
        lf["source"] = "tick clock (simulated plant: no link)"
        link_ok, msg = True, "no link: a simulated plant (figures from the tick clock)"
    else:
        # loss and round trip from the link's own counters; the inter-arrival jitter needs
        # per-packet arrival times, which the plant interface does not carry
        lf = {
            "jitter_ms": None,
            "wait_p50_ms": stats1.get("wait_p50_ms"),
            "wait_p99_ms": stats1.get("wait_p99_ms"),
            "rate_hz": 1.0 / Ts,
        }
        sent = int(stats1.get("sent", 0)) - int(stats0.get("sent", 0))
        lost = int(stats1.get("lost", 0)) - int(stats0.get("lost", 0))
        lf.update(
            {
                "source": "plant link_stats",
                "sent": sent,
                "lost": lost,
                "loss_fraction": lost / sent if sent > 0 else math.nan,
                "rtt_p50_ms": stats1.get("rtt_p50_ms"),
                "rtt_p99_ms": stats1.get("rtt_p99_ms"),
            }
        )
        lossf = lf["loss_fraction"]
        link_ok = bool(stats1.get("healthy", True)) and not (lossf > 0.2)
        msg = f"loss {lossf:.1%}" if link_ok else f"link unhealthy: loss {lossf:.1%}"
    lf["rest_deg"] = center
    stages.append(_stage("link", link_ok, lf, msg))
    if not link_ok:
        result["failed_stage"] = "link"
        return result

    # -- 2. sensor at rest ---------------------------------------------------------------------
    nd = n(cfg.dither_s)
    half = max(1, n(0.25))
    dither = [cfg.dither_v if (i // half) % 2 == 0 else -cfg.dither_v for i in range(nd)]
    if declined("sensor", f"a {cfg.dither_v:g} V dither for {cfg.dither_s:g} s"):
        return fail("sensor", {}, "declined by the operator")
    d = yield _seq(
        "sensor", [0.0] * n(cfg.rest_s) + dither + [0.0] * n(0.5), win, bias_v, at_center
    )
    stop = _window_message(d)
    if stop is not None:
        return fail("sensor", {}, stop)
    sf = sensor_figures(d.theta, d.u, Ts, moving_v=0.5 * cfg.dither_v)
    if sf["stuck"]:
        return fail(
            "sensor",
            sf,
            "stuck sensor: the reading did not change while the command "
            f"moved {sf['command_ptp_v']:.2f} V (check the potentiometer's wiring and "
            "supply, the ADC channel)",
        )
    if not sf["noise_sigma_deg"] < 1.0:
        return fail("sensor", sf, f"noise {sf['noise_sigma_deg']:.2f} deg (1 sigma) is too large")
    stages.append(
        _stage(
            "sensor",
            True,
            sf,
            f"noise {sf['noise_sigma_deg']:.3f} deg, "
            f"quantum {sf['quant_step_deg']:.3f} deg, drift "
            f"{sf['drift_deg_per_s']:+.3f} deg/s",
        )
    )

    # -- 3. polarity and the valves' zero --------------------------------------------------------
    on, off = n(cfg.pulse_s), n(cfg.pulse_s)
    if declined("polarity", f"pulses of +/- {cfg.polarity_v:g} V, {cfg.pulse_s:g} s each"):
        return fail("polarity", {}, "declined by the operator")
    d = yield _seq(
        "polarity",
        _pulse_train([cfg.polarity_v, -cfg.polarity_v], on, off, n(0.4)),
        win,
        bias_v,
        at_center,
    )
    stop = _window_message(d)
    if stop is not None and d.aborted is not None:
        return fail("polarity", {}, stop)
    pf = pulse_figures(d.theta, d.u, Ts, bias_v)
    pf["max_excursion_deg"] = d.max_excursion_deg
    if stop is not None:
        pf["stopped"] = stop
    if pf["sign"] < 0:
        result["sign"] = "inverted"
        return fail("polarity", pf, SIGN_FIX)
    if pf["sign"] == 0 or not pf["static_gain_deg_per_v"] > 0.05 * cfg.half_width_deg:
        return fail(
            "polarity",
            pf,
            "the joint did not respond to the pulses (no air? a valve "
            "stuck or not powered? a sensor on the wrong joint?)",
        )
    result["sign"] = "normal"
    K3 = float(pf["static_gain_deg_per_v"])
    stages.append(
        _stage("polarity", True, pf, f"sign normal; gain {K3:.1f} deg/V; bias {bias_v:+.3f} V")
    )

    # -- 4. dead time and static gain -----------------------------------------------------
    amp = min(0.85 * cfg.du_limit_v, 0.6 * cfg.half_width_deg / K3)
    if declined("dead_time", f"four pulses of +/- {amp:.3f} V"):
        return fail("dead_time", {}, "declined by the operator")
    d = yield _seq(
        "dead_time", _pulse_train([amp, -amp, amp, -amp], on, off, n(0.4)), win, bias_v, at_center
    )
    stop = _window_message(d)
    if stop is not None:
        return fail("dead_time", {"amplitude_v": amp}, stop)
    dt = dead_time_figures(d.theta, d.u, Ts, max_ticks=30)
    pf4 = pulse_figures(d.theta, d.u, Ts, bias_v)
    dt.update(
        {
            "amplitude_v": amp,
            "static_gain_deg_per_v": pf4["static_gain_deg_per_v"],
            "gains_deg_per_v": pf4["gains_deg_per_v"],
        }
    )
    nk = int(dt["dead_ticks"])
    K4 = float(pf4["static_gain_deg_per_v"])
    result["dead_time_ms"] = dt["dead_time_ms"]
    stages.append(
        _stage(
            "dead_time",
            True,
            dt,
            f"dead time {dt['dead_time_ms']:.0f} ms ({nk} ticks), static gain {K4:.1f} deg/V",
        )
    )
    # the window's prediction horizon now knows the dead time
    win = Window(
        center,
        cfg.half_width_deg,
        bias_v,
        cfg.du_limit_v,
        t_stop_s=max(win.t_stop_s, nk * Ts + 0.15),
    )
    result["window"] = win.to_dict()

    # -- 5. identification inside the window ---------------------------------------------
    a_id = min(cfg.du_limit_v, 0.7 * cfg.half_width_deg / K4)
    u_id = design_excitation("prbs", n(cfg.ident_s), a_id, cfg.seed, Ts)
    if declined("identification", f"a {a_id:.3f} V PRBS for {cfg.ident_s:g} s"):
        return fail("identification", {}, "declined by the operator")
    d = yield _seq("identification", [0.0] * n(0.5) + u_id.tolist(), win, bias_v, at_center)
    stop = _window_message(d)
    first_try: dict[str, Any] | None = None
    if stop is not None and d.aborted is None:
        # The window stopped the PRBS (a long dead time or lag lets the joint drift further
        # than the pulses' gain predicts): once more at half the amplitude, after the joint
        # has settled at the bias again. An e-stop or a cancel ends the stage as it is.
        first_try = {"amplitude_v": a_id, "stopped": stop}
        a_id *= 0.5
        if declined("identification", f"again, a {a_id:.3f} V PRBS for {cfg.ident_s:g} s"):
            return fail("identification", {"first_try": first_try}, "declined by the operator")
        u_id = design_excitation("prbs", n(cfg.ident_s), a_id, cfg.seed, Ts)
        d = yield _seq(
            "identification_smaller", [0.0] * n(0.5) + u_id.tolist(), win, bias_v, at_center
        )
        stop = _window_message(d)
    if stop is not None:
        figs: dict[str, Any] = {"amplitude_v": a_id}
        if first_try is not None:
            figs["first_try"] = first_try
        return fail("identification", figs, stop)
    lead = n(0.5)
    # the measured dead time is the model's input delay; a regulator's pressure lag on top of
    # it shows as a b1 of the wrong sign, which one or two more ticks of delay take up
    fit = identify_delayed(d.theta[lead:], d.u[lead:], Ts, nk)
    nk_id = nk
    for extra in range(1, 6):
        if not fit.b[0] <= 0.0 < fit.b[1]:  # only the folded-delay signature walks on
            break
        nk_id = nk + extra
        fit = identify_delayed(d.theta[lead:], d.u[lead:], Ts, nk_id)
    idf = fit.to_dict()
    idf.update({"amplitude_v": a_id, "max_excursion_deg": d.max_excursion_deg, "nk": nk_id})
    if first_try is not None:
        idf["first_try"] = first_try
    arx = fit.model
    good = (
        fit.K is not None
        and fit.wn is not None
        and fit.zeta is not None
        and arx.is_stable()
        and fit.b[0] > 0.0
        and fit.b[1] > 0.0
        and fit.fit_percent > 50.0
    )
    if not good:
        return fail(
            "identification",
            idf,
            f"the model is not fit to design on (b {fit.b[0]:+.4f}, {fit.b[1]:+.4f}"
            f" at {nk_id} ticks of delay, fit {fit.fit_percent:.0f} %, stable "
            f"{arx.is_stable()})",
        )
    assert fit.K is not None and fit.wn is not None and fit.zeta is not None
    # The transport delay and the lag apart: the pure-delay model above holds both in nk_id
    # (a regulator's pressure lag shows as delay); the same run fitted with a first-order lag
    # before the joint gives each. The design keeps the pure-delay model and its nk_id.
    dl = run(delay_lag_figures, d.theta[lead:], d.u[lead:], Ts, min(nk_id + 1, 30), bias_v)
    idf["delay_lag"] = dl
    # The design model: the identification's dynamics (wn, zeta) with the pulses' static gain.
    # Inside the window the PRBS is small and its bits short, so a muscle's hysteresis and
    # friction show as a lower small-signal gain (the twin: 24.8 deg/V at 0.15 V, 27.0 at
    # 0.3 V); the pulses settle, so their gain is the static one the operator's larger
    # reference sees. Designed on the ARX gain instead, the 0.5 Hz +/- 20 deg verification's
    # RMSE rose from 0.08 to 0.19 deg on the twin and from 0.14 to 0.54 deg on twin-itv
    # (above the preset's 0.30). The identified small-signal gain is ``K_arx``.
    K_design = K4 if math.isfinite(K4) and K4 > 0.0 else float(fit.K)
    model = zoh(K_design, fit.wn, fit.zeta, Ts)
    result["model"] = {
        "a": list(model.a),
        "b": list(model.b),
        "K": K_design,
        "wn": fit.wn,
        "zeta": fit.zeta,
        "nk": nk_id,
        "Ts": Ts,
        "K_arx": fit.K,
        "lag_ms": dl["lag_ms"],
        "transport_delay_ms": dl["delay_ms"],
        "arx": {"a": list(fit.a), "b": list(fit.b)},
    }
    # the dead time is the transport delay; the design model's input delay is model.nk
    result["dead_time_ms"] = dl["delay_ms"]
    stages.append(
        _stage(
            "identification",
            True,
            idf,
            f"ARX(2,2) with {nk_id} ticks of input "
            f"delay: K {fit.K:.1f} deg/V, wn {fit.wn:.2f} rad/s, zeta "
            f"{fit.zeta:.3f}, b1 {fit.b[0]:+.4f}, fit "
            f"{fit.fit_percent:.0f} %; apart: transport delay {dl['delay_ms']:.0f} ms and "
            f"a lag of {dl['lag_ms']:.0f} ms",
        )
    )
    nk = nk_id

    # -- 6. design -------------------------------------------------------------------------------
    noise = max(0.01, float(sf["noise_sigma_deg"]))
    hw: Any = HardwareConfig(delay_ticks=nk, noise_deg=noise)
    # small enough that the command stays well inside the window's limit
    a_small = min(
        cfg.small_amplitude_deg, 0.5 * cfg.half_width_deg, 0.5 * cfg.du_limit_v * K_design
    )
    small_ref = Reference("pure_sine", a_small, cfg.small_freq_hz)
    op_ref = cfg.reference
    n_pred = n(cfg.verify_s)
    design_fig: dict[str, Any] = {}
    for label, conf in (("designed", hw), ("preset", preset("hardware").config)):
        tr = _predict(make_controller(conf, model), model, nk, op_ref, n_pred, 0.0)
        m = tr.metrics(2.0)
        design_fig[label] = {
            "rmse_deg": m["rmse_deg"],
            "saturated_fraction": m["saturated_fraction"],
            "mean_abs_du_v": m["chattering_v"],
        }
    # Command health, honestly: on the identified model with the measured noise (the noiseless
    # prediction's command is smooth for any design), the designed controller against the
    # preset (:func:`command_health`).
    hw, health = run(command_health, hw, model, nk, op_ref, n_pred, noise, cfg.seed)
    chosen = health["chosen"]
    design_fig["health"] = health
    if chosen != "designed":
        tr = _predict(make_controller(hw, model), model, nk, op_ref, n_pred, 0.0)
        m = tr.metrics(2.0)
        design_fig["chosen"] = {
            "rmse_deg": m["rmse_deg"],
            "saturated_fraction": m["saturated_fraction"],
            "mean_abs_du_v": m["chattering_v"],
        }
    tuned_msg = "" if chosen == "designed" else f"; {chosen} kept (command health)"
    if cfg.tune_budget > 0 and isinstance(hw, HardwareConfig) and chosen != "preset":
        # The designed gains as the robust tuner's start, scored on variants of the identified
        # model (gain, dynamics, dead time, noise, load): kept unless a candidate does better.
        run_tuner = tuner if tuner is not None else robust_design
        best, tfig = run_tuner(
            hw,
            K_design,
            float(fit.wn),
            float(fit.zeta),
            nk,
            noise,
            Ts,
            RobustSettings(budget=cfg.tune_budget, seed=cfg.seed),
        )
        design_fig["tuner"] = tfig
        kept, why_not = True, ""
        if tfig["chosen"] == "tuned" and isinstance(best, HardwareConfig):
            # The tuner's cost is its own (Table III rows at full command range); the tuned
            # gains replace the design only if, on the identified model with the measured
            # noise, they are no worse in any figure -- RMSE, saturation, mean |du| -- on the
            # operator's reference and in the small-amplitude check at the window's command
            # limit, and pass its gates there.
            u_small = min(2.0, abs(bias_v) + cfg.du_limit_v)

            def noisy(conf: HardwareConfig) -> dict[str, dict[str, float]]:
                out = {}
                for key, ref_, c_, n_ in (
                    ("operator", op_ref, conf, n_pred),
                    ("small", small_ref, conf.with_changes(u_max=u_small), n(cfg.small_s)),
                ):
                    tr_ = _predict(
                        make_controller(c_, model), model, nk, ref_, n_, 0.0, noise, cfg.seed
                    )
                    m_ = tr_.metrics(2.0, float(c_.u_max))
                    out[key] = {
                        "rmse_deg": m_["rmse_deg"],
                        "saturated_fraction": m_["saturated_fraction"],
                        "mean_abs_du_v": m_["chattering_v"],
                    }
                return out

            a, b = noisy(hw), noisy(best)
            tfig["check"] = {"designed": a, "tuned": b}
            worse = [
                f"{key} {fig}"
                for key in ("operator", "small")
                for fig in ("rmse_deg", "saturated_fraction", "mean_abs_du_v")
                if not b[key][fig] <= a[key][fig]
            ]
            if b["small"]["saturated_fraction"] > cfg.max_sat_fraction:
                worse.append("small saturated beyond the gate")
            if b["small"]["mean_abs_du_v"] > cfg.max_mean_abs_du_v:
                worse.append("small mean |du| beyond the gate")
            kept = not worse
            why_not = ", ".join(worse)
            tfig["kept"] = kept
        if tfig["chosen"] == "tuned" and kept and isinstance(best, HardwareConfig):
            tr = _predict(make_controller(best, model), model, nk, op_ref, n_pred, 0.0)
            m = tr.metrics(2.0)
            design_fig["tuned"] = {
                "rmse_deg": m["rmse_deg"],
                "saturated_fraction": m["saturated_fraction"],
                "mean_abs_du_v": m["chattering_v"],
            }
            hw = best
            tuned_msg += (
                f"; tuned on {len(tfig['variants'])} variants: cost {tfig['start_cost']:.3f} ->"
                f" {tfig['cost']:.3f}"
            )
        elif tfig["chosen"] == "tuned":
            tuned_msg += f"; the tuner's gains not kept (worse on the model with noise: {why_not})"
        else:
            tuned_msg += f"; the tuner kept the design ({tfig['n_evaluations']} candidates)"
    else:
        design_fig["tuner"] = (
            "off (tune_budget 0)" if cfg.tune_budget == 0 else "not run (the preset kept)"
        )
    result["controller"] = hw.to_dict()
    design_fig["controller"] = hw.to_dict()
    stages.append(
        _stage(
            "design",
            True,
            design_fig,
            f"hardware law, delay {nk} ticks, noise "
            f"{noise:.3f} deg; predicted RMSE {design_fig['designed']['rmse_deg']:.2f}"
            f" deg (preset {design_fig['preset']['rmse_deg']:.2f}){tuned_msg}",
        )
    )

    # -- 7. verification --------------------------------------------------------------------------
    small_cfg = hw.with_changes(u_max=min(2.0, abs(bias_v) + cfg.du_limit_v))
    ref_small = StageReference(center, small_ref, center, 1.0)
    if declined(
        "verification",
        f"the designed loop closed at +/- {a_small:.1f} deg, then the operator's reference",
    ):
        return fail("verification", {}, "declined by the operator")
    d_small = yield StageSpec(
        "verification_small",
        "closed_loop",
        ref_small,
        win,
        bias_v,
        controller=small_cfg,
        model=model,
        u_prev_v=bias_v,
        n_ticks=n(cfg.small_s),
        u_max_v=small_cfg.u_max,
    )
    samples = d_small.samples
    stop = _window_message(d_small)
    vf_small = _loop_figures(samples, small_cfg.u_max, n(1.0))
    vf_small["max_excursion_deg"] = d_small.max_excursion_deg
    if stop is not None:
        return fail("verification", {"small": vf_small}, stop)
    gate_msgs = []
    if vf_small["saturated_fraction"] > cfg.max_sat_fraction:
        gate_msgs.append(f"saturated {vf_small['saturated_fraction']:.1%}")
    if vf_small["mean_abs_du_v"] > cfg.max_mean_abs_du_v:
        gate_msgs.append(f"mean |du| {vf_small['mean_abs_du_v']:.3f} V")
    if gate_msgs:
        return fail("verification", {"small": vf_small}, "small amplitude: " + ", ".join(gate_msgs))
    # the loop is verified: the window is lifted, the live guard stays
    y_now = samples[-1].theta
    d_op = yield StageSpec(
        "verification",
        "closed_loop",
        StageReference(center, op_ref, y_now, 1.0),
        None,
        bias_v,
        controller=hw,
        model=model,
        u_prev_v=samples[-1].u,
        n_ticks=n(cfg.verify_s),
        u_max_v=hw.u_max,
    )
    samples = d_op.samples
    vf = _loop_figures(samples, hw.u_max, n(2.0))
    pred = design_fig.get("tuned", design_fig.get("chosen", design_fig["designed"]))
    verification: dict[str, Any] = {
        **vf,
        "small": vf_small,
        "predicted": pred,
        "controller_used": "tuned" if "tuned" in design_fig else chosen,
    }
    if d_op.aborted is not None:
        result["verification"] = verification
        return fail("verification", verification, d_op.aborted)
    if compare_preset:
        d_p = yield StageSpec(
            "preset_hardware",
            "closed_loop",
            StageReference(center, op_ref, samples[-1].theta, 1.0),
            None,
            bias_v,
            controller=preset("hardware").config,
            u_prev_v=samples[-1].u,
            n_ticks=n(cfg.verify_s),
        )
        sp = d_p.samples
        pv: dict[str, Any] = {**_loop_figures(sp, 2.0, n(2.0)), "tripped": d_p.aborted}
        verification["preset"] = pv
        keys = ("rmse_deg", "saturated_fraction", "mean_abs_du_v")
        health_ok = all(vf[key] <= pv[key] for key in ("saturated_fraction", "mean_abs_du_v"))
        if not health_ok and d_p.aborted is None and isinstance(hw, HardwareConfig):
            # Measured on the rig, the designed command is busier than the preset's (or
            # saturates more): smoother designs (the observer designed for more noise), each
            # verified on the operator's reference, the first no worse than the preset in every
            # figure replaces it; none: the design stays and the verification says so.
            tried: list[dict[str, Any]] = []
            last = sp[-1]
            for i, factor in enumerate(SMOOTHER_NOISE_FACTORS[:2]):
                cand = hw.with_changes(noise_deg=hw.noise_deg * factor)
                d_s = yield StageSpec(
                    f"verification_smoothed_{i + 1}",
                    "closed_loop",
                    StageReference(center, op_ref, last.theta, 1.0),
                    None,
                    bias_v,
                    controller=cand,
                    model=model,
                    u_prev_v=last.u,
                    n_ticks=n(cfg.verify_s),
                    u_max_v=cand.u_max,
                )
                fs = _loop_figures(d_s.samples, cand.u_max, n(2.0))
                tried.append({**fs, "noise_factor": factor, "tripped": d_s.aborted})
                if d_s.aborted is not None or not d_s.samples:
                    break
                last = d_s.samples[-1]
                if all(fs[key] <= pv[key] for key in keys):
                    hw, health_ok = cand, True
                    verification.update(fs)
                    verification["controller_used"] = f"smoothed (noise x{factor:g})"
                    result["controller"] = hw.to_dict()
                    break
            verification["smoothed"] = tried
        verification["health_no_worse_than_preset"] = health_ok
    result["verification"] = verification
    vf = {key: verification[key] for key in vf}  # the figures of the controller used
    ok = vf["saturated_fraction"] <= cfg.max_sat_fraction and (
        vf["mean_abs_du_v"] <= cfg.max_mean_abs_du_v
    )
    msg = (
        f"RMSE {vf['rmse_deg']:.2f} deg (predicted {pred['rmse_deg']:.2f}), saturated "
        f"{vf['saturated_fraction']:.1%}, mean |du| {vf['mean_abs_du_v']:.3f} V"
    )
    if verification["controller_used"] != "designed":
        msg += f"; controller: {verification['controller_used']}"
    if verification.get("health_no_worse_than_preset") is False:
        pv_ = verification["preset"]
        msg += (
            f"; command health worse than the preset's (saturated "
            f"{pv_['saturated_fraction']:.1%}, mean |du| {pv_['mean_abs_du_v']:.4f} V) and no "
            "smoother design was no worse"
        )
    stages.append(_stage("verification", ok, verification, msg))
    if not ok:
        result["failed_stage"] = "verification"
        return result
    result["ok"] = True
    result["profile_data"] = {
        "name": cfg.profile,
        "invert_theta": False,
        "window": win.to_dict(),
        "dead_time_ms": result["dead_time_ms"],
        "model": {**result["model"], "source": "commissioning"},
        "controller": result["controller"],
    }
    return result


def run_commissioning(
    plant: Plant,
    settings: CommissionSettings | None = None,
    abort: Callable[[int], bool] | None = None,
    bias_v: float = 0.0,
    compare_preset: bool = True,
    confirm: Callable[[str, str], bool] | None = None,
    tuner: Tuner | None = None,
) -> dict[str, Any]:
    """Commission ``plant`` offline: every stage in order, stopping at the first that fails.

    A thin loop over :func:`commissioning_steps`: each stage's driver runs to its end through
    the guarded tick (:func:`pam_control.loop.guarded_tick`). The plant is not reset: the
    sequence starts where the joint rests (a real rig is where it is). ``abort(k)`` is asked
    before every tick; True stops the stage in progress (the safe state: the command held) and
    the sequence.

    Parameters
    ----------
    plant : Plant
        The rig (simulated or live behind the plant interface).
    settings : CommissionSettings or None
        The operator's choices; None: the defaults.
    abort : callable or None
        ``abort(k) -> bool``, checked every tick (E-STOP, cancel).
    bias_v : float
        The command in force at the start, that holds the joint still (V).
    compare_preset : bool
        Also run the built-in ``hardware`` preset on the operator's reference after the
        designed controller (``verification["preset"]``).
    confirm : callable or None
        ``confirm(stage, what) -> bool``, asked before each stage that moves the joint (the
        command line asks the operator; ``--yes`` and the REST job pass None: all run).
        False stops the sequence there, that stage failed as declined.
    tuner : callable or None
        What runs the design stage's robust tuner (:func:`commissioning_steps`); None: here.

    Returns
    -------
    dict
        ``ok``, ``stages`` (``name, ok, figures, message, run_id``), ``sign`` (``"normal"``,
        ``"inverted"`` or None), ``dead_time_ms``, ``model`` (``a, b, K, wn, zeta, nk``),
        ``controller`` (a body ``PUT /api/controller`` accepts), ``verification``
        (``rmse_deg, saturated_fraction, mean_abs_du_v``, the prediction and the preset's
        figures), ``window``, ``profile`` (its name) and ``profile_data`` (what the profile
        holds), and ``traces`` (each stage's :class:`~pam_control.simulate.Trace`; not JSON).
    """
    Ts = plant.Ts
    steps = commissioning_steps(Ts, settings, bias_v, compare_preset, confirm, tuner=tuner)
    traces: dict[str, Trace] = {}
    k = 0
    try:
        spec = next(steps)
        while True:
            rec, k = _run_stage(plant, spec, k, abort)
            traces[spec.name] = Trace.from_samples(rec.samples, Ts, {"stage": spec.name})
            spec = steps.send(rec)
    except StopIteration as stop:
        result: dict[str, Any] = stop.value
    result["traces"].update(traces)
    return result


def _run_stage(
    plant: Plant, spec: StageSpec, k: int, abort: Callable[[int], bool] | None
) -> tuple[StageRecord, int]:
    """Run one stage's driver to its end through the guarded tick from tick ``k``; its record
    and the next tick."""
    driver, reference = spec.build(plant.Ts)
    before = plant.link_stats()
    out: list[Sample] = []
    k_ref = k
    while not driver.finished:
        if abort is not None and abort(k):
            driver.abort(f"aborted at tick {k}")
            break
        # a driver has what guarded_tick reads of a controller (update, e, s, p_hat, u_raw, u)
        s, trip = guarded_tick(k, plant, cast(Controller, driver), reference, k_ref)
        out.append(s)
        k += 1
        if trip is not None:
            driver.abort(f"trip: {trip}")
            break
    if driver.aborted is not None:
        # the safe state: the command that held the joint still (the window's bias, or what
        # the stage started from), not the last one -- after a runaway trip that is the
        # saturated command that drove the joint away
        w = driver.window
        u = w.bias_v if w is not None else (out[0].u if out else 0.0)
        for _ in range(20):
            out.append(hold_tick(k, plant, reference, k_ref, u))
            k += 1
    return StageRecord.of_driver(driver, out, before, plant.link_stats()), k
