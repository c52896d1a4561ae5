"""Run recording against a real ``pam-control serve`` process: a clean run, kill -9, identification.

Each test starts the server (uvicorn on 127.0.0.1, the simulated twin) with its own database in
a temporary directory, talks REST with httpx and reads the WebSocket stream with a real client,
and ends every process it started. Waiting for a run to last a few seconds is inherent in a real
200 Hz loop; no assertion is on a time.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import pid_alive, wait_until
from websockets.sync.client import connect

from pam_control.loop import TRACE_COLUMNS
from pam_control.runs import data as rundata
from pam_control.simulate import Trace

ROOT = Path(__file__).resolve().parents[2]
Ts = 0.005


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``pam-control serve --db DB`` in a subprocess; restartable on the same database."""

    def __init__(
        self, db: Path, log: Path, plant: str = "twin", env: dict[str, str] | None = None
    ) -> None:
        self.db = db
        self.log = log
        self.plant = plant
        self.env = dict(env or {})
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
        env["PAM_ESTOP_PORT"] = "0"  # a free port: port + 1 may be another test server's
        env.update(self.env)
        cmd = [sys.executable, "-m", "pam_control.cli", "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--plant", self.plant, "--db", str(self.db)]
        with self.log.open("ab") as fh:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fh, stderr=fh)
        deadline = time.monotonic() + 120.0  # a bound: a loaded machine imports slowly
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}): {self.log_text()}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.url + "/healthz", timeout=1.0).json().get("ok"):
                    return
            time.sleep(0.05)  # polling for start-up, not a timed assertion
        raise RuntimeError(f"server did not come up: {self.log_text()}")

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")[-3000:] if self.log.exists() else ""

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)
        self.proc = None

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.proc = None

    def call(self, method: str, path: str, body: Any = None, timeout: float = 10.0) -> Any:
        r = httpx.request(method, self.url + path, json=body, timeout=timeout)
        assert r.status_code < 300, (method, path, r.status_code, r.text)
        return r.json() if r.content else None


class Stream:
    """A WebSocket client on /ws collecting every samples frame and event, in a thread."""

    def __init__(self, url: str) -> None:
        self.url = url.replace("http://", "ws://") + "/ws"
        self.cols: dict[str, list[Any]] = {c: [] for c in TRACE_COLUMNS}
        self.events: list[dict[str, Any]] = []
        self.gaps: list[dict[str, Any]] = []
        self.lock = threading.Lock()
        self.ready = threading.Event()
        self.ws: Any = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self.ready.wait(10), "no hello from /ws"

    def _run(self) -> None:
        with contextlib.suppress(Exception), connect(self.url, open_timeout=10) as ws:
            self.ws = ws
            hello = json.loads(ws.recv(timeout=10))
            assert hello["type"] == "hello"
            self.ready.set()
            for raw in ws:  # ends when the socket closes (or the server dies)
                msg = json.loads(raw)
                with self.lock:
                    if msg["type"] == "samples":
                        for c in TRACE_COLUMNS:
                            self.cols[c].extend(msg[c])
                    elif msg["type"] == "event":
                        self.events.append(msg)
                    elif msg["type"] == "gap":
                        self.gaps.append(msg)

    @property
    def last_k(self) -> int:
        with self.lock:
            return self.cols["k"][-1] if self.cols["k"] else -1

    def wait_k(self, k: int, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.last_k < k and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.last_k >= k, (self.last_k, k)

    def trace(self, k0: int, k1: int) -> dict[str, np.ndarray]:
        """Streamed columns for ticks k0 <= k < k1 (None as NaN)."""
        with self.lock:
            ks = np.asarray(self.cols["k"])
            sel = (ks >= k0) & (ks < k1)
            return {
                c: np.asarray([np.nan if v is None else v for v in self.cols[c]], dtype=float)[sel]
                for c in TRACE_COLUMNS
            }

    def close(self) -> None:
        if self.ws is not None:
            with contextlib.suppress(Exception):
                self.ws.close()
        self.thread.join(5)


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    srv = Server(tmp_path / "runs.db", tmp_path / "server.log")
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


def _assert_same(stored: Trace | dict[str, np.ndarray], streamed: dict[str, np.ndarray]) -> None:
    for c in TRACE_COLUMNS:
        a = np.asarray(stored[c], dtype=float)
        b = streamed[c]
        assert a.shape == b.shape, c
        assert np.array_equal(a, b, equal_nan=True), c


def test_a_clean_5_s_run_is_stored_tick_for_tick(server: Server) -> None:
    ws = Stream(server.url)
    try:
        ref = {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.5, "offset_deg": 0.0}
        server.call("PUT", "/api/reference", ref)
        ctrl = server.call("GET", "/api/controller")
        t0 = time.monotonic()
        k0 = server.call("POST", "/api/start")["k"]
        time.sleep(2.5)  # the loop runs in real time
        kl = server.call("POST", "/api/load", {"mass_kg": 2.0})["k"]
        time.sleep(2.5)
        k1 = server.call("POST", "/api/stop")["k"]
        wall_s = time.monotonic() - t0  # from before the start's request to after the stop's
        ws.wait_k(k1 + 10)
        runs = server.call("GET", "/api/runs")
        assert runs["total"] == 1
        run = runs["runs"][0]
        print(
            f"\nclean run: start k={k0}, load k={kl}, stop k={k1}: loop ran {k1 - k0} ticks; "
            f"stored {run['ticks']} ticks k={run['k_first']}..{run['k_last']}, "
            f"ended {run['ended']}, incomplete {run['incomplete']}, gaps streamed {len(ws.gaps)}"
        )
        assert (run["k_first"], run["k_last"], run["ticks"]) == (k0, k1 - 1, k1 - k0)
        # About 5 s at 200 Hz: never more ticks than the wall time between the two requests holds
        # (a loaded machine makes the requests slower, so that is the bound, not 5 s).
        assert 200 < k1 - k0 <= wall_s / 0.005 + 1
        assert run["ended"] == "stopped"
        # Every tick is stored; a deadline the loop skipped on a loaded machine is a hole in
        # the run's time, flagged and counted (never silently "complete").
        assert run["samples_dropped"] == 0
        assert run["incomplete"] == (run["ticks_skipped"] > 0)
        assert run["plant"] == "twin"
        assert run["reference"]["amplitude_deg"] == 10.0 and run["reference"]["freq_hz"] == 0.5
        # the configuration in force at the start, whatever its kind
        assert run["controller"] == {k: v for k, v in ctrl.items() if k not in ("k", "preset")}
        csv = httpx.get(f"{server.url}/api/runs/{run['id']}/samples.csv", timeout=30).text
        tr = Trace.from_csv(io.StringIO(csv))
        assert np.array_equal(tr.k, np.arange(k0, k1))  # contiguous, exactly the loop's ticks
        if not ws.gaps:
            _assert_same(tr, ws.trace(k0, k1))  # bit for bit what was streamed
        detail = server.call("GET", f"/api/runs/{run['id']}")
        evs = [(e["kind"], e.get("action"), e["k"]) for e in detail["events"]]
        assert evs == [("run", "start", k0), ("load", None, kl), ("run", "stop", k1)]
        segs = detail["segments"]
        assert [(s["k_from"], s["k_to"]) for s in segs] == [(k0, kl), (kl, k1)]
        e = tr.e
        for s in segs:
            part = e[s["k_from"] - k0 : s["k_to"] - k0]
            assert s["rmse_deg"] == pytest.approx(math.sqrt(float(np.mean(part**2))), rel=1e-9)
    finally:
        ws.close()


def test_kill_9_mid_run_loses_at_most_100_ms(tmp_path: Path) -> None:
    # The loop in the server process (PAM_LOOP_PROCESS=0): it dies with it, and the run is
    # marked interrupted at the next start. With the loop process, see the test after this one.
    srv = Server(tmp_path / "runs.db", tmp_path / "server.log", env={"PAM_LOOP_PROCESS": "0"})
    srv.start()
    ws = None
    try:
        ws = Stream(srv.url)
        k0 = srv.call("POST", "/api/start")["k"]
        ws.wait_k(k0 + 300)  # 1.5 s into the run
        srv.kill9()
        ws.thread.join(10)  # the stream ends with the process
        streamed_last = ws.last_k
        streamed = ws.trace(k0, streamed_last + 1)
        srv.start()  # the same database
        runs = srv.call("GET", "/api/runs")
        run = runs["runs"][0]
        missing = streamed_last - run["k_last"]
        print(
            f"\nkill -9: run started k={k0}, last tick streamed k={streamed_last}, last stored "
            f"k={run['k_last']} ({run['ticks']} ticks): {missing} ticks = {missing * Ts * 1e3:.0f}"
            f" ms missing; listed as ended={run['ended']}, incomplete={run['incomplete']}"
        )
        assert run["ended"] == "interrupted" and run["incomplete"]
        assert "crash" in run["incomplete_reason"]
        assert run["k_first"] == k0 and run["ticks"] == run["k_last"] - k0 + 1
        assert 0 <= missing <= round(0.100 / Ts)  # at most the last 100 ms
        csv = httpx.get(f"{srv.url}/api/runs/{run['id']}/samples.csv", timeout=30).text
        tr = Trace.from_csv(io.StringIO(csv))
        n = len(tr)
        if not ws.gaps:
            _assert_same(tr, {c: v[:n] for c, v in streamed.items()})
        con = sqlite3.connect(f"file:{srv.db}?mode=ro", uri=True)
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        con.close()
        # and the database records on: a new run after the restart
        k2 = srv.call("POST", "/api/start")["k"]
        time.sleep(0.3)
        k3 = srv.call("POST", "/api/stop")["k"]

        def _recorded() -> bool:  # the recorder commits the run's end (at most a second)
            top = srv.call("GET", "/api/runs")["runs"][0]
            return bool(top["id"] == run["id"] + 1 and top["ended"] is not None)

        assert wait_until(_recorded)
        new = srv.call("GET", "/api/runs")["runs"][0]
        assert new["id"] == run["id"] + 1 and new["ended"] == "stopped"
        assert new["ticks"] == k3 - k2
    finally:
        if ws is not None:
            ws.close()
        srv.stop()


def test_kill_9_of_the_web_process_the_loop_ends_the_run_safe_and_records_it(
    tmp_path: Path,
) -> None:
    srv = Server(tmp_path / "runs.db", tmp_path / "server.log", env={"PAM_LOOP_PROCESS": "1"})
    srv.start()
    ws = None
    loop_pid = None
    try:
        ws = Stream(srv.url)
        loop_pid = int(srv.call("GET", "/api/loop")["pid"])
        k0 = srv.call("POST", "/api/start")["k"]
        ws.wait_k(k0 + 300)  # 1.5 s into the run
        assert srv.proc is not None
        web_pid = srv.proc.pid
        srv.kill9()
        ws.thread.join(10)  # the stream ends with the web process
        streamed_last = ws.last_k
        deadline = time.monotonic() + 20.0
        while pid_alive(loop_pid) and time.monotonic() < deadline:
            time.sleep(0.02)  # the loop process ends the run, commits it, and exits
        assert not pid_alive(loop_pid), "the loop process outlived its web process"
        loop_pid = None
        assert not list(Path("/dev/shm").glob(f"pam-loop-{web_pid}-*"))  # it unlinked the block
        con = sqlite3.connect(f"file:{srv.db}?mode=ro", uri=True)
        try:
            assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            rid, ended, incomplete, k_first, k_last, ticks = con.execute(
                "SELECT id, ended, incomplete, k_first, k_last, ticks FROM runs"
            ).fetchone()
            ks = [
                r[0] for r in con.execute("SELECT k FROM samples WHERE run_id=? ORDER BY k", (rid,))
            ]
            end = con.execute(
                "SELECT k, payload FROM events WHERE run_id=? AND kind='run' ORDER BY seq DESC",
                (rid,),
            ).fetchone()
        finally:
            con.close()
        end_ev = json.loads(end[1])
        print(
            f"\nkill -9 of the web process: run k={k0}.., last streamed k={streamed_last}, "
            f"stored k={k_first}..{k_last} ({ticks} ticks), ended={ended} at k={end[0]} "
            f"({end_ev['reason']})"
        )
        # the loop ran on, noticed, entered the safe state at a tick boundary and ended the run
        # there; the recorder, in the loop process, stored every tick up to it
        assert ended == "trip" and not incomplete
        assert end_ev["action"] == "trip" and "web process lost" in end_ev["reason"]
        assert k_first == k0 and k_last >= streamed_last and end[0] == k_last + 1
        assert ks == list(range(k0, k_last + 1)) and ticks == len(ks) == end_ev["ticks"]
        if not ws.gaps:  # what the stream showed is what was stored, bit for bit
            con = sqlite3.connect(f"file:{srv.db}?mode=ro", uri=True)
            try:
                n = streamed_last - k0 + 1
                stored = rundata.read_samples(con, rid, 0, n, 1, TRACE_COLUMNS)
            finally:
                con.close()
            nan = np.nan
            _assert_same(
                {
                    c: np.asarray([nan if v is None else v for v in stored[c]])
                    for c in TRACE_COLUMNS
                },
                ws.trace(k0, streamed_last + 1),
            )
        srv.start()  # the same database: the run stays as the loop ended it
        run = srv.call("GET", "/api/runs")["runs"][0]
        assert run["id"] == rid and run["ended"] == "trip" and not run["incomplete"]
    finally:
        if ws is not None:
            ws.close()
        srv.stop()
        if loop_pid is not None and pid_alive(loop_pid):
            os.kill(loop_pid, signal.SIGKILL)  # the loop process this test started


def test_identification_through_the_server_matches_the_cli(server: Server, tmp_path: Path) -> None:
    """Acceptance 4 of issue 7, on the twin, with a short (8 s) experiment."""
    duration = 8.0
    time.sleep(1.0)  # the twin settles at P0 (holding) after start-up
    res = server.call(
        "POST",
        "/api/identify",
        {"duration_s": duration, "seed": 0, "excitation": "prbs", "amplitude_v": 0.3},
        timeout=120,
    )
    assert res["state"] == "done", res
    fit_s = res["result"]["fit"]
    run_id = res["result"]["run_id"]
    out = tmp_path / "cli.json"
    cmd = [sys.executable, "-m", "pam_control.cli", "identify", "--plant", "twin"]
    cmd += ["--duration", str(duration), "--seed", "0", "--json", str(out)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=120)
    fit_c = json.loads(out.read_text())
    lines = []
    for key in ("K", "wn", "zeta"):
        s, c = fit_s[key], fit_c[key]
        sd = math.hypot(fit_s[f"{key}_std"], fit_c[f"{key}_std"])
        lines.append(
            f"{key}: server {s:.4f} ± {fit_s[key + '_std']:.4f}, "
            f"cli {c:.4f} ± {fit_c[key + '_std']:.4f}, diff {abs(s - c) / sd:.2f} sd"
        )
    print("\nidentify, server vs cli: " + "; ".join(lines))
    for key in ("K", "wn", "zeta"):
        sd = math.hypot(fit_s[f"{key}_std"], fit_c[f"{key}_std"])
        assert abs(fit_s[key] - fit_c[key]) <= 3.0 * sd, key
    # identify --run on the recorded run gives it again
    out2 = tmp_path / "run.json"
    cmd = [sys.executable, "-m", "pam_control.cli", "identify", "--run", str(run_id)]
    cmd += ["--db", str(server.db), "--json", str(out2)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, timeout=120)
    fit_r = json.loads(out2.read_text())
    for key in ("a", "b", "a_std", "b_std", "K", "wn", "zeta"):
        assert fit_r[key] == fit_s[key], key
    # switching the law to it is an event like any other, in the stream and in the run
    rec = {m["name"]: m for m in res["result"]["models"]}[res["result"]["recommended"]]
    ws = Stream(server.url)
    try:
        k0 = server.call("POST", "/api/start")["k"]
        m = rec["model"]
        body = {k: m[k] for k in ("a", "b", "a_std", "b_std", "run_id")}
        rep = server.call("PUT", "/api/model", {**body, "source": m["source"]})
        k1 = server.call("POST", "/api/stop")["k"]
        ws.wait_k(k1)
        assert wait_until(lambda: server.call("GET", "/api/runs")["runs"][0]["ended"] is not None)
        got = [e for e in ws.events if e["kind"] == "model"]
        fit_m = res["result"]["models"][0]
        print(
            f"identify run {run_id}: the fit is {'valid' if fit_m['valid'] else 'refused'} for "
            f"the law {fit_m['problems']}; switched to '{rec['name']}' "
            f"b = {rec['model']['b']} by PUT /api/model at k={rep['k']} (run k {k0}..{k1}); "
            f"model events streamed: {[(e['k'], e['model']['source']) for e in got]}"
        )
        assert len(got) == 1 and got[0]["k"] == rep["k"] and k0 <= rep["k"] <= k1
        run = server.call("GET", "/api/runs")["runs"][0]
        evs = server.call("GET", f"/api/runs/{run['id']}")["events"]
        assert [e["k"] for e in evs if e["kind"] == "model"] == [rep["k"]]
        assert server.call("GET", "/api/model")["a"] == m["a"]
    finally:
        ws.close()
