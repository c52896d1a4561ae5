"""Run-storage benchmark: loop lateness with and without recording, database size, CSV export.

Four parts, each against real components:

1. **Loop lateness, recording off vs on.** Starts a real ``pam-control serve`` (simulated twin,
   200 Hz) twice on a free loopback port, first with recording off (``PAM_RECORD=false``), then
   on (``PAM_DB`` in a temporary directory); each time ``--clients`` WebSocket clients read the
   whole stream (as the dashboard does), a run lasts ``--duration`` seconds (default 600: the
   issue's 10 minutes), and the loop's own timing (``/api/status``: lateness p50 / p99 / max over
   the whole run, overruns, ticks) is read at its end. The two runs are the baseline for each
   other: the ratio on-versus-off is the figure; absolute values on a shared 2-core machine are
   noise.
2. **Database size.** Bytes on disk (database + WAL) of the recorded run, per tick and per hour.
3. **CSV export of a 1-hour run.** ``--export-hours`` of ticks (default 1 h = 720,000) are made
   by the real tick function on the ARX plant and written through the run store (the writer
   thread, as live), then exported: by :func:`pam_control.runs.data.iter_csv_chunks` (what
   ``pam-control runs export`` does) and over HTTP from ``GET /api/runs/{id}/samples.csv`` on a
   server that is running a live run meanwhile; the live loop's lateness during the download is
   reported too.
4. **Storage layout, before and after, on one twin hour.** ``--layout-hours`` (default 1) of the
   live loop's tick (:func:`pam_control.loop.guarded_tick`) on the twin under the ``hardware``
   preset -- a 15 deg 0.5 Hz sine, a load step every minute, the amplitude changed every 5
   minutes -- made offline, faster than real time (about a minute for the hour: the tick is
   the same, only the clock is not waited for). The same ticks are then recorded by the
   schema-2 writer (``server/runs/storage.py`` and ``pam_control/runschema.py`` as they were before
   schema 3, loaded from git history) and by today's, in 5-tick commits (what the recorder
   commits every 25 ms at 200 Hz), each commit timed in the writer's own code (thread CPU
   time): bytes per tick, MB per rig-hour and write cost per tick before and after; the
   schema-3 file is read back and compared bit for bit. Then the packed layout at other chunk
   sizes, on the same ticks, for the choice of ``CHUNK_TICKS``.

Usage::

    uv run python benchmarks/bench_storage.py [--duration 600] [--clients 1]
        [--export-hours 1] [--layout-hours 1] [--skip-loop] [--skip-export] [--skip-layout]
        [--json out.json]

``--skip-loop --skip-export`` runs the layout part alone (a few minutes; no server).

Prints the figures; exits 0 whatever they are (a benchmark reports, it does not judge).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pam_control.controllers import TABLE2_GAINS, SlidingModeController  # noqa: E402
from pam_control.controllers.registry import make_controller, preset  # noqa: E402
from pam_control.loop import Sample, guarded_tick, tick  # noqa: E402
from pam_control.plants.arx import ArxPlant  # noqa: E402
from pam_control.plants.registry import make_plant  # noqa: E402
from pam_control.references import Reference  # noqa: E402
from pam_control.runs import chunks as samplechunks  # noqa: E402
from pam_control.runs.data import connect_ro, iter_csv_chunks, read_columns  # noqa: E402
from server.runs.storage import Retention, RunStore  # noqa: E402

Ts = 0.005


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``pam-control serve`` in a subprocess (settings through the ``PAM_`` environment)."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        base = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
        self.env = {**base, **env}
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> Server:
        cmd = [sys.executable, "-m", "pam_control.cli", "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port)]
        with self.log.open("ab") as fh:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=self.env, stdout=fh, stderr=fh)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log.read_text()[-2000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.url + "/healthz", timeout=1).json().get("ok"):
                    return self
            time.sleep(0.1)
        raise RuntimeError("server did not come up")

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)

    def call(self, method: str, path: str, body: Any = None) -> Any:
        r = httpx.request(method, self.url + path, json=body, timeout=30)
        r.raise_for_status()
        return r.json() if r.content else None


class Reader:
    """A WebSocket client reading everything (the dashboard's load), in a thread."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self.samples = 0
        self.gaps = 0
        self._stop = False
        self._connect = connect
        self._url = url.replace("http://", "ws://") + "/ws"
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        with contextlib.suppress(Exception), self._connect(self._url) as ws:
            self.ws = ws
            for raw in ws:
                if self._stop:
                    return
                if raw.startswith('{"type":"samples"'):
                    self.samples += json.loads(raw)["n"]
                elif '"gap"' in raw[:20]:
                    self.gaps += 1

    def close(self) -> None:
        self._stop = True
        with contextlib.suppress(Exception):
            self.ws.close()
        self.thread.join(5)


def loop_run(record: bool, duration_s: float, clients: int, work: Path) -> dict[str, Any]:
    """One run of ``duration_s`` with ``clients`` readers; the loop's timing at its end."""
    db = work / f"runs-{'on' if record else 'off'}.db"
    env = {
        "PAM_PLANT": "twin",
        "PAM_DB": str(db),
        "PAM_RECORD": "true" if record else "false",
        "PAM_TIMING_WINDOW_S": str(min(3600.0, max(1.0, duration_s))),
        "PAM_LOG_LEVEL": "warning",
    }
    with Server(env, work / "server.log") as srv:
        readers = [Reader(srv.url) for _ in range(clients)]
        time.sleep(1.0)
        k0 = srv.call("POST", "/api/start")["k"]
        assert srv.proc is not None
        cpu0, t0 = _cpu_s(srv.proc.pid), time.monotonic()
        time.sleep(duration_s)
        st = srv.call("GET", "/api/status")
        cpu = (_cpu_s(srv.proc.pid) - cpu0) / (time.monotonic() - t0)
        k1 = srv.call("POST", "/api/stop")["k"]
        time.sleep(0.5)
        listing = srv.call("GET", "/api/runs")
        run = listing["runs"][0] if record else None
        recorder = listing.get("recorder") if record else None
        for r in readers:
            r.close()
    loop = st["loop"]
    out: dict[str, Any] = {
        "record": record,
        "duration_s": duration_s,
        "ticks": k1 - k0,
        "rate_hz": loop.get("rate_hz"),
        "lateness_p50_ms": loop["lateness_p50_ms"],
        "lateness_p99_ms": loop["lateness_p99_ms"],
        "lateness_max_ms": loop["lateness_max_ms"],
        "compute_p99_ms": loop.get("compute_p99_ms"),
        "overruns": loop["overruns"],
        "clients": clients,
        "samples_per_client": [r.samples for r in readers],
        "gaps": sum(r.gaps for r in readers),
        # CPU of the whole server process per second of run: robust on a shared machine.
        "server_cpu_percent": 100.0 * cpu,
        "recorder": recorder,
    }
    if record:
        size = sum(p.stat().st_size for p in work.glob(db.name + "*"))
        out.update(
            {
                "stored_ticks": run["ticks"],
                "incomplete": run["incomplete"],
                "db_bytes": size,
                "bytes_per_tick": size / max(1, run["ticks"]),
                "mb_per_hour": size / max(1, run["ticks"]) * 720_000 / 1e6,
            }
        )
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def make_hour(db: Path, hours: float) -> tuple[int, int, float]:
    """Record ``hours`` of real ticks (ARX plant, ASMC) through the run store."""
    n = round(hours * 3600 / Ts)
    plant = ArxPlant(noise_std_deg=0.05, seed=1)
    ctrl = SlidingModeController(TABLE2_GAINS["asmc"])
    ref = Reference("mixed_sine", 20.0, 0.25)
    meta = {
        "plant": "arx",
        "controller": ctrl.config.to_dict(),
        "reference": ref.to_dict(),
        "Ts": Ts,
    }
    t0 = time.perf_counter()
    # Faster than real time (an hour in seconds): let the queue hold it all rather than drop.
    with RunStore(db, retention=Retention(None), max_backlog_s=1e7) as store:
        fut = store.begin_run(meta)
        chunk: list[Any] = []
        for k in range(n):
            chunk.append(tick(k, plant, ctrl, ref))
            if len(chunk) == 2000:
                store.on_samples(chunk)
                chunk = []
        store.on_samples(chunk)
        store.end_run("stopped")
        run_id = fut.result(60)
    return run_id, n, time.perf_counter() - t0


def export_bench(hours: float, work: Path) -> dict[str, Any]:
    db = work / "hour.db"
    run_id, n, t_make = make_hour(db, hours)
    size = sum(p.stat().st_size for p in work.glob("hour.db*"))
    # 1. the reader, as `pam-control runs export` uses it
    t0 = time.perf_counter()
    nbytes = 0
    with open(os.devnull, "w") as sink:
        for chunk in iter_csv_chunks(str(db), run_id):
            nbytes += len(chunk)
            sink.write(chunk)
    t_direct = time.perf_counter() - t0
    # 2. over HTTP, while the server runs a live (recorded) run on the same database
    env = {
        "PAM_PLANT": "twin",
        "PAM_DB": str(db),
        "PAM_RECORD": "true",
        "PAM_TIMING_WINDOW_S": "1",
        "PAM_LOG_LEVEL": "warning",
    }
    with Server(env, work / "server.log") as srv:
        srv.call("POST", "/api/start")
        time.sleep(2.0)
        # The same poll (1 s windows, twice a second) for as long before the download as the
        # direct export took, then during it: the "before" figures are the baseline.
        quiet = _poll(srv, lambda: None, max(5.0, t_direct))
        got = 0
        t_http = 0.0

        def download() -> None:
            nonlocal got, t_http
            t0 = time.perf_counter()
            with httpx.stream("GET", f"{srv.url}/api/runs/{run_id}/samples.csv", timeout=600) as r:
                r.raise_for_status()
                for part in r.iter_bytes():
                    got += len(part)
            t_http = time.perf_counter() - t0

        busy = _poll(srv, download, None)
        srv.call("POST", "/api/stop")
    return {
        "hours": hours,
        "ticks": n,
        "make_s": t_make,
        "db_bytes": size,
        "mb_per_hour": size / n * 720_000 / 1e6,
        "csv_bytes": nbytes,
        "direct_s": t_direct,
        "direct_rows_per_s": n / t_direct,
        "direct_mb_per_s": nbytes / t_direct / 1e6,
        "http_bytes": got,
        "http_s": t_http,
        "http_mb_per_s": got / t_http / 1e6 if t_http else None,
        "live_before": quiet,
        "live_during": busy,
    }


def _poll(srv: Server, work: Any, duration_s: float | None) -> dict[str, Any]:
    """Run ``work()`` in a thread (or wait ``duration_s``) polling the loop's 1 s figures."""
    p99: list[float] = []
    mx: list[float] = []
    first = srv.call("GET", "/api/status")["loop"]
    th = threading.Thread(target=work, daemon=True)
    t0 = time.monotonic()
    th.start()
    while th.is_alive() or (duration_s is not None and time.monotonic() - t0 < duration_s):
        time.sleep(0.5)
        lp = srv.call("GET", "/api/status")["loop"]
        p99.append(lp["lateness_p99_ms"])
        mx.append(lp["lateness_max_ms"])
    th.join()
    last = srv.call("GET", "/api/status")["loop"]
    p99.sort()
    return {
        "s": time.monotonic() - t0,
        "p99_1s_median_ms": p99[len(p99) // 2] if p99 else None,
        "p99_1s_worst_ms": p99[-1] if p99 else None,
        "max_ms": max(mx) if mx else None,
        "overruns": last["overruns"] - first["overruns"],
    }


# ------------------------------------------------------------------ 4. storage layout
def twin_recording(hours: float) -> tuple[list[Sample], float]:
    """``hours`` of the live tick on the twin (hardware preset), made as fast as it runs."""
    n = round(hours * 3600 / Ts)
    plant = make_plant("twin", seed=1)
    ctrl = make_controller(preset("hardware").config)
    k0 = 1000
    rows: list[Sample] = []
    t0 = time.perf_counter()
    ref = Reference("pure_sine", 15.0, 0.5)
    for i in range(n):
        if i % 12_000 == 6_000:  # a load step every minute (0, 1, 2, 3 kg)
            plant.set_load(float((i // 12_000) % 4))
        if i % 60_000 == 0:  # the amplitude changes every 5 minutes
            ref = Reference("pure_sine", (15.0, 10.0, 20.0)[(i // 60_000) % 3], 0.5)
        rows.append(guarded_tick(k0 + i, plant, ctrl, ref, k_ref=k0)[0])
    return rows, time.perf_counter() - t0


def v2_store_class() -> type[Any] | None:
    """The schema-2 ``RunStore`` (before sample chunks), loaded from git history; None without."""
    import types

    def show(rev: str, path: str) -> str:
        return subprocess.run(
            ["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout

    try:
        first = subprocess.run(
            ["git", "log", "--format=%H", "--reverse", "-S_v2_to_v3", "--",
             "pam_control/runschema.py"],
            cwd=ROOT, check=True, capture_output=True, text=True,
        ).stdout.split()[0]  # fmt: skip
        schema_src = show(f"{first}^", "pam_control/runschema.py")
        store_src = show(f"{first}^", "server/runs/storage.py")
    except (OSError, subprocess.CalledProcessError, IndexError):
        return None
    schema = types.ModuleType("pam_control._v2_runschema")
    sys.modules[schema.__name__] = schema  # before exec: its dataclasses look themselves up
    exec(schema_src.replace("from .loop import", "from pam_control.loop import"), schema.__dict__)
    store = types.ModuleType("server._v2_storage")
    sys.modules[store.__name__] = store
    for old, new in (
        ("from pam_control.runschema import", "from pam_control._v2_runschema import"),
        ("from .events import", "from server.port.events import"),
        ("from .jsonenc import", "from server.jsonenc import"),
    ):
        store_src = store_src.replace(old, new)
    exec(store_src, store.__dict__)
    assert schema.SCHEMA_VERSION == 2
    return store.RunStore  # type: ignore[no-any-return]


def _db_bytes(db: Path) -> int:
    """The database and its WAL (not a backup beside it)."""
    return sum(p.stat().st_size for p in (db, db.with_name(db.name + "-wal")) if p.exists())


def record_timed(store_cls: type[Any], db: Path, rows: list[Sample], per_commit: int = 5) -> dict:
    """Record ``rows`` with ``store_cls``'s writer code, ``per_commit`` ticks per commit.

    The writer's own methods run in this thread (no queue, no sleeping), so each commit's cost
    is the thread CPU time of ``_commit``: what the recorder's thread spends per tick, live.
    """
    from concurrent.futures import Future

    store = store_cls(db, retention=Retention(None))
    con = store._connect()
    store._con = con
    store._ino = store._file_id()
    meta = {"plant": "twin", "controller": preset("hardware").config.to_dict(), "Ts": Ts}
    fut: Future[int | None] = Future()
    store._begin(con, {**meta, "kind": "control"}, time.time(), fut, None)
    cpu = 0.0
    worst = 0.0
    for i in range(0, len(rows), per_commit):
        store._pending.extend(rows[i : i + per_commit])
        c0 = time.thread_time()
        store._commit(con)
        dt = time.thread_time() - c0
        cpu += dt
        worst = max(worst, dt)
    c0 = time.thread_time()
    store._end(con, "stopped", time.time(), None, len(rows), 0)
    cpu += time.thread_time() - c0
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    size = _db_bytes(db)
    return {
        "run_id": fut.result(0),
        "db_bytes": size,
        "bytes_per_tick": size / len(rows),
        "mb_per_hour": size / len(rows) * 720_000 / 1e6,
        "write_us_per_tick": cpu / len(rows) * 1e6,
        "worst_commit_ms": worst * 1e3,
    }


def migrate_timed(db: Path, rows: list[Sample], run_id: int) -> dict[str, Any]:
    """Open the schema-2 file with today's store (backup, then migration): time, size, exactness.

    Version 2 stored NaN as NULL: the check compares NaN as NaN, every other value bit for bit.
    """
    import numpy as np

    before = db.stat().st_size
    t0 = time.perf_counter()
    RunStore(db, retention=Retention(None)).open().close()
    dt = time.perf_counter() - t0
    con = connect_ro(db)
    try:
        k, cols = read_columns(con, run_id)
    finally:
        con.close()
    want = np.array(rows, dtype=np.float64)[:, 1:]
    got = np.column_stack([cols[c] for c in samplechunks.VALUE_COLUMNS])
    same = np.isnan(want) & np.isnan(got) | (want.view(np.uint64) == got.view(np.uint64))
    return {
        "s": dt,
        "bytes_before": before,
        "bytes_after": _db_bytes(db),
        "bit_exact_but_nan_payloads": bool(same.all() and len(k) == len(rows)),
    }


def chunk_sizes(rows: list[Sample], work: Path, sizes: tuple[int, ...]) -> list[dict[str, Any]]:
    """The packed layout at other chunk sizes: whole chunks into an SQLite file, its bytes."""
    import sqlite3

    import numpy as np

    a = np.array(rows, dtype=np.float64)
    out = []
    for size in sizes:
        db = work / f"chunks-{size}.db"
        con = sqlite3.connect(str(db), isolation_level=None)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute(
            "CREATE TABLE c (id INTEGER PRIMARY KEY, run_id INTEGER, k0 INTEGER, n INTEGER,"
            " data BLOB)"
        )
        con.execute("CREATE UNIQUE INDEX ci ON c(run_id, k0)")
        blobs = 0
        c0 = time.thread_time()
        con.execute("BEGIN")
        for i in range(0, len(a), size):
            k0 = int(a[i, 0])
            blob = samplechunks.pack_array(a[i : i + size, 1:], k0, Ts)
            blobs += len(blob)
            con.execute("INSERT INTO c (run_id, k0, n, data) VALUES (1,?,?,?)", (k0, size, blob))
        con.execute("COMMIT")
        cpu = time.thread_time() - c0
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        con.close()
        nbytes = db.stat().st_size
        out.append(
            {
                "chunk_ticks": size,
                "blob_bytes_per_tick": blobs / len(a),
                "bytes_per_tick": nbytes / len(a),
                "mb_per_hour": nbytes / len(a) * 720_000 / 1e6,
                "pack_us_per_tick": cpu / len(a) * 1e6,
            }
        )
    return out


def layout_bench(hours: float, work: Path) -> dict[str, Any]:
    import numpy as np

    rows, t_gen = twin_recording(hours)
    out: dict[str, Any] = {"hours": hours, "ticks": len(rows), "generate_s": t_gen}
    v2 = v2_store_class()
    if v2 is not None:
        out["v2"] = record_timed(v2, work / "layout-v2" / "runs.db", rows)
        out["migration"] = migrate_timed(work / "layout-v2" / "runs.db", rows, out["v2"]["run_id"])
    out["v3"] = record_timed(RunStore, work / "layout-v3" / "runs.db", rows)
    con = connect_ro(work / "layout-v3" / "runs.db")
    try:
        k, cols = read_columns(con, out["v3"]["run_id"])
    finally:
        con.close()
    want = np.array(rows, dtype=np.float64)
    got = np.column_stack([cols[c] for c in samplechunks.VALUE_COLUMNS])
    out["v3"]["bit_exact"] = bool(
        np.array_equal(k, want[:, 0].astype(np.int64))
        and np.array_equal(got.view(np.uint64), want[:, 1:].view(np.uint64))
    )
    out["chunk_sizes"] = chunk_sizes(rows, work, (20, 100, 200, 400, 1000))
    return out


def print_layout(lay: dict[str, Any]) -> None:
    print(
        f"storage layout on a {lay['hours']:g}-hour twin recording ({lay['ticks']} ticks, the "
        f"hardware preset, made offline in {lay['generate_s']:.0f} s), 5 ticks per commit:"
    )
    print(
        f"  {'layout':<34} {'B/tick':>7} {'MB/rig-hour':>11} {'write us/tick':>13} {'worst ms':>8}"
    )
    for key, name in (("v2", "schema 2: a row per tick"), ("v3", "schema 3: packed chunks")):
        if key not in lay:
            print(f"  {name:<34} (not measured: no git history)")
            continue
        r = lay[key]
        print(
            f"  {name:<34} {r['bytes_per_tick']:>7.1f} {r['mb_per_hour']:>11.1f} "
            f"{r['write_us_per_tick']:>13.1f} {r['worst_commit_ms']:>8.2f}"
        )
    print(f"  schema 3 read back bit for bit: {lay['v3']['bit_exact']}")
    mig = lay.get("migration")
    if mig:
        print(
            f"  the schema-2 file migrated by today's store (backup first) in {mig['s']:.1f} s: "
            f"{mig['bytes_before'] / 1e6:.1f} -> {mig['bytes_after'] / 1e6:.1f} MB, every value "
            f"as stored (NaN as NaN): {mig['bit_exact_but_nan_payloads']}"
        )
    print(f"  packed chunks by size (CHUNK_TICKS = {samplechunks.CHUNK_TICKS}):")
    print(
        f"    {'ticks':>6} {'blob B/tick':>11} {'file B/tick':>11} {'MB/rig-hour':>11} "
        f"{'pack us':>8}"
    )
    for r in lay["chunk_sizes"]:
        print(
            f"    {r['chunk_ticks']:>6} {r['blob_bytes_per_tick']:>11.1f} "
            f"{r['bytes_per_tick']:>11.1f} {r['mb_per_hour']:>11.1f} {r['pack_us_per_tick']:>8.1f}"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--duration", type=float, default=600.0, help="s per loop run (default 600)")
    p.add_argument("--clients", type=int, default=1, help="WebSocket readers (default 1)")
    p.add_argument("--export-hours", type=float, default=1.0, help="hours of ticks to export")
    p.add_argument("--skip-loop", action="store_true")
    p.add_argument("--skip-export", action="store_true")
    p.add_argument("--layout-hours", type=float, default=1.0, help="hours of twin ticks")
    p.add_argument("--skip-layout", action="store_true")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench-storage-"))
    out: dict[str, Any] = {}
    try:
        if not args.skip_loop:
            off = loop_run(False, args.duration, args.clients, work)
            on = loop_run(True, args.duration, args.clients, work)
            out["loop"] = {"off": off, "on": on}
            print(
                f"loop at 200 Hz, {args.duration:g} s per run, {args.clients} WebSocket client(s):"
            )
            print(
                f"  {'recording':<10} {'ticks':>7} {'p50_ms':>7} {'p99_ms':>7} {'max_ms':>7} "
                f"{'overruns':>8} {'gaps':>5}"
            )
            for r in (off, on):
                print(
                    f"  {'on' if r['record'] else 'off':<10} {r['ticks']:>7} "
                    f"{r['lateness_p50_ms']:>7.3f} {r['lateness_p99_ms']:>7.3f} "
                    f"{r['lateness_max_ms']:>7.3f} {r['overruns']:>8} {r['gaps']:>5}"
                )
            ratio = on["lateness_p99_ms"] / off["lateness_p99_ms"] if off["lateness_p99_ms"] else 0
            print(f"  p99 on / off = {ratio:.2f}")
            print(
                f"  server process CPU: {off['server_cpu_percent']:.1f} % off, "
                f"{on['server_cpu_percent']:.1f} % on"
            )
            rec = on.get("recorder") or {}
            print(
                f"  recorder: {rec.get('commits')} commits, last {rec.get('last_commit_ms')} ms, "
                f"max {rec.get('max_commit_ms')} ms, errors {rec.get('commit_errors')}"
            )
            print(
                f"  database: {on['db_bytes'] / 1e6:.2f} MB for {on['stored_ticks']} ticks "
                f"({on['bytes_per_tick']:.1f} B/tick) = {on['mb_per_hour']:.1f} MB per hour; "
                f"incomplete={on['incomplete']}"
            )
        if not args.skip_export:
            ex = export_bench(args.export_hours, work)
            out["export"] = ex
            print(
                f"CSV export of a {ex['hours']:g}-hour run ({ex['ticks']} ticks, recorded in "
                f"{ex['make_s']:.1f} s; database {ex['db_bytes'] / 1e6:.1f} MB = "
                f"{ex['mb_per_hour']:.1f} MB/h):"
            )
            print(
                f"  reader (runs export): {ex['direct_s']:.2f} s, "
                f"{ex['direct_rows_per_s'] / 1e3:.0f} k rows/s, {ex['direct_mb_per_s']:.1f} MB/s, "
                f"{ex['csv_bytes'] / 1e6:.1f} MB of CSV"
            )
            b, d = ex["live_before"], ex["live_during"]
            print(
                f"  HTTP samples.csv during a live run: {ex['http_s']:.2f} s, "
                f"{ex['http_mb_per_s']:.1f} MB/s"
            )
            print("  live loop lateness (1 s windows)   p99 median  p99 worst    max  overruns")
            for name, x in (("before (same poll, no export)", b), ("during the download", d)):
                print(
                    f"    {name:<31} {x['p99_1s_median_ms']:>10.3f} {x['p99_1s_worst_ms']:>10.3f}"
                    f" {x['max_ms']:>6.2f} {x['overruns']:>9}"
                )
        if not args.skip_layout:
            lay = layout_bench(args.layout_hours, work)
            out["layout"] = lay
            print_layout(lay)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
