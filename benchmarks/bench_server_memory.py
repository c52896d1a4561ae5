"""Memory of the live server over a long run: RSS with 10 WebSocket clients and REST polling.

Starts ``pam-control serve`` with a run in progress, keeps ``--clients`` clients reading the
stream and one poller on ``/api/status`` at 20 Hz for ``--duration`` seconds (default 600), and
samples the server's resident set size (/proc/PID/status VmRSS) every ``--every`` seconds. The
growth is measured from the first sample after ``--settle`` seconds (the sample history and the
timing window fill during the first minute and then stay the same size) to the end.

With the loop in its own process (the default) both processes are sampled: the web process
(uvicorn: REST, the WebSocket hub, the sample history) and the loop process (plant, controller,
recorder); ``--loop-process off`` measures the loop on a thread of the server process, as before.

Target (issue 4): growth < 10 MB over 10 minutes, per process and in total.

    uv run python benchmarks/bench_server_memory.py               # 10 minutes
    uv run python benchmarks/bench_server_memory.py --loop-process off
    uv run python benchmarks/bench_server_memory.py --duration 90 --settle 65
"""

from __future__ import annotations

import argparse
import asyncio
import time

from bench_server_common import ClientStats, Server, rest_poller, ws_client

Row = tuple[float, float, float]  # t (s), web process RSS, loop process RSS (MB; NaN: none)


async def _run(
    srv: Server, args: argparse.Namespace, loop_pid: int | None
) -> tuple[list[Row], int]:
    t0 = time.monotonic()
    stop_at = t0 + args.duration
    stats = [ClientStats() for _ in range(args.clients)]
    tasks = [asyncio.create_task(ws_client(srv.ws, stop_at, st)) for st in stats]
    tasks.append(asyncio.create_task(rest_poller(srv.base, 20.0, stop_at)))
    samples: list[Row] = []

    def sample() -> None:
        loop_rss = srv.rss_mb(loop_pid) if loop_pid else float("nan")
        samples.append((time.monotonic() - t0, srv.rss_mb(), loop_rss))
        t, web, lp = samples[-1]
        print(f"  t = {t:6.1f} s  RSS web {web:7.2f} MB  loop {lp:7.2f} MB", flush=True)

    while time.monotonic() < stop_at:
        sample()
        await asyncio.sleep(min(args.every, max(0.0, stop_at - time.monotonic())))
    await asyncio.gather(*tasks)
    sample()
    return samples, min(st.ticks for st in stats)


def _report(name: str, samples: list[tuple[float, float]], settle: float) -> float:
    ref = next((m for t, m in samples if t >= settle), samples[0][1])
    end = samples[-1][1]
    peak = max(m for _, m in samples)
    print(
        f"{name}: RSS {samples[0][1]:.1f} MB at start, {ref:.1f} MB after {settle:.0f} s, "
        f"{end:.1f} MB at {samples[-1][0]:.0f} s (peak {peak:.1f} MB): growth "
        f"{end - ref:+.2f} MB after settling"
    )
    return end - ref


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--duration", type=float, default=600.0, help="s (600)")
    ap.add_argument("--every", type=float, default=10.0, help="s between RSS samples (10)")
    ap.add_argument("--settle", type=float, default=65.0, help="s before the reference sample")
    ap.add_argument("--clients", type=int, default=10)
    ap.add_argument(
        "--loop-process", choices=("on", "off"), default="on", help="PAM_LOOP_PROCESS (on)"
    )
    args = ap.parse_args()
    if not 5.0 <= args.duration <= 86400.0:
        ap.error("--duration must be in [5, 86400] s")
    # the 60 s sample history and timing window fill first; a reference before that is not flat
    settle = min(args.settle, args.duration / 2)
    env = {"PAM_PLANT": "arx", "PAM_LOOP_PROCESS": "1" if args.loop_process == "on" else "0"}
    srv = Server(env, ["--autostart"])
    try:
        loop_pid = srv.loop_pid()
        samples, min_ticks = asyncio.run(_run(srv, args, loop_pid))
        status = srv.status()
    finally:
        srv.stop()
    mode = "loop process" if loop_pid else "loop in the server process"
    print(f"{mode}; {args.clients} clients, /api/status at 20 Hz, {args.duration:.0f} s")
    growth = [
        _report("web process" if loop_pid else "server", [(t, w) for t, w, _ in samples], settle)
    ]
    if loop_pid:
        growth.append(_report("loop process", [(t, lp) for t, _, lp in samples], settle))
        growth.append(_report("both", [(t, w + lp) for t, w, lp in samples], settle))
    print(
        f"{args.clients} clients, each >= {min_ticks} ticks; loop ticks {status['loop']['ticks']}, "
        f"overruns {status['loop']['overruns']}; target < 10 MB / 10 min: "
        f"{'met' if max(growth) < 10.0 else 'MISSED'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
