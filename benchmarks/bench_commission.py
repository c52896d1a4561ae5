"""Commissioning offline: the sequence on the twin, twin-itv and wrong-wired variants.

Prints, per plant: every stage's pass/fail and message, the detected sign, dead time, K, wn,
zeta beside the truth, the largest excursion from the rest while the window applied, and the
verification (RMSE, saturated fraction, mean |du| per tick) of the designed controller beside
the built-in ``hardware`` preset run on the same plant and reference.

The truth: the twin is calibrated (``pam_control.calibration``) so that identifying it with a
0.3 V PRBS around P0 gives Table I's K = 27.8 deg/V, wn = 6.06 rad/s, zeta = 0.714; an input
gain g multiplies K by g; the dead time is the twin's ``dead_time_s`` (twin-itv: 20 ms, the
transport delay). twin-itv's regulators add a first-order pressure lag, ``prop_band / rate`` at
P0: 25 ms for the muscle that fills and 58 ms for the one that exhausts, the pair's force lags
their mean, 41.6 ms (the ``lag`` truth; the twin has none). A second-order model with a pure
delay takes the lag up as more delay: ``nk`` is that model's (the design's) input delay, the
dead time reported the transport delay of the fit with the lag apart. twin-itv's (K, wn,
zeta) truth is what the same 0.3 V, 60 s identification gives on it without noise, with its
transport delay as the input delay (printed as measured here). The twin
is a nonlinear plant (hysteresis, friction): its small-signal gain falls with the excitation's
amplitude (24.8 deg/V at 0.15 V, 27.0 at 0.3 V on this twin), and commissioning identifies
inside the window, at the amplitude the window allows. ``K`` is the design model's gain (the
static gain of the dead-time pulses, which settle), ``K_arx`` the ARX fit's small-signal gain.

Run: ``uv run python benchmarks/bench_commission.py [--json FILE] [--only NAME ...]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from pam_control.commissioning.estimators import identify_delayed
from pam_control.commissioning.sequence import CommissionSettings, run_commissioning
from pam_control.controllers import make_controller, preset
from pam_control.guard import SaturationGuard
from pam_control.identify import design_excitation, run_excitation
from pam_control.loop import tick
from pam_control.plants.base import Plant
from pam_control.plants.rigfaults import InvertInput, InvertTheta, StuckSensor
from pam_control.plants.twin import (
    DEFAULT_PARAMS,
    ITV2030_PARAMS,
    TwinParams,
    TwinPlant,
    valve_flow_rate_mpa_s,
)
from pam_control.plants.wrappers import InputGain
from pam_control.references import RampIn, Reference
from pam_control.valves import P0_MPA

LOAD_KG = 1.0


def _itv_truth() -> tuple[float, float, float]:
    p = TwinPlant(params=ITV2030_PARAMS, noise_std_deg=0.0, quantise=False, seed=0)
    u = design_excitation("prbs", 12000, 0.3, seed=0)
    tr = run_excitation(p, u)
    fit = identify_delayed(tr.theta, tr.u, 0.005, 4)
    assert fit.K is not None and fit.wn is not None and fit.zeta is not None
    return fit.K, fit.wn, fit.zeta


def _lag_truth_ms(p: TwinParams) -> float:
    """The pair's pressure lag at P0 (ms): the mean of the filling and the exhausting one's."""
    fill = p.prop_band_mpa / valve_flow_rate_mpa_s(p, P0_MPA, True)
    exhaust = p.prop_band_mpa / valve_flow_rate_mpa_s(p, P0_MPA, False)
    return 0.5 * (fill + exhaust) * 1e3


def _cases() -> dict[str, tuple[Callable[[], Plant], dict[str, Any]]]:
    table1 = (27.8, 6.06, 0.714)
    d35 = replace(DEFAULT_PARAMS, dead_time_s=0.035)

    def twin(params: Any = DEFAULT_PARAMS) -> TwinPlant:
        return TwinPlant(seed=0, load_kg=LOAD_KG, params=params)

    def truth(
        sign: str, dead_ms: float, kwz: tuple[float, float, float], lag_ms: float = 0.0
    ) -> dict[str, Any]:
        return {
            "sign": sign,
            "dead_time_ms": dead_ms,
            "lag_ms": lag_ms,
            "K": kwz[0],
            "wn": kwz[1],
            "zeta": kwz[2],
        }

    def itv(params: Any = ITV2030_PARAMS) -> TwinPlant:
        return TwinPlant(seed=0, load_kg=LOAD_KG, params=params, name="twin-itv")

    g = 0.65
    itv_kwz = _itv_truth()
    itv_lag = _lag_truth_ms(ITV2030_PARAMS)
    itv55 = replace(ITV2030_PARAMS, dead_time_s=0.055)
    return {
        "twin": (twin, truth("normal", 0.0, table1)),
        "twin 35 ms": (lambda: twin(d35), truth("normal", 35.0, table1)),
        "twin gain -35%": (
            lambda: InputGain(twin(), g),
            truth("normal", 0.0, (table1[0] * g, table1[1], table1[2])),
        ),
        "twin 35 ms gain -35%": (
            lambda: InputGain(twin(d35), g),
            truth("normal", 35.0, (table1[0] * g, table1[1], table1[2])),
        ),
        "twin theta inverted": (lambda: InvertTheta(twin()), truth("inverted", 0.0, table1)),
        "twin stuck sensor": (lambda: StuckSensor(twin()), truth("normal", 0.0, table1)),
        # the server-side sign setting applied to the inverted rig: the reading negated again
        "twin theta inverted + sign setting": (
            lambda: InvertTheta(InvertTheta(twin())),
            truth("normal", 0.0, table1),
        ),
        "twin-itv": (itv, truth("normal", 20.0, itv_kwz, itv_lag)),
        "twin-itv 35 ms": (lambda: itv(itv55), truth("normal", 55.0, itv_kwz, itv_lag)),
        "twin-itv gain -35%": (
            lambda: InputGain(itv(), g),
            truth("normal", 20.0, (itv_kwz[0] * g, itv_kwz[1], itv_kwz[2]), itv_lag),
        ),
        "twin-itv theta inverted": (
            lambda: InvertTheta(
                TwinPlant(seed=0, load_kg=LOAD_KG, params=ITV2030_PARAMS, name="twin-itv")
            ),
            truth("inverted", 20.0, (math.nan,) * 3, itv_lag),
        ),
    }


def _guard_start(plant: Plant, preset_name: str) -> tuple[int | None, float, str | None]:
    """Start a run on ``plant`` with a preset and the live guard; (trip tick, |dtheta|, why)."""
    ctrl = make_controller(preset(preset_name).config)
    guard = SaturationGuard(plant.Ts)
    ref = RampIn(Reference(), plant.read(), 1.0)
    plant.reset()
    th0 = None
    th = 0.0
    for k in range(400):
        s = tick(k, plant, ctrl, ref)
        th0 = s.theta if th0 is None else th0
        th = s.theta
        why = guard.update(s.theta, s.ref, s.u, 2.0)
        if why is not None:
            return k, abs(th - th0), why
    return None, abs(th - (th0 or 0.0)), None


def _fmt(v: Any, f: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else format(v, f)
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--only", nargs="*", help="case names to run")
    args = ap.parse_args()
    ref = Reference("pure_sine", 20.0, 0.5)
    settings = CommissionSettings(reference=ref)
    out: list[dict[str, Any]] = []
    for name, (make, truth) in _cases().items():
        if args.only and name not in args.only:
            continue
        t0 = time.perf_counter()
        plant = make()
        r = run_commissioning(plant, settings)
        traces = r.pop("traces")
        wall = time.perf_counter() - t0
        center = r["window"]["center_deg"] if r["window"] else math.nan
        # the largest excursion of the true angle while the window applied (all stages up to
        # the small-amplitude verification), in the measured sense
        exc = 0.0
        for st, tr in traces.items():
            if st in ("verification", "preset_hardware") or st.startswith("verification_smoothed"):
                continue
            exc = max(exc, float(np.max(np.abs(tr.theta - center))))
        print(f"\n== {name}  ({wall:.1f} s wall)  ok={r['ok']}  failed={r['failed_stage']}")
        for st in r["stages"]:
            print(f"   {'PASS' if st['ok'] else 'FAIL'} {st['name']:15s} {st['message']}")
        m = r["model"] or {}
        print(
            f"   sign {r['sign']} (truth {truth['sign']}); dead time "
            f"{_fmt(r['dead_time_ms'])} ms "
            f"(truth {truth['dead_time_ms']:g}); lag {_fmt(m.get('lag_ms'), '.1f')} ms "
            f"(truth {truth['lag_ms']:.1f}); design model's delay {_fmt(m.get('nk'))} ticks"
        )
        for key in ("K", "K_arx", "wn", "zeta"):
            got, tv = m.get(key), truth["K" if key == "K_arx" else key]
            err = (got / tv - 1.0) * 100.0 if got is not None and not math.isnan(tv) else math.nan
            pct = _fmt(err, "+.1f")
            print(f"   {key:5s} {_fmt(got, '.3f'):>8s}  truth {_fmt(tv, '.3f'):>8s}  ({pct} %)")
        print(
            f"   max |theta - rest| while windowed: {exc:.2f} deg (window +/- "
            f"{settings.half_width_deg:g})"
        )
        v = r["verification"]
        if v:
            p = v.get("preset", {})
            print(
                f"   verification 0.5 Hz +/-20 deg: {v.get('controller_used', 'designed')} RMSE "
                f"{v['rmse_deg']:.3f} deg, "
                f"sat {v['saturated_fraction']:.1%}, |du| {v['mean_abs_du_v']:.4f} V | "
                f"preset RMSE {p.get('rmse_deg', math.nan):.3f}, sat "
                f"{p.get('saturated_fraction', math.nan):.1%}, |du| "
                f"{p.get('mean_abs_du_v', math.nan):.4f} | predicted "
                f"{v['predicted']['rmse_deg']:.3f}"
            )
            for sm in v.get("smoothed", []):
                print(
                    f"   smoother (noise x{sm['noise_factor']:g}): RMSE {sm['rmse_deg']:.3f}, sat "
                    f"{sm['saturated_fraction']:.1%}, |du| {sm['mean_abs_du_v']:.4f} V"
                )
            s = v["small"]
            print(
                f"   small amplitude: RMSE {s['rmse_deg']:.3f}, "
                f"sat {s['saturated_fraction']:.1%},"
                f" |du| {s['mean_abs_du_v']:.4f} V"
            )
        out.append({"case": name, "truth": truth, "max_excursion_deg": exc, "wall_s": wall, **r})
    print("\n== the live guard: Start on an inverted rig from rest (the server's 1 s start ramp)")
    print(f"   {'plant':26s} {'preset':10s} {'trip tick':>9s} {'t (s)':>6s} {'|dtheta| deg':>12s}")
    for pname, mk in (
        ("twin theta inverted", lambda: InvertTheta(TwinPlant(seed=1))),
        (
            "twin 35 ms theta inverted",
            lambda: InvertTheta(
                TwinPlant(seed=1, params=replace(DEFAULT_PARAMS, dead_time_s=0.035))
            ),
        ),
        ("twin-itv theta inverted", lambda: InvertTheta(TwinPlant(seed=1, params=ITV2030_PARAMS))),
        ("twin valves swapped", lambda: InvertInput(TwinPlant(seed=1))),
    ):
        for pre in ("hardware", "baseline", "safe"):
            k, moved, reason = _guard_start(mk(), pre)
            kk = "-" if k is None else str(k)
            ts = "-" if k is None else f"{k * 0.005:.3f}"
            print(f"   {pname:26s} {pre:10s} {kk:>9s} {ts:>6s} {moved:12.1f}")
            out.append(
                {
                    "guard": pname,
                    "preset": pre,
                    "trip_tick": k,
                    "moved_deg": moved,
                    "reason": reason,
                }
            )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=str)


if __name__ == "__main__":
    main()
