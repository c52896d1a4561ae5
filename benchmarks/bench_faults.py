"""How fast each side notices the other's death (the loop in its own process).

``web``: a server (the twin, a run in progress, runs recorded) is killed with SIGKILL; the run's
end event in the database carries the loop process's wall time when it entered the safe state:
minus the kill's time, that is the detection. Also: the ticks between the last one stored and
the end (none may be missing), and when the loop process was gone.

``web-hang``: the web process is stopped with SIGSTOP for 2 s and continued; the run's end event
gives when the loop went to the safe state: minus the stop's time, that is the detection
(``PAM_WEB_TIMEOUT_S``, 1 s, plus at most a tick); the state after SIGCONT and the ticks stored.

``loop``: the loop process is killed with SIGKILL; this script polls ``/api/status`` every
millisecond and reads the WebSocket stream: the time to the first 503, and to the ``loop`` down
event. Then ``POST /api/loop/restart``: its duration, and the state the new loop is in.

Loopback only; every process started here is stopped at the end.

    uv run python benchmarks/bench_faults.py --repeat 5
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sqlite3
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server_common import Server


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1][0] != "Z"
    except (OSError, IndexError):
        return False


def web_kill() -> dict[str, Any]:
    srv = Server({"PAM_LOOP_PROCESS": "1", "PAM_RECORD": "true"}, ["--plant", "twin"])
    db = Path(srv.tmp.name) / "runs.db"
    try:
        loop_pid = int(httpx.get(srv.base + "/api/loop", timeout=30).json()["pid"])
        httpx.post(srv.base + "/api/start", timeout=30)
        time.sleep(1.5)
        t_kill = time.time()
        os.kill(srv.proc.pid, signal.SIGKILL)
        srv.proc.wait(10)
        while _alive(loop_pid) and time.time() - t_kill < 20:
            time.sleep(0.001)
        t_gone = time.time()
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            rid, ended, k_last = con.execute("SELECT id, ended, k_last FROM runs").fetchone()
            k_end, payload = con.execute(
                "SELECT k, payload FROM events WHERE run_id=? AND kind='run' ORDER BY seq DESC",
                (rid,),
            ).fetchone()
            n = con.execute("SELECT count(*) FROM samples WHERE run_id=?", (rid,)).fetchone()[0]
            k_first = con.execute("SELECT k_first FROM runs WHERE id=?", (rid,)).fetchone()[0]
        finally:
            con.close()
        end = json.loads(payload)
        return {
            "detect_ms": (end["wall_time"] - t_kill) * 1e3,
            "gone_ms": (t_gone - t_kill) * 1e3,
            "ended": ended,
            "missing": (k_last - k_first + 1) - n,
            "end_after_last": k_end - k_last,
            "reason": end.get("reason"),
        }
    finally:
        srv.stop()


def web_hang() -> dict[str, Any]:
    srv = Server({"PAM_LOOP_PROCESS": "1", "PAM_RECORD": "true"}, ["--plant", "twin"])
    db = Path(srv.tmp.name) / "runs.db"
    try:
        httpx.post(srv.base + "/api/start", timeout=30)
        time.sleep(1.5)
        t_stop = time.time()
        os.kill(srv.proc.pid, signal.SIGSTOP)
        time.sleep(2.0)
        os.kill(srv.proc.pid, signal.SIGCONT)
        st = httpx.get(srv.base + "/api/status", timeout=30).json()
        httpx.post(srv.base + "/api/stop", timeout=30)  # flushes the recorder
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            rid, ended, k_first, k_last = con.execute(
                "SELECT id, ended, k_first, k_last FROM runs"
            ).fetchone()
            payload = con.execute(
                "SELECT payload FROM events WHERE run_id=? AND kind='run' ORDER BY seq DESC",
                (rid,),
            ).fetchone()[0]
            n = con.execute("SELECT count(*) FROM samples WHERE run_id=?", (rid,)).fetchone()[0]
        finally:
            con.close()
        end = json.loads(payload)
        return {
            "detect_ms": (end["wall_time"] - t_stop) * 1e3,
            "ended": ended,
            "reason": end.get("reason"),
            "state_after": st.get("state"),
            "missing": (k_last - k_first + 1) - n,
        }
    finally:
        srv.stop()


def loop_kill() -> dict[str, Any]:
    srv = Server({"PAM_LOOP_PROCESS": "1", "PAM_RECORD": "true"}, ["--plant", "twin"])
    try:
        loop_pid = int(httpx.get(srv.base + "/api/loop", timeout=30).json()["pid"])
        httpx.post(srv.base + "/api/start", timeout=30)
        got: dict[str, float] = {}
        ready = threading.Event()

        def watch() -> None:
            with connect(srv.ws, open_timeout=10) as ws:
                ws.recv(timeout=10)
                ready.set()
                while True:
                    m = json.loads(ws.recv(timeout=20))
                    if m.get("type") == "event" and m.get("kind") == "loop":
                        got["event"] = time.time()
                        return

        t = threading.Thread(target=watch, daemon=True)
        t.start()
        ready.wait(10)
        time.sleep(1.0)
        with httpx.Client(base_url=srv.base, timeout=10) as c:
            c.get("/api/status")
            t_kill = time.time()
            os.kill(loop_pid, signal.SIGKILL)
            while True:
                r = c.get("/api/status")
                if r.status_code == 503:
                    t_503 = time.time()
                    reason = r.json()["loop"]["reason"]
                    break
                time.sleep(0.001)
            t.join(20)
            t0 = time.perf_counter()
            c.post("/api/loop/restart", timeout=60).raise_for_status()
            restart_s = time.perf_counter() - t0
            st = c.get("/api/status").json()
        return {  # (the new loop process ends with the server's stop)
            "status_503_ms": (t_503 - t_kill) * 1e3,
            "event_ms": (got.get("event", float("nan")) - t_kill) * 1e3,
            "reason": reason,
            "restart_s": restart_s,
            "state_after": st["state"],
            "alarm_after": st["alarms"][0]["reason"] if st["alarms"] else None,
        }
    finally:
        srv.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}", flush=True)
    webs = [web_kill() for _ in range(args.repeat)]
    for w in webs:
        print("kill -9 web:", json.dumps(w), flush=True)
    hangs = [web_hang() for _ in range(args.repeat)]
    for h in hangs:
        print("SIGSTOP web:", json.dumps(h), flush=True)
    loops = [loop_kill() for _ in range(args.repeat)]
    for lp in loops:
        print("kill -9 loop:", json.dumps(lp), flush=True)

    def med(rows: list[dict[str, Any]], key: str) -> str:
        v = [r[key] for r in rows]
        return f"median {statistics.median(v):.1f}, max {max(v):.1f}"

    print(f"web killed -> the loop's safe state (ms): {med(webs, 'detect_ms')}")
    print(f"web killed -> the loop process gone (ms): {med(webs, 'gone_ms')}")
    print(f"ticks missing from the stored runs: {sum(w['missing'] for w in webs)}")
    print(f"web stopped -> the loop's safe state (ms): {med(hangs, 'detect_ms')}")
    print(f"ticks missing from those runs: {sum(h['missing'] for h in hangs)}")
    print(f"loop killed -> /api/status 503 (ms): {med(loops, 'status_503_ms')}")
    print(f"loop killed -> the stream's loop event (ms): {med(loops, 'event_ms')}")
    print(f"restart (s): {med(loops, 'restart_s')}; state after: {loops[0]['state_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
