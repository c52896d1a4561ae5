"""Does a tune over REST disturb the live loop or the web side? Idle against tuning.

Usage: ``uv run python benchmarks/bench_tune_server.py [--seconds 20] [--budget 400]``

Starts ``pam-control serve --autostart --no-record`` (the twin, the loop in its own process) on
loopback, then twice for ``--seconds``: first idle, then while ``POST /api/tune`` runs (the
hardware preset on twin-itv, 4 variants, all six rows, a budget that outlasts the window). Each
time it reads the loop's tick timing from ``GET /api/status`` (lateness p99 and max over the
status window, overruns, skipped ticks: counters taken as differences) and times ``GET
/healthz`` round trips on the main port every 50 ms (the web process's event loop). The tune is
cancelled at the end. Asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from conftest import LiveServer


def _window(c: Any, seconds: float) -> dict[str, float]:
    t0 = c.get("/api/status").json()["loop"]
    rtt: list[float] = []
    late99: list[float] = []
    late_max = 0.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = time.perf_counter()
        c.get("/healthz")
        rtt.append(1e3 * (time.perf_counter() - s))
        tm = c.get("/api/status").json()["loop"]
        late99.append(tm["lateness_p99_ms"])
        late_max = max(late_max, tm["lateness_max_ms"])
        time.sleep(0.05)  # the sampling period of this measurement, not a wait for a state
    t1 = c.get("/api/status").json()["loop"]
    return {
        "healthz_p50_ms": statistics.median(rtt),
        "healthz_p99_ms": sorted(rtt)[int(0.99 * (len(rtt) - 1))],
        "healthz_max_ms": max(rtt),
        "late_p99_ms": max(late99),
        "late_max_ms": late_max,
        "overruns": t1["overruns"] - t0["overruns"],
        "skipped": t1["ticks_skipped"] - t0["ticks_skipped"],
        "ticks": t1["ticks"] - t0["ticks"],
    }


def main() -> None:
    """Measure and print."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--budget", type=int, default=400)
    args = ap.parse_args()
    srv = LiveServer(args=["--autostart", "--no-record"]).start()
    try:
        c = srv.client()
        time.sleep(3.0)  # let start-up settle before the idle window
        print(f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; {args.seconds:g} s windows")
        idle = _window(c, args.seconds)
        job = c.post("/api/tune", json={"plant": "twin-itv", "budget": args.budget}).json()
        busy = _window(c, args.seconds)
        view = c.get(f"/api/tune/{job['id']}").json()
        c.delete(f"/api/tune/{job['id']}", timeout=60)
        print(f"{'':<10}" + "".join(f"{k:>16}" for k in idle))
        for name, d in (("idle", idle), ("tuning", busy)):
            print(f"{name:<10}" + "".join(f"{v:>16.3f}" for v in d.values()))
        p = view["progress"]
        print(f"tune {view['state']}: {p['evaluations']} evaluations in the window, load "
              f"{os.getloadavg()[0]:.1f}")  # fmt: skip
    finally:
        srv.stop()


if __name__ == "__main__":
    main()
