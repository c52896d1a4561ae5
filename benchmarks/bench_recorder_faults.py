"""The recorder failing under a live run: a full disk (a file-size limit) and a stopped loop.

Against a real ``pam-control serve`` (the twin, the loop in its own process, recording on):

0. **Baseline.** The same commands on a healthy store (reply times on a shared machine).
1. **Full disk during a run.** A run is started and recorded for ``--settle`` s; then the loop
   process's file-size limit is set to 0 bytes (``prlimit``, RLIMIT_FSIZE: every ``write()`` to
   the database fails with EFBIG, as on a full disk). Printed: the time until the ``recording``
   alarm is in ``/api/status`` (polled every 5 ms), the loop's rate over ``--fault`` s of the
   fault (ticks/s from ``/api/status`` k and the wall clock) beside the same length before it,
   its lateness p99, the lost count the alarm gives at its first and last poll, ``POST
   /api/stop``'s and the main port's ``POST /api/estop``'s reply times while the disk is still
   full, and the lost count the recorder keeps (``recorder.last_run.samples_lost``, since the
   file never takes the run's end) against the truth (run ticks - ticks stored).
2. **Full disk at start.** ``POST /api/start`` with a label on the full disk: its reply time
   and ``db_run_id``; the disk comes back mid-run: the run's row, its ``samples_dropped``
   against the truth.
3. **A stopped loop process.** SIGSTOP for ``--stop-s`` s mid-run, SIGCONT: the run's
   ``ticks_skipped`` against wall time / Ts - ticks recorded.

Usage::

    uv run python benchmarks/bench_recorder_faults.py [--settle 2] [--fault 5] [--stop-s 3]

Needs Linux and the right to set another process's limit (root). Exits 0 whatever the figures.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import signal
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server_common import Server

Ts = 0.005


class _SlowStartServer(Server):
    """:class:`Server` that waits up to 180 s for start-up (a loaded machine imports slowly)
    and ends its process if it never comes up."""

    def __init__(self, env: dict[str, str], args: list[str]) -> None:
        import contextlib
        import subprocess
        import tempfile

        from bench_server_common import free_port

        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.ws = f"ws://127.0.0.1:{self.port}/ws"
        self.tmp = tempfile.TemporaryDirectory(prefix="pam-bench-")
        full = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
        full.update({"PAM_DB": str(Path(self.tmp.name) / "runs.db"), "PAM_ESTOP_PORT": "0"})
        full.update(env)
        main = "import sys; from pam_control.cli import main; sys.exit(main(sys.argv[1:]))"
        cmd = [sys.executable, "-c", main, "serve", "--port", str(self.port), *args]
        self.log = open(Path(self.tmp.name) / "server.log", "wb")  # noqa: SIM115
        root = Path(__file__).resolve().parent.parent
        self.proc = subprocess.Popen(cmd, cwd=root, env=full, stdout=self.log, stderr=self.log)
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and self.proc.poll() is None:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.base + "/healthz", timeout=1).status_code == 200:
                    return
            time.sleep(0.1)
        text = self.read_log()
        self.stop()
        raise RuntimeError("server did not start: " + text)


def _fsize(pid: int, soft: int) -> None:
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (soft, resource.RLIM_INFINITY))


def _alarm(st: dict[str, Any]) -> dict[str, Any] | None:
    for a in st.get("alarms") or []:
        if a.get("source") == "recording":
            return dict(a)
    return None


def _lost(a: dict[str, Any] | None) -> int | None:
    if a is None:
        return None
    m = re.search(r"(\d+) samples lost", str(a.get("reason")))
    return int(m.group(1)) if m else None


def _post(srv: Server, path: str, body: Any = None) -> tuple[float, dict[str, Any], int]:
    t0 = time.perf_counter()
    r = httpx.post(srv.base + path, json=body, timeout=30.0)
    ms = (time.perf_counter() - t0) * 1e3
    return ms, (r.json() if r.content else {}), r.status_code


def _rate(srv: Server, seconds: float) -> tuple[float, float]:
    """Ticks per second over ``seconds`` of wall time, and the loop's lateness p99 (ms)."""
    s0 = srv.status()
    t0 = time.monotonic()
    time.sleep(seconds)
    s1 = srv.status()
    t1 = time.monotonic()
    return (s1["k"] - s0["k"]) / (t1 - t0), float(s1["loop"]["lateness_p99_ms"])


def _wait(cond: Any, timeout_s: float = 30.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def _run(srv: Server, rid: int) -> dict[str, Any]:
    body: dict[str, Any] = httpx.get(f"{srv.base}/api/runs/{rid}", timeout=30).json()
    return body


def _wall_s(run: dict[str, Any]) -> float:
    def p(s: str) -> float:
        return datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()

    return p(run["stopped_at"]) - p(run["started_at"])


def healthy(srv: Server, settle: float) -> None:
    """The same commands on a healthy store: the baseline for the reply times below."""
    _post(srv, "/api/start")
    rate, p99 = _rate(srv, settle)
    stop_ms, _, _ = _post(srv, "/api/stop")
    estop_ms, _, _ = _post(srv, "/api/estop")
    _post(srv, "/api/reset")
    start_ms, _, _ = _post(srv, "/api/start", {"label": "healthy"})
    _post(srv, "/api/stop")
    _post(srv, "/api/reset")
    print("0. healthy store (baseline)")
    print(f"   loop rate {rate:.1f} ticks/s, lateness p99 {p99:.3f} ms")
    print(
        f"   POST /api/stop {stop_ms:.1f} ms, /api/estop {estop_ms:.1f} ms, "
        f"/api/start with a label {start_ms:.1f} ms"
    )


def full_disk_during_a_run(srv: Server, settle: float, fault: float) -> None:
    pid = srv.loop_pid()
    assert pid is not None
    _, started, _ = _post(srv, "/api/start")
    k_start = int(started["k"])
    rate0, p99_0 = _rate(srv, settle)
    _fsize(pid, 0)
    t0 = time.perf_counter()
    while _alarm(srv.status()) is None and time.perf_counter() - t0 < 30:
        time.sleep(0.005)
    alarm_ms = (time.perf_counter() - t0) * 1e3
    first = _lost(_alarm(srv.status()))
    rate1, p99_1 = _rate(srv, fault)
    last = _lost(_alarm(srv.status()))
    stop_ms, stopped, stop_code = _post(srv, "/api/stop")
    k_stop = int(stopped.get("k", -1))
    estop_ms, _, estop_code = _post(srv, "/api/estop")
    _wait(lambda: (srv.status().get("recorder") or {}).get("last_run") is not None)
    lr = (srv.status().get("recorder") or {}).get("last_run") or {}
    truth = (k_stop - k_start) - int(lr.get("ticks_recorded", 0))
    _fsize(pid, resource.RLIM_INFINITY)
    t1 = time.perf_counter()
    _wait(lambda: ((srv.status().get("recorder") or {}).get("last_run") or {}).get("stored"))
    stored_ms = (time.perf_counter() - t1) * 1e3
    lr2 = (srv.status().get("recorder") or {}).get("last_run") or {}
    row = _run(srv, int(lr2["db_run_id"])) if lr2.get("db_run_id") is not None else {}
    print("1. full disk (RLIMIT_FSIZE = 0) during a run")
    print(f"   alarm in /api/status after      {alarm_ms:8.1f} ms")
    print(f"   loop rate before / during fault {rate0:8.1f} / {rate1:.1f} ticks/s")
    print(f"   lateness p99 before / during    {p99_0:8.3f} / {p99_1:.3f} ms")
    print(f"   alarm's lost count, first/last  {first} / {last} (after {fault:g} s)")
    print(f"   POST /api/stop (disk full)      {stop_ms:8.1f} ms  HTTP {stop_code}")
    print(f"   POST /api/estop, main port      {estop_ms:8.1f} ms  HTTP {estop_code}")
    print(
        f"   lost ticks: recorder {lr.get('samples_lost')}  truth {truth}  "
        f"(run {k_stop - k_start} ticks, stored {lr.get('ticks_recorded')}, "
        f"row's end stored: {lr.get('stored')})"
    )
    print(
        f"   disk back after the stop: run {row.get('id')} stored in {stored_ms:.0f} ms: "
        f"ended {row.get('ended')}, ticks {row.get('ticks')}, samples_dropped "
        f"{row.get('samples_dropped')} (truth {truth}), incomplete {row.get('incomplete')}"
    )
    _post(srv, "/api/reset")


def full_disk_at_start(srv: Server, settle: float) -> None:
    pid = srv.loop_pid()
    assert pid is not None
    _fsize(pid, 0)
    start_ms, started, code = _post(srv, "/api/start", {"label": "full disk at start"})
    k_start = int(started.get("k", -1))
    time.sleep(settle)
    _fsize(pid, resource.RLIM_INFINITY)

    def dbid() -> int | None:
        rid = ((srv.status().get("recorder") or {}).get("run") or {}).get("db_run_id")
        return None if rid is None else int(rid)

    t0 = time.perf_counter()
    _wait(lambda: dbid() is not None)
    row_ms = (time.perf_counter() - t0) * 1e3
    rid = dbid()
    time.sleep(settle)
    _, stopped, _ = _post(srv, "/api/stop")
    k_stop = int(stopped["k"])
    assert rid is not None
    _wait(lambda: _run(srv, rid)["ended"] == "stopped")
    run = _run(srv, rid)
    print("2. full disk at start, back after", f"{settle:g} s")
    print(
        f"   POST /api/start with a label    {start_ms:8.1f} ms  HTTP {code}  "
        f"db_run_id {started.get('db_run_id')}"
    )
    print(f"   run's row created after lift    {row_ms:8.1f} ms  (id {rid})")
    print(
        f"   samples_dropped {run['samples_dropped']}  truth {(k_stop - k_start) - run['ticks']}"
        f"  ticks {run['ticks']}  incomplete {run['incomplete']}  label {run['label']!r}"
    )


def stopped_loop(srv: Server, stop_s: float) -> None:
    pid = srv.loop_pid()
    assert pid is not None
    _post(srv, "/api/start")
    time.sleep(1.0)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(stop_s)
    os.kill(pid, signal.SIGCONT)
    time.sleep(1.0)
    _post(srv, "/api/stop")
    rid = int(httpx.get(srv.base + "/api/runs").json()["runs"][0]["id"])
    _wait(lambda: _run(srv, rid)["ended"] == "stopped")
    run = _run(srv, rid)
    wall = _wall_s(run)
    print(f"3. loop process SIGSTOPped {stop_s:g} s mid-run")
    print(
        f"   ticks {run['ticks']}  wall {wall:.3f} s  ticks_skipped {run['ticks_skipped']}  "
        f"wall/Ts - ticks {wall / Ts - run['ticks']:.1f}  incomplete {run['incomplete']}  "
        f"samples_dropped {run['samples_dropped']}"
    )
    print(f"   reason: {run['incomplete_reason']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--settle", type=float, default=2.0)
    ap.add_argument("--fault", type=float, default=5.0)
    ap.add_argument("--stop-s", type=float, default=3.0)
    args = ap.parse_args()
    srv = _SlowStartServer({"PAM_RECORD": "true"}, ["--plant", "twin"])
    try:
        _wait(lambda: srv.status()["k"] > 100)
        healthy(srv, args.settle)
        full_disk_during_a_run(srv, args.settle, args.fault)
        full_disk_at_start(srv, args.settle)
        stopped_loop(srv, args.stop_s)
    finally:
        pid = srv.loop_pid()
        if pid is not None:
            _fsize(pid, resource.RLIM_INFINITY)
        srv.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
