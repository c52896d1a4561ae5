"""Isolation of the loop from the web side: attacks on a running server, in-process vs process.

For each mode (``thread``: ``PAM_LOOP_PROCESS=0``, the loop on a thread of the server process,
the way it was; ``process-normal``: the loop in its own process with normal scheduling;
``process``: the default, the loop process with its timing thread SCHED_FIFO where permitted) a
server is started (the twin, a run in progress, runs recorded), and each attack is replayed
against it for ``--duration`` seconds:

``idle``            nothing (the reference row)
``get-flood``       4 parallel clients fetching ``/api/samples?last=120000`` (the whole history)
``cross-site``      8 clients polling ``/api/status`` as another site's page would (403 each)
``body-1MB``        4 clients sending 1 MB bodies (refused with 413 before they are read)
``body-10MB``       the same with 10 MB
``ws-500+200``      500 WebSocket clients reading and 200 that never read (handshake only)
``idle-1100``       1,100 idle TCP connections (no request)
``dashboard``       the dashboard's own history fetch (``/api/samples?last=12000``) every 0.5 s

During every attack, in the same window: a bare Python loop sleeping to 5 ms deadlines in a
separate process (the machine's own baseline), and a monitor process that reads the WebSocket
stream (ticks lost: missing k or gap messages) and, halfway, presses e-stop the way the
dashboard does: ``POST /api/estop`` on the e-stop port when the server has one (the loop
process), else on the main port (its reply time; when the loop applied it: the e-stop event's
time stamp minus the send time, in ms and ticks; with the loop process also the loop's own
count, applied k minus the k when the request reached it). With an e-stop port it also presses
the main port's ``POST /api/estop`` 0.5 s later, on a kept-alive connection (its reply time:
what the e-stop costs without the port).

Loop figures: ticks/s from ``/metrics`` over the attack; lateness p99 from ``/api/status``,
whose window is set to a quarter of the attack (so it lies inside it; ``*`` marks a row where it
may not). Traffic goes only to 127.0.0.1; every client is bounded in count and time; the servers
and helper processes started here are stopped at the end.

    uv run python benchmarks/bench_isolation.py                 # 10 s per attack
    uv run python benchmarks/bench_isolation.py --duration 5 --only get-flood,dashboard
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import re
import resource
import socket
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server_common import Server

HERE = Path(__file__).resolve()
PERIOD_S = 0.005


# -- helper processes ---------------------------------------------------------------------------
def sleeper_main(duration: float) -> None:
    """The bare baseline: sleep to absolute 5 ms deadlines, report the lateness (ms)."""
    period = round(PERIOD_S * 1e9)
    nxt = time.monotonic_ns() + period
    end = nxt + round(duration * 1e9)
    late: list[int] = []
    overruns = 0
    while nxt < end:
        d = nxt - time.monotonic_ns()
        if d > 0:
            time.sleep(d / 1e9)
        now = time.monotonic_ns()
        lt = now - nxt
        late.append(lt)
        if lt >= period:
            overruns += 1
            nxt += (lt // period) * period
        nxt += period
    late.sort()
    n = len(late)
    print(
        json.dumps(
            {
                "p50_ms": late[n // 2] / 1e6,
                "p99_ms": late[min(n - 1, int(0.99 * n))] / 1e6,
                "max_ms": late[-1] / 1e6,
                "overruns": overruns,
            }
        )
    )


async def _monitor(base: str, duration: float, estop_at: float, port: int) -> dict[str, Any]:
    import websockets

    ws_url = base.replace("http://", "ws://") + "/ws"
    out: dict[str, Any] = {"ticks": 0, "missing": 0, "gaps": 0, "gap_ticks": 0}
    end = time.monotonic() + duration
    estop: dict[str, Any] = {}

    async def press() -> None:
        async with (
            httpx.AsyncClient(base_url=base, timeout=30) as c,
            httpx.AsyncClient(timeout=30) as d,  # made first: a client loads a TLS context
        ):
            # A connection made and kept alive first (as the dashboard's is): the press itself
            # is then one request on it, not a TLS-context load and a TCP handshake.
            await asyncio.sleep(max(0.0, estop_at - 1.0))
            await c.get("/healthz")
            await asyncio.sleep(max(0.0, estop_at - (time.monotonic() - t_start)))
            t_send = time.time()
            t0 = time.perf_counter()
            if port:  # a new TCP connection (the port closes each), as a browser's fetch
                r = await d.post(f"http://127.0.0.1:{port}/api/estop")
            else:
                r = await c.post("/api/estop")
            estop["reply_ms"] = (time.perf_counter() - t0) * 1e3
            estop["sent_at"] = t_send
            estop["status"] = r.status_code
            with contextlib.suppress(ValueError):
                estop["k"] = r.json().get("k")
            if port:
                await asyncio.sleep(0.5)
                t0 = time.perf_counter()
                r = await c.post("/api/estop")
                estop["main_reply_ms"] = (time.perf_counter() - t0) * 1e3

    t_start = time.monotonic()
    async with websockets.connect(ws_url, max_size=2**24, open_timeout=30) as ws:
        await ws.recv()  # hello
        task = asyncio.create_task(press())
        last_k: int | None = None
        while time.monotonic() < end:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=max(0.05, end - time.monotonic()))
            except TimeoutError:
                break
            m = json.loads(raw)
            t = m.get("type")
            if t == "samples":
                ks = m["k"]
                if last_k is not None and ks[0] > last_k + 1:
                    out["missing"] += ks[0] - last_k - 1
                last_k = ks[-1]
                out["ticks"] += len(ks)
            elif t == "gap":
                out["gaps"] += 1
                out["gap_ticks"] += int(m.get("dropped", 0))
                last_k = m["to_k"]
            elif (
                t == "event"
                and m.get("kind") == "alarm"
                and m.get("source") == "estop"
                and "event_k" not in estop
            ):
                estop["event_k"] = m["k"]
                estop["event_wall"] = m["wall_time"]
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait_for(task, 30)
    out["estop"] = estop
    return out


def monitor_main(base: str, duration: float, estop_at: float, port: int) -> None:
    """A WebSocket reader in its own process; it presses e-stop at ``estop_at`` s."""
    print(json.dumps(asyncio.run(_monitor(base, duration, estop_at, port))))


def _spawn(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, str(HERE), *args], stdout=subprocess.PIPE, text=True, cwd=HERE.parent
    )


def _result(p: subprocess.Popen[str], timeout: float) -> dict[str, Any]:
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


# -- attacks (asyncio, in this process; bounded by ``end``) ----------------------------------------
async def _get_flood(base: str, end: float) -> int:
    async def one() -> int:
        n = 0
        async with httpx.AsyncClient(base_url=base, timeout=30) as c:
            while time.monotonic() < end:
                async with c.stream("GET", "/api/samples", params={"last": 120000}) as r:
                    async for _ in r.aiter_raw(1 << 20):
                        pass
                n += 1
        return n

    return sum(await asyncio.gather(*(one() for _ in range(4))))


async def _cross_site(base: str, end: float) -> int:
    hdr = {"Origin": "http://evil.example", "Sec-Fetch-Site": "cross-site"}

    async def one() -> int:
        n = 0
        async with httpx.AsyncClient(base_url=base, timeout=30, headers=hdr) as c:
            while time.monotonic() < end:
                await c.get("/api/status")
                n += 1
        return n

    return sum(await asyncio.gather(*(one() for _ in range(8))))


async def _bodies(base: str, end: float, size: int) -> int:
    body = b"x" * size
    port = int(base.rsplit(":", 1)[1])

    async def one() -> int:
        n = 0
        while time.monotonic() < end:
            try:
                r, w = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                await asyncio.sleep(0.01)
                continue
            head = (
                "PATCH /api/controller HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                f"Content-Type: application/json\r\nContent-Length: {size}\r\n\r\n"
            ).encode()
            try:
                w.write(head)
                await w.drain()
                w.write(body)  # the server answers 413 and closes without reading it
                with contextlib.suppress(OSError, asyncio.TimeoutError):
                    await asyncio.wait_for(w.drain(), 2.0)
                with contextlib.suppress(OSError, asyncio.TimeoutError):
                    await asyncio.wait_for(r.read(4096), 2.0)
            except OSError:
                pass
            finally:
                w.close()
                with contextlib.suppress(Exception):
                    await w.wait_closed()
            n += 1
        return n

    return sum(await asyncio.gather(*(one() for _ in range(4))))


async def _ws_many(base: str, end: float, reading: int = 500, stalled: int = 200) -> int:
    import websockets

    ws_url = base.replace("http://", "ws://") + "/ws"
    port = int(base.rsplit(":", 1)[1])
    socks: list[socket.socket] = []

    async def reader() -> int:
        with contextlib.suppress(Exception):
            async with websockets.connect(ws_url, max_size=2**24, open_timeout=30) as ws:
                while time.monotonic() < end:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(ws.recv(), max(0.05, end - time.monotonic()))
                return 1
        return 0

    loop = asyncio.get_running_loop()

    def stall() -> socket.socket | None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            s.settimeout(10)
            s.connect(("127.0.0.1", port))
            s.sendall(
                b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                b"Sec-WebSocket-Version: 13\r\n\r\n"
            )
            s.recv(12)
            return s
        except OSError:
            s.close()
            return None

    for _ in range(stalled):
        s = await loop.run_in_executor(None, stall)
        if s is not None:
            socks.append(s)
    try:
        ok = sum(await asyncio.gather(*(reader() for _ in range(reading))))
    finally:
        for s in socks:
            s.close()
    return ok + len(socks)


async def _idle(base: str, end: float, n: int = 1100) -> int:
    port = int(base.rsplit(":", 1)[1])
    conns = []
    for _ in range(n):
        try:
            conns.append(await asyncio.open_connection("127.0.0.1", port))
        except OSError:
            break
    await asyncio.sleep(max(0.0, end - time.monotonic()))
    for _, w in conns:
        w.close()
    return len(conns)


async def _dashboard(base: str, end: float) -> int:
    n = 0
    async with httpx.AsyncClient(base_url=base, timeout=30) as c:
        while time.monotonic() < end:
            t = time.monotonic()
            async with c.stream("GET", "/api/samples", params={"last": 12000}) as r:
                async for _ in r.aiter_raw(1 << 20):
                    pass
            n += 1
            await asyncio.sleep(max(0.0, 0.5 - (time.monotonic() - t)))
    return n


async def _nothing(base: str, end: float) -> int:
    await asyncio.sleep(max(0.0, end - time.monotonic()))
    return 0


ATTACKS: dict[str, Callable[[str, float], Awaitable[int]]] = {
    "idle": _nothing,
    "get-flood": _get_flood,
    "cross-site": _cross_site,
    "body-1MB": lambda b, e: _bodies(b, e, 1 << 20),
    "body-10MB": lambda b, e: _bodies(b, e, 10 << 20),
    "ws-500+200": _ws_many,
    "idle-1100": _idle,
    "dashboard": _dashboard,
}


# -- one attack against one server --------------------------------------------------------------
_METRIC = re.compile(r"^(pam_ticks_total|pam_overruns_total|pam_ticks_skipped_total) (\S+)$", re.M)


def _metrics(base: str) -> dict[str, float]:
    text = httpx.get(base + "/metrics", timeout=60).text
    return {m.group(1): float(m.group(2)) for m in _METRIC.finditer(text)}


def run_attack(srv: Server, name: str, duration: float) -> dict[str, Any]:
    base = srv.base
    httpx.post(base + "/api/start", timeout=30)
    time.sleep(1.0)
    m0 = _metrics(base)
    t0 = time.monotonic()
    sleeper = _spawn("--role", "sleeper", "--duration", str(duration))
    listener = httpx.get(base + "/api/loop", timeout=30).json().get("estop_port") or {}
    monitor = _spawn(
        "--role", "monitor", "--base", base, "--duration", str(duration), "--estop-at",
        str(duration / 2), "--estop-port", str(listener.get("port") or 0),
    )  # fmt: skip
    end = time.monotonic() + duration
    requests = asyncio.run(ATTACKS[name](base, end))
    base_late = _result(sleeper, duration + 30)
    mon = _result(monitor, duration + 60)
    st = httpx.get(base + "/api/status", timeout=60).json()
    m1 = _metrics(base)
    elapsed = time.monotonic() - t0
    loop = st["loop"]
    ticks = m1["pam_ticks_total"] - m0["pam_ticks_total"]
    es = mon.get("estop", {})
    applied_ms = (
        (es["event_wall"] - es["sent_at"]) * 1e3 if "event_wall" in es and "sent_at" in es else None
    )
    in_loop = None
    proc = loop.get("process")
    if isinstance(proc, dict):
        e = proc.get("estop", {})
        if e.get("applied"):
            in_loop = int(e["applied_k"]) - int(e["request_k"])
    return {
        "attack": name,
        "requests": requests,
        "ticks_per_s": ticks / elapsed,
        "overruns": m1["pam_overruns_total"] - m0["pam_overruns_total"],
        "skipped": m1["pam_ticks_skipped_total"] - m0["pam_ticks_skipped_total"],
        "p99_ms": loop.get("lateness_p99_ms"),
        "max_ms": loop.get("lateness_max_ms"),
        "window_inside": ticks >= loop.get("window_ticks", 0),
        "sleeper_p99_ms": base_late.get("p99_ms"),
        "sleeper_max_ms": base_late.get("max_ms"),
        "client_ticks": mon.get("ticks"),
        "lost": (mon.get("missing") or 0) + (mon.get("gap_ticks") or 0),
        "estop_applied_ms": applied_ms,
        "estop_in_loop_ticks": in_loop,
        "estop_reply_ms": es.get("reply_ms"),
        "estop_status": es.get("status"),
        "estop_via": "port" if listener.get("port") else "main",
        "main_reply_ms": es.get("main_reply_ms"),
    }


def _fmt(v: Any, d: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{d}f}" if isinstance(v, float) else str(v)


def _row(mode: str, r: dict[str, Any]) -> str:
    applied = r["estop_applied_ms"]
    ticks = None if applied is None else applied / (PERIOD_S * 1e3)
    star = "" if r["window_inside"] else "*"
    return (
        f"| {mode} | {r['attack']} | {_fmt(r['ticks_per_s'])} | {_fmt(r['p99_ms'], 2)}{star} | "
        f"{_fmt(r['sleeper_p99_ms'], 2)} | {r['lost']} | "
        f"{_fmt(applied)} ms ({_fmt(ticks)}) | {_fmt(r['estop_in_loop_ticks'])} | "
        f"{_fmt(r['estop_reply_ms'])} ms ({r['estop_via']}) | {_fmt(r['main_reply_ms'])} ms |"
    )


HEADER = (
    "| mode | attack | loop ticks/s | loop lateness p99 ms | sleeper p99 ms | ticks lost at "
    "a client | e-stop applied after send (ticks) | in-loop ticks (k applied - k arrived) | "
    "e-stop reply (path) | main port's reply |\n|---|---|---|---|---|---|---|---|---|---|"
)


def _raise_nofile(n: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < n:
        new = n if hard == resource.RLIM_INFINITY else min(n, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
    print(f"ulimit -n: {resource.getrlimit(resource.RLIMIT_NOFILE)[0]}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--role", choices=("main", "sleeper", "monitor"), default="main")
    ap.add_argument("--duration", type=float, default=10.0, help="s per attack")
    ap.add_argument("--base", default="")
    ap.add_argument("--estop-at", type=float, default=5.0)
    ap.add_argument("--estop-port", type=int, default=0, help="(monitor) the e-stop port")
    ap.add_argument("--only", default="", help="comma-separated attacks")
    ap.add_argument(
        "--modes",
        default="thread,process-normal,process",
        help="in order: thread (PAM_LOOP_PROCESS=0), process-normal (the loop process with "
        "normal scheduling, PAM_LOOP_RT_PRIORITY=0), process (the default: SCHED_FIFO where "
        "permitted)",
    )
    ap.add_argument("--json", default="", help="write the results here too")
    args = ap.parse_args()
    if args.role == "sleeper":
        sleeper_main(args.duration)
        return 0
    if args.role == "monitor":
        monitor_main(args.base, args.duration, args.estop_at, args.estop_port)
        return 0
    _raise_nofile(4096)  # 1,100 idle sockets + 700 WebSockets, here and in the servers
    names = [n for n in (args.only.split(",") if args.only else ATTACKS) if n]
    print(
        f"{len(names)} attacks x {args.duration:g} s, modes {args.modes}; "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    print(HEADER, flush=True)
    results: dict[str, list[dict[str, Any]]] = {}
    modes = {
        "thread": {"PAM_LOOP_PROCESS": "0"},
        "process-normal": {"PAM_LOOP_PROCESS": "1", "PAM_LOOP_RT_PRIORITY": "0"},
        "process": {"PAM_LOOP_PROCESS": "1"},
    }
    for label in args.modes.split(","):
        env = {
            **modes[label],
            "PAM_RECORD": "true",
            "PAM_HTTP_MAX_CONNECTIONS": "3000",
            "PAM_TIMING_WINDOW_S": str(max(1.0, args.duration / 4)),
        }
        srv = Server(env, ["--plant", "twin"])
        try:
            time.sleep(2.0)  # start-up transients are not the loop's
            results[label] = []
            for name in names:
                r = run_attack(srv, name, args.duration)
                results[label].append(r)
                print(_row(label, r), flush=True)
                time.sleep(1.0)
        finally:
            srv.stop()
    print(f"load average at the end {os.getloadavg()[0]:.2f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
