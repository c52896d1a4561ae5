"""Commissioning over UDP: ``pam-control commission`` against the rig emulator, in real time.

The acceptance table of issue 21 over the real link: for the twin and twin-itv behind
``pam-control rig`` (its own 5 ms clock, real UDP on loopback), each wiring and fault the issue
names -- the default rig, 35 ms of dead time, an input gain 35 % low, theta inverted, a stuck
sensor, 5 % packet loss each way, and the inverted rig with the server-side sign setting
(``--invert-theta``) -- one ``pam-control commission --plant udp --yes --no-save --json F``
run. Prints each stage's pass/fail and message, the link's figures, the detected sign, dead
time, K, wn, zeta beside the truth, the largest excursion of theta from its rest the stages
report (``max_excursion_deg``, measured angle), and the verification figures of the designed
controller beside the built-in ``hardware`` preset.

The truth is that of ``benchmarks/bench_commission.py`` (Table I for the twin, the noiseless
identification for twin-itv) with the dead time the emulator adds. Wall-clock figures (link
rate, jitter, round trip) are this machine's, loaded or not: say which when quoting them.

Run: ``uv run python benchmarks/bench_commission_udp.py [--only NAME ...] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_commission import _fmt, _itv_truth

LOAD_KG = 1.0
PAM = os.path.join(os.path.dirname(sys.executable), "pam-control")
TABLE1 = (27.8, 6.06, 0.714)


def _cases() -> list[tuple[str, str, list[str], list[str], dict[str, Any]]]:
    """(name, plant, rig flags, commission flags, truth)."""
    itv = _itv_truth()
    out = []
    for plant, kwz, dead0 in (("twin", TABLE1, 0.0), ("twin-itv", itv, 20.0)):

        def truth(
            sign: str, dead: float, g: float = 1.0, kwz: tuple[float, float, float] = kwz
        ) -> dict[str, Any]:
            return {
                "sign": sign,
                "dead_time_ms": dead,
                "K": kwz[0] * g,
                "wn": kwz[1],
                "zeta": kwz[2],
            }

        out += [
            (f"{plant} default", plant, [], [], truth("normal", dead0)),
            (f"{plant} 35 ms", plant, ["--dead-time-ms", "35"], [], truth("normal", dead0 + 35)),
            (
                f"{plant} gain -35%",
                plant,
                ["--input-gain", "0.65"],
                [],
                truth("normal", dead0, 0.65),
            ),
            (
                f"{plant} theta inverted",
                plant,
                ["--wiring", "inverted-theta"],
                [],
                truth("inverted", dead0),
            ),
            (
                f"{plant} inverted + sign setting",
                plant,
                ["--wiring", "inverted-theta"],
                ["--invert-theta"],
                truth("normal", dead0),
            ),
            (
                f"{plant} stuck sensor",
                plant,
                ["--wiring", "stuck-sensor"],
                [],
                truth("normal", dead0),
            ),
            (f"{plant} 5% loss", plant, ["--drop", "0.05"], [], truth("normal", dead0)),
        ]
    return out


def _start_rig(plant: str, flags: list[str]) -> tuple[subprocess.Popen[str], str]:
    cmd = [PAM, "rig", "--port", "0", "--plant", plant]
    cmd += ["--load-kg", str(LOAD_KG), "--seed", "1", *flags]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        m = re.search(r"udp://(127\.0\.0\.1:\d+)", line)
        if m:
            return proc, m.group(1)
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"the rig emulator did not start: {' '.join(cmd)}")


def _run(name: str, plant: str, rig_flags: list[str], flags: list[str]) -> dict[str, Any]:
    rig, addr = _start_rig(plant, rig_flags)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "c.json"
            cmd = [PAM, "commission", "--plant", "udp"]
            cmd += ["--rig", addr, "--yes", "--no-save", "--json", str(out), *flags]
            t0 = time.monotonic()
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
            wall = time.monotonic() - t0
            if not out.exists():
                raise RuntimeError(f"{name}: no result (rc {p.returncode}): {p.stderr[-2000:]}")
            r: dict[str, Any] = json.loads(out.read_text())
            r["rc"] = p.returncode
            r["wall_s"] = wall
            return r
    finally:
        rig.terminate()
        try:
            rig.wait(10)
        except subprocess.TimeoutExpired:
            rig.kill()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="case names to run")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    results = []
    for name, plant, rig_flags, flags, truth in _cases():
        if args.only and name not in args.only:
            continue
        r = _run(name, plant, rig_flags, flags)
        print(
            f"\n== {name}  ({r['wall_s']:.0f} s wall, exit {r['rc']})  ok={r['ok']}  "
            f"failed={r.get('failed_stage')}"
        )
        for st in r["stages"]:
            print(f"   {'PASS' if st['ok'] else 'FAIL'} {st['name']:15s} {st['message']}")
        link = next((s for s in r["stages"] if s["name"] == "link"), None)
        if link:
            f = link["figures"]
            keys = [k for k in f if isinstance(f[k], (int, float))]
            print("   link: " + ", ".join(f"{k} {_fmt(f[k])}" for k in keys))
        exc = [s["figures"].get("max_excursion_deg") for s in r["stages"]]
        exc = [x for x in exc if isinstance(x, (int, float))]
        print(
            f"   max |theta - rest| reported: {_fmt(max(exc) if exc else None)} deg "
            f"(window +/- {(r.get('window') or {}).get('half_width_deg', '-')})"
        )
        m = r.get("model") or {}
        print(
            f"   sign {r.get('sign')} (truth {truth['sign']}); dead time "
            f"{_fmt(r.get('dead_time_ms'))} ms (truth {truth['dead_time_ms']:g}); lag "
            f"{_fmt(m.get('lag_ms'), '.1f')} ms; design model's delay {_fmt(m.get('nk'))} ticks"
        )
        for key in ("K", "K_arx", "wn", "zeta"):
            got, tv = m.get(key), truth["K" if key == "K_arx" else key]
            err = (got / tv - 1.0) * 100.0 if got is not None and not math.isnan(tv) else math.nan
            print(
                f"   {key:5s} {_fmt(got, '.3f'):>8s}  truth {_fmt(tv, '.3f'):>8s}  "
                f"({_fmt(err, '+.1f')} %)"
            )
        v = r.get("verification")
        if v and "rmse_deg" in v:
            p = v.get("preset", {})
            print(
                f"   verification: {v.get('controller_used', 'designed')} RMSE "
                f"{v['rmse_deg']:.3f} deg, "
                f"sat {v['saturated_fraction']:.1%}, |du| {v['mean_abs_du_v']:.4f} V | "
                f"preset RMSE {p.get('rmse_deg', math.nan):.3f}, sat "
                f"{p.get('saturated_fraction', math.nan):.1%}, |du| "
                f"{p.get('mean_abs_du_v', math.nan):.4f}"
            )
        results.append({"case": name, "truth": truth, **r})
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))


if __name__ == "__main__":
    main()
