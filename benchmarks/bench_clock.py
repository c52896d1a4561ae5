"""The loop process's clock: plain sleep vs sleep-then-spin vs SCHED_FIFO vs CPU affinity.

Each variant is a fresh ``pam-control serve`` with the loop in its own process (the twin, a run
in progress, runs recorded), measured for ``--duration`` seconds with a bare Python loop
sleeping to 5 ms deadlines in a separate process in the same window (the machine's baseline),
once on the machine as it is (``quiet``) and once with ``--hogs`` busy processes competing for
the CPUs (``busy``). Reported: the loop's lateness (wake-up minus deadline) p50 / p99 / max and
overruns over the window (set to the duration), the loop process's CPU use, and the sleeper's.

Variants (settings of the loop process):

``sleep``           ``clock_nanosleep`` to each absolute deadline, normal scheduling
                    (``PAM_LOOP_RT_PRIORITY=0``)
``spin``            sleep to 0.5 ms before it, then spin (``PAM_LOOP_CLOCK=spin``)
``fifo``            ``sleep`` with the timing thread SCHED_FIFO 10 (``PAM_LOOP_RT_PRIORITY=10``,
                    the default where permitted)
``cpu1``            ``sleep`` with the timing thread pinned to CPU 1 (``PAM_LOOP_CPU=1``)
``fifo+cpu1``       both
``spin+fifo``       spin under SCHED_FIFO

SCHED_FIFO needs root or CAP_SYS_NICE (else the loop logs that it was not applied). Traffic
goes only to 127.0.0.1; every process started here is stopped at the end.

    uv run python benchmarks/bench_clock.py --duration 20
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_isolation import _result, _spawn
from bench_server_common import Server

_OFF = {"PAM_LOOP_RT_PRIORITY": "0"}
_FIFO = {"PAM_LOOP_RT_PRIORITY": "10"}
VARIANTS: dict[str, dict[str, str]] = {
    "sleep": {"PAM_LOOP_CLOCK": "sleep", **_OFF},
    "spin": {"PAM_LOOP_CLOCK": "spin", "PAM_LOOP_SPIN_US": "500", **_OFF},
    "fifo": {"PAM_LOOP_CLOCK": "sleep", **_FIFO},
    "cpu1": {"PAM_LOOP_CLOCK": "sleep", "PAM_LOOP_CPU": "1", **_OFF},
    "fifo+cpu1": {"PAM_LOOP_CLOCK": "sleep", "PAM_LOOP_CPU": "1", **_FIFO},
    "spin+fifo": {"PAM_LOOP_CLOCK": "spin", "PAM_LOOP_SPIN_US": "500", **_FIFO},
}

_HOG = "import time\nend = time.monotonic() + {d}\nwhile time.monotonic() < end:\n    pass\n"


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run(variant: str, hogs: int, duration: float) -> dict[str, Any]:
    env = {
        "PAM_LOOP_PROCESS": "1",
        "PAM_RECORD": "true",
        "PAM_TIMING_WINDOW_S": str(max(1.0, duration)),
        **VARIANTS[variant],
    }
    srv = Server(env, ["--plant", "twin", "--autostart"])
    procs: list[subprocess.Popen[str]] = []
    try:
        time.sleep(2.0)
        pid = int(httpx.get(srv.base + "/api/loop", timeout=30).json()["pid"])
        cpu0, t0 = _cpu_s(pid), time.monotonic()
        s0 = srv.status()["loop"]
        for _ in range(hogs):
            procs.append(
                subprocess.Popen([sys.executable, "-c", _HOG.format(d=duration)], text=True)
            )
        sleeper = _spawn("--role", "sleeper", "--duration", str(duration))
        base = _result(sleeper, duration + 30)
        for p in procs:
            p.wait(timeout=duration + 30)
        cpu1, t1 = _cpu_s(pid), time.monotonic()
        s1 = srv.status()["loop"]
        got = s1["process"]["clock"]  # what the timing thread was given, not what was asked
        return {
            "applied": f"{got['clock']}, FIFO {got['rt_priority']}, cpu {got['cpu']}",
            "p50_ms": s1["lateness_p50_ms"],
            "p99_ms": s1["lateness_p99_ms"],
            "max_ms": s1["lateness_max_ms"],
            "overruns": s1["overruns"] - s0["overruns"],
            "rate_hz": (s1["ticks"] - s0["ticks"]) / (t1 - t0),
            "cpu_pct": 100.0 * (cpu1 - cpu0) / (t1 - t0),
            "sleeper_p99_ms": base.get("p99_ms"),
            "sleeper_max_ms": base.get("max_ms"),
        }
    finally:
        for p in procs:
            with contextlib.suppress(OSError):
                p.kill()
        srv.stop()


def _f(v: Any, d: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="s per measurement")
    ap.add_argument("--hogs", type=int, default=os.cpu_count() or 2, help="busy processes")
    ap.add_argument("--only", default="", help="comma-separated variants")
    args = ap.parse_args()
    names = [n for n in (args.only.split(",") if args.only else VARIANTS) if n]
    print(
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; {args.duration:g} s each",
        flush=True,
    )
    print(
        "| load | clock | applied | lateness p50 ms | p99 ms | max ms | overruns | ticks/s | "
        "loop CPU % | sleeper p99 ms | sleeper max ms |\n" + "|---" * 11 + "|",
        flush=True,
    )
    for load, hogs in (("quiet", 0), (f"busy ({args.hogs} hogs)", args.hogs)):
        for name in names:
            r = run(name, hogs, args.duration)
            print(
                f"| {load} | {name} | {r['applied']} | {_f(r['p50_ms'])} | {_f(r['p99_ms'], 2)} | "
                f"{_f(r['max_ms'], 1)} | {r['overruns']} | {_f(r['rate_hz'], 1)} | "
                f"{_f(r['cpu_pct'], 1)} | {_f(r['sleeper_p99_ms'], 2)} | "
                f"{_f(r['sleeper_max_ms'], 1)} |",
                flush=True,
            )
    print(f"load average at the end {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
