"""Chaos as a habit: every attack on the stop path and the loop that we know of, on a real server.

For each attack a fresh server (the twin, the loop in its own process) starts a run; then:

1. an **idle window** (``--window`` s): the loop's ticks/s (from ``k`` in ``/api/status``) and
   its lateness p99 (the server's own percentile window, ``PAM_TIMING_WINDOW_S`` = the window);
2. the **attack** starts and, after a second, an **attack window** of the same length: the same
   figures; then E-STOP on the e-stop port (a new TCP connection, as a browser's fetch) and, after
   a restart of the run, E-STOP on the main port (a kept-alive connection, as the dashboard's):
   each reply's status and time (ms), and whether the loop then says ``safe``.

The attacks (docs/server.md, "safety under attack"):

``bad-origin``
    unauthenticated requests with ``Origin: http://x:1x`` (and three other malformed origins) to
    the e-stop port, 20 a second;
``slowloris``
    40 connections to the e-stop port trickling one byte every 50 ms, reopened as they close;
``dup-headers``
    requests with a duplicated ``Host`` or ``Origin`` (a foreign value first), 20 a second; the
    status of the first one is reported (it must not be 200);
``experiment``
    one valid experiment of 1900 gain changes at run tick 10 (refused with 422 since the fix:
    then the densest one the server accepts: 1900 changes, 16 at each tick);
``fsize``
    the loop process's file-size limit set to the database's size (``prlimit``): every write of
    the recorder fails with EFBIG; the run is started under it; after the window the limit is
    lifted and the run's record read back (its lost-tick count against ticks run - ticks stored);
``presets-fifo``
    the user presets file replaced by a FIFO and ``GET /api/controller/presets`` asked in a loop;
``sigstop``
    the loop process stopped for 3 s (SIGSTOP) in the attack window: not a rate attack (nothing
    ticks while stopped) but a hole: the run must say ``incomplete`` and count the missing ticks;
``ws-cross-site``
    a WebSocket upgrade with ``Sec-Fetch-Site: cross-site`` and no ``Origin`` (its status).

Goal (issue 19): during every attack >= 199 ticks/s and an e-stop reply <= 50 ms on both ports.
Loopback only; every loop is bounded by its window; every process started here is stopped.

    uv run python benchmarks/bench_chaos.py               # all attacks, 3 s windows
    uv run python benchmarks/bench_chaos.py --only slowloris,experiment --window 5
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import signal
import socket
import sqlite3
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server_common import Server

GOAL_TICKS_PER_S = 199.0
GOAL_REPLY_MS = 50.0


# -- helpers ---------------------------------------------------------------------------------------
def _raw(port: int, data: bytes, timeout: float = 2.0) -> bytes:
    """Send ``data`` on a new connection to 127.0.0.1:``port``; return what came back."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(data)
        out = b""
        with contextlib.suppress(OSError):
            while chunk := s.recv(4096):
                out += chunk
        return out


def _status_code(reply: bytes) -> int | None:
    try:
        return int(reply.split(b" ", 2)[1])
    except (IndexError, ValueError):
        return None


def _status(c: httpx.Client) -> dict[str, Any]:
    """``/api/status``, or ``{}`` when the main port does not answer within 10 s (an attack on
    the web process's event loop can do that: it is then the finding)."""
    with contextlib.suppress(httpx.HTTPError, ValueError):
        body: dict[str, Any] = c.get("/api/status", timeout=10).json()
        return body
    return {}


def _db_k(db: Path) -> int | None:
    """The last tick the recorder stored (read-only): the loop's k when the main port hangs."""
    with contextlib.suppress(sqlite3.Error):
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            row = con.execute("SELECT max(k) FROM samples").fetchone()
            return None if row is None or row[0] is None else int(row[0])
        finally:
            con.close()
    return None


class Window:
    """The loop's ticks/s and lateness p99 over ``seconds`` (from ``/api/status``)."""

    def __init__(self, c: httpx.Client, seconds: float, db: Path) -> None:
        s0, d0 = _status(c), _db_k(db)
        t0 = time.monotonic()
        time.sleep(seconds)
        s1, d1 = _status(c), _db_k(db)
        dt = time.monotonic() - t0
        self.ticks_per_s: float | None = None
        self.p99_ms: float | None = None
        self.source = "status"
        if "k" in s0 and "k" in s1:
            self.ticks_per_s = (int(s1["k"]) - int(s0["k"])) / dt
            self.p99_ms = s1["loop"].get("lateness_p99_ms")
        elif d0 is not None and d1 is not None:  # the main port hung: the recorder's k
            self.ticks_per_s = (d1 - d0) / dt
            self.source = "database"
        self.status = s1


def _estop_port(c: httpx.Client) -> int | None:
    info = c.get("/api/loop").json().get("estop_port") or {}
    return int(info["port"]) if info.get("port") else None


def _press_port(port: int | None) -> dict[str, Any]:
    if port is None:
        return {"status": None, "ms": None}
    # The client is made first (it loads a TLS context, ~50 ms); the press is then a new TCP
    # connection and one request, as a browser's fetch to a port that closes each connection.
    with httpx.Client(timeout=15) as d:
        t0 = time.perf_counter()
        try:
            r = d.post(f"http://127.0.0.1:{port}/api/estop")
            return {"status": r.status_code, "ms": (time.perf_counter() - t0) * 1e3}
        except httpx.HTTPError as exc:
            return {"status": type(exc).__name__, "ms": (time.perf_counter() - t0) * 1e3}


def _press_main(c: httpx.Client) -> dict[str, Any]:
    t0 = time.perf_counter()
    try:
        r = c.post("/api/estop", timeout=15)
        return {"status": r.status_code, "ms": (time.perf_counter() - t0) * 1e3}
    except httpx.HTTPError as exc:
        return {"status": type(exc).__name__, "ms": (time.perf_counter() - t0) * 1e3}


def _state(c: httpx.Client, want: str = "safe", within_s: float = 1.0) -> str:
    """The loop's state, waiting up to ``within_s`` for ``want`` (the web side's status snapshot
    follows the loop's within a push)."""
    end = time.monotonic() + within_s
    state = "?"
    while True:
        with contextlib.suppress(httpx.HTTPError, ValueError, KeyError):
            state = str(c.get("/api/status", timeout=10).json()["state"])
        if state == want or time.monotonic() > end:
            return state
        time.sleep(0.02)


# -- attacks: each runs in a thread until ``stop`` is set ------------------------------------------
BAD_ORIGINS = ("http://x:1x", "http://x:99999", "http://[::1", "http://a:1:2")


def _bad_origin(srv: Server, port: int | None, stop: threading.Event, note: dict[str, Any]) -> None:
    assert port is not None
    i = 0
    while not stop.is_set():
        o = BAD_ORIGINS[i % len(BAD_ORIGINS)]
        req = f"POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1\r\nOrigin: {o}\r\n\r\n".encode()
        with contextlib.suppress(OSError):
            code = _status_code(_raw(port, req, 1.0))
            note.setdefault("first_reply", code)
        i += 1
        stop.wait(0.05)
    note["sent"] = i


def _slowloris(srv: Server, port: int | None, stop: threading.Event, note: dict[str, Any]) -> None:
    assert port is not None
    opened = [0]

    def one() -> None:
        while not stop.is_set():
            try:
                s = socket.create_connection(("127.0.0.1", port), timeout=1.0)
            except OSError:
                stop.wait(0.05)
                continue
            opened[0] += 1
            with s:
                head = b"POST /api/estop HTTP/1.1\r\nX-Slow: " + b"a" * 100000
                for b in head:
                    if stop.is_set():
                        return
                    try:
                        s.send(bytes([b]))
                    except OSError:
                        break
                    stop.wait(0.05)

    threads = [threading.Thread(target=one, daemon=True) for _ in range(40)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=5)
    note["connections_opened"] = opened[0]


def _dup_headers(
    srv: Server, port: int | None, stop: threading.Event, note: dict[str, Any]
) -> None:
    assert port is not None
    reqs = [
        b"POST /api/estop HTTP/1.1\r\nHost: evil.example\r\nHost: 127.0.0.1\r\n\r\n",
        (
            b"POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1\r\nOrigin: http://evil.example\r\n"
            b"Origin: http://127.0.0.1:" + str(srv.port).encode() + b"\r\n\r\n"
        ),
    ]
    i = 0
    while not stop.is_set():
        with contextlib.suppress(OSError):
            code = _status_code(_raw(port, reqs[i % 2], 1.0))
            note.setdefault(["dup_host_reply", "dup_origin_reply"][i % 2], code)
        i += 1
        stop.wait(0.05)


def _experiment_body(spread: bool) -> dict[str, Any]:
    # spread: the densest the server accepts, 16 at each tick (the boundary's bound) from tick 10
    events = [
        {"k": 10 + (i // 16 if spread else 0), "controller": {"lam": 10}} for i in range(1900)
    ]
    return {
        "controller": {"preset": "hardware"},
        "reference": {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.5},
        "duration_s": 30.0,
        "events": events,
    }


def _fsize(srv: Server, port: int | None, stop: threading.Event, note: dict[str, Any]) -> None:
    pid = srv.loop_pid()
    assert pid is not None
    db = Path(srv.tmp.name) / "runs.db"
    with httpx.Client(base_url=srv.base, timeout=30) as c:
        c.post("/api/stop")
        size = db.stat().st_size
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (size, size))
        t0 = time.perf_counter()
        r = c.post("/api/start")
        note["start_status"] = r.status_code
        note["start_ms"] = (time.perf_counter() - t0) * 1e3
        note["run_id"] = (r.json() if r.status_code == 200 else {}).get("run_id")
        t_limit = time.monotonic()
        while not stop.is_set():
            alarms = _status(c).get("alarms") or []
            if any("record" in json.dumps(a).lower() for a in alarms) and "alarm_ms" not in note:
                note["alarm_ms"] = (time.monotonic() - t_limit) * 1e3
                note["alarm"] = alarms[-1]
            stop.wait(0.02)
    with contextlib.suppress(OSError):
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY,) * 2)


def _presets_fifo(
    srv: Server, port: int | None, stop: threading.Event, note: dict[str, Any]
) -> None:
    path = Path(srv.tmp.name) / "runs.presets.json"
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    os.mkfifo(path)
    codes: list[Any] = []
    with httpx.Client(base_url=srv.base, timeout=3) as c:
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                codes.append(c.get("/api/controller/presets").status_code)
            except httpx.HTTPError as exc:
                codes.append(type(exc).__name__)
            note.setdefault("first_ms", (time.perf_counter() - t0) * 1e3)
            stop.wait(0.1)
    note["replies"] = sorted({str(x) for x in codes})
    # Unblock a reader still waiting on the FIFO (the old server), then remove it.
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
    path.unlink(missing_ok=True)


def _sigstop(srv: Server, port: int | None, stop: threading.Event, note: dict[str, Any]) -> None:
    pid = srv.loop_pid()
    assert pid is not None
    stop.wait(0.5)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(3.0)
    os.kill(pid, signal.SIGCONT)
    note["stopped_s"] = 3.0
    stop.wait()


def _ws_cross_site(
    srv: Server, port: int | None, stop: threading.Event, note: dict[str, Any]
) -> None:
    req = (
        b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        b"Sec-Fetch-Site: cross-site\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", srv.port), timeout=2) as s:
        s.sendall(req)
        with contextlib.suppress(OSError):
            note["upgrade_reply"] = _status_code(s.recv(64))
    stop.wait()


Attack = Callable[[Server, "int | None", threading.Event, dict[str, Any]], None]
ATTACKS: dict[str, Attack] = {
    "bad-origin": _bad_origin,
    "slowloris": _slowloris,
    "dup-headers": _dup_headers,
    "experiment": lambda *_: None,  # its own flow: _experiment_run
    "fsize": _fsize,
    "presets-fifo": _presets_fifo,
    "sigstop": _sigstop,
    "ws-cross-site": _ws_cross_site,
}


def _run_record(db: Path, run_id: Any) -> dict[str, Any]:
    """What the database holds of run ``run_id`` (read-only): ticks stored and the run's row."""
    out: dict[str, Any] = {}
    if run_id is None or not db.exists():
        return out
    with contextlib.suppress(sqlite3.Error):
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            out["stored"] = con.execute(
                "SELECT count(*) FROM samples WHERE run_id = ?", (run_id,)
            ).fetchone()[0]
        finally:
            con.close()
    return out


def _experiment_run(
    srv: Server, c: httpx.Client, port: int | None, window_s: float
) -> dict[str, Any]:
    """The experiment attack: post it, press E-STOP 0.3 s later (when its tick-10 events are due),
    the loop's rate over the window from the post; once on the port, once on the main port."""
    row: dict[str, Any] = {}
    note: dict[str, Any] = {}
    for press in ("estop_port", "estop_main"):
        c.post("/api/stop")
        s0 = _status(c)
        t0 = time.monotonic()
        r = c.post("/api/experiments", json=_experiment_body(False))
        note.setdefault("at_one_tick", r.status_code)
        if r.status_code == 422:
            note.setdefault("message", r.json().get("detail", r.text))
            r = c.post("/api/experiments", json=_experiment_body(True))
            note.setdefault("spread", r.status_code)
        time.sleep(0.3)
        row[press] = _press_port(port) if press == "estop_port" else _press_main(c)
        row["state_after_" + press.split("_")[1]] = _state(c)
        time.sleep(max(0.0, window_s - (time.monotonic() - t0)))
        s1 = _status(c)
        if press == "estop_port" and "k" in s0 and "k" in s1:
            row["ticks_per_s"] = (int(s1["k"]) - int(s0["k"])) / (time.monotonic() - t0)
            row["p99_ms"] = s1["loop"].get("lateness_p99_ms")
    row["note"] = note
    return row


def run_one(name: str, window_s: float) -> dict[str, Any]:
    # Recorded where the run's record is the finding, or the main port may hang (the k then).
    record = name in ("fsize", "sigstop", "presets-fifo")
    env = {
        "PAM_LOOP_PROCESS": "1",
        "PAM_RECORD": "true" if record else "false",
        "PAM_TIMING_WINDOW_S": str(max(1.0, window_s - 0.5)),
    }
    srv = Server(env, ["--plant", "twin"], start_timeout_s=120.0)  # a busy machine starts slowly
    row: dict[str, Any] = {"attack": name}
    try:
        with httpx.Client(base_url=srv.base, timeout=30) as c:
            port = _estop_port(c)
            c.post("/api/start")
            time.sleep(1.0)
            db = Path(srv.tmp.name) / "runs.db"
            idle = Window(c, window_s, db)
            row["idle_ticks_per_s"], row["idle_p99_ms"] = idle.ticks_per_s, idle.p99_ms
            if name == "experiment":
                row.update(_experiment_run(srv, c, port, window_s))
                return row
            stop = threading.Event()
            note: dict[str, Any] = {}
            th = threading.Thread(target=ATTACKS[name], args=(srv, port, stop, note), daemon=True)
            t_attack = time.monotonic()
            run0 = _status(c).get("run_id")
            th.start()
            time.sleep(1.0)
            att = Window(c, window_s, db)
            row["ticks_per_s"], row["p99_ms"] = att.ticks_per_s, att.p99_ms
            row["rate_from"] = att.source
            run_id = note.get("run_id") or att.status.get("run_id") or run0
            row["estop_port"] = _press_port(port)
            row["state_after_port"] = _state(c)
            with contextlib.suppress(httpx.HTTPError):
                c.post("/api/start", timeout=10)
            row["estop_main"] = _press_main(c)
            row["state_after_main"] = _state(c)
            stop.set()
            th.join(timeout=30)
            row["attack_s"] = time.monotonic() - t_attack
            row["note"] = note
            if record:
                time.sleep(1.5)  # the recorder's commit interval, then the run's row
                with contextlib.suppress(httpx.HTTPError, ValueError):
                    r = c.get(f"/api/runs/{run_id}", timeout=10).json()
                    row["run"] = {
                        key: r.get(key)
                        for key in (
                            "id",
                            "ticks",
                            "incomplete",
                            "samples_dropped",
                            "ticks_skipped",
                            "ticks_lost",
                            "end_reason",
                            "reason",
                        )
                        if key in r
                    }
                row["run"] = {
                    **row.get("run", {}),
                    **_run_record(db, run_id),
                }
    finally:
        srv.stop()
    return row


def _f(v: Any, d: int = 1) -> str:
    return f"{v:.{d}f}" if isinstance(v, float) else ("-" if v is None else str(v))


def _press(p: dict[str, Any]) -> str:
    return f"{p.get('status')} in {_f(p.get('ms'))} ms"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=3.0, help="idle and attack windows (s)")
    ap.add_argument("--only", default="", help="comma-separated attack names")
    ap.add_argument("--json", default="", help="write the rows here")
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(ATTACKS)
    for n in names:
        if n not in ATTACKS:
            ap.error(f"--only: unknown attack {n!r} (one of {', '.join(ATTACKS)})")
    rows = []
    print(
        "| attack | idle ticks/s | idle p99 ms | ticks/s | p99 ms | e-stop port | state | "
        "e-stop main | state | goal |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in names:
        r = run_one(n, args.window)
        rows.append(r)
        ok = (
            isinstance(r["ticks_per_s"], float)
            and (r["ticks_per_s"] >= GOAL_TICKS_PER_S or n == "sigstop")
            and all(
                r[p].get("status") == 200 and (r[p].get("ms") or 1e9) <= GOAL_REPLY_MS
                for p in ("estop_port", "estop_main")
            )
        )
        print(
            f"| {n} | {_f(r['idle_ticks_per_s'])} | {_f(r['idle_p99_ms'], 2)} | "
            f"{_f(r['ticks_per_s'])} | {_f(r['p99_ms'], 2)} | {_press(r['estop_port'])} | "
            f"{r['state_after_port']} | {_press(r['estop_main'])} | {r['state_after_main']} | "
            f"{'met' if ok else 'MISSED'} |",
            flush=True,
        )
    for r in rows:
        extra = {k: r[k] for k in ("note", "run") if r.get(k)}
        if extra:
            print(f"{r['attack']}: {json.dumps(extra, default=str)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
