"""Compact recording (schema 3): every sample bit-exact through the packed chunks, v2 migrated.

A run's samples are ``sample_chunks`` rows (:mod:`pam_control.runs.chunks`): raw pieces while a
chunk fills, one packed chunk (predictions XORed out, byte-shuffled, zstd) once it is full. Here
every reader gives back, bit for bit, what the recorder was given -- NaN (its payload too),
-0.0, +-inf, subnormals, the largest doubles, values that break every prediction -- before the
run ends (raw pieces), after it ends (packed), after a crash (the next open packs the pieces),
and after a version-2 file written as the old writer wrote it is migrated. The last test kills
the loop process of a real server mid-run (``kill -9``) and counts the ticks lost.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import sqlite3
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import LiveServer, pid_alive, wait_until
from websockets.sync.client import connect

from pam_control.controllers.registry import make_controller, preset
from pam_control.loop import TRACE_COLUMNS, Sample, guarded_tick
from pam_control.plants.registry import make_plant
from pam_control.references import Reference
from pam_control.runs import chunks as samplechunks
from pam_control.runs import data as rundata
from pam_control.runs.schema import SCHEMA_VERSION, read_schema_version
from server.runs.storage import RunStore

Ts = 0.005
META = {"plant": "twin", "controller": {"type": "asmc_hw"}, "Ts": Ts}

#: Values no prediction holds for, and every class of double.
AWKWARD = [
    math.nan,
    -math.nan,
    struct.unpack("<d", struct.pack("<Q", 0x7FF8_0000_0000_0123))[0],  # a NaN payload
    struct.unpack("<d", struct.pack("<Q", 0xFFF0_0000_0000_0001))[0],  # a signalling NaN
    -0.0,
    0.0,
    math.inf,
    -math.inf,
    5e-324,  # the smallest subnormal
    -2.2250738585072009e-308,  # the largest negative subnormal
    1.7976931348623157e308,
    -1e300,
    3.0,
    2.0,
    1e-9,
]


def _bits(x: Any) -> int:
    return int(struct.unpack("<Q", struct.pack("<d", float(x)))[0])


def _twin_samples(n: int, k0: int) -> list[Sample]:
    """n ticks of the live loop's tick on the twin, the hardware preset, a load step."""
    plant = make_plant("twin", seed=3)
    ctrl = make_controller(preset("hardware").config)
    ref = Reference("pure_sine", 15.0, 0.5)
    out = []
    for k in range(k0, k0 + n):
        if k == k0 + n // 2:
            plant.set_load(3.0)
        out.append(guarded_tick(k, plant, ctrl, ref, k_ref=k0)[0])
    return out


def _awkward_samples(n: int, k0: int, seed: int = 0) -> list[Sample]:
    """Twin ticks with about a third of the values replaced by :data:`AWKWARD` ones."""
    rng = random.Random(seed)
    out = []
    for s in _twin_samples(n, k0):
        vals = [v if rng.random() < 0.65 else rng.choice(AWKWARD) for v in s[1:]]
        out.append(Sample(s.k, *vals))
    return out


def _assert_exact(got_k: np.ndarray, got: dict[str, np.ndarray], want: list[Sample]) -> None:
    assert got_k.tolist() == [s.k for s in want]
    for j, c in enumerate(TRACE_COLUMNS[1:], 1):
        g = got[c].view(np.uint64).tolist()
        w = [_bits(s[j]) for s in want]
        assert g == w, c
        # and as float.hex says it (what the issue asks: NaN, -0.0, inf kept)
        assert [float(x).hex() for x in got[c].tolist()] == [float(s[j]).hex() for s in want]


def _read(db: Path, rid: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    con = rundata.connect_ro(db)
    try:
        return rundata.read_columns(con, rid)
    finally:
        con.close()


def _kinds(db: Path, rid: int) -> list[int]:
    """The first byte of each of the run's chunks: RAW (0) pieces, PACKED (1) chunks."""
    con = rundata.connect_ro(db)
    try:
        q = "SELECT data FROM sample_chunks WHERE run_id=? ORDER BY k0"
        return [bytes(d)[0] for (d,) in con.execute(q, (rid,))]
    finally:
        con.close()


# ------------------------------------------------------------------ the codec itself
def test_a_chunk_packs_and_unpacks_every_double_bit_for_bit() -> None:
    rng = random.Random(1)
    for n in (1, 2, 7, samplechunks.CHUNK_TICKS):

        def value() -> float:
            return rng.choice(AWKWARD) if rng.random() < 0.5 else rng.gauss(0, 1e3)

        rows = [(1000 + i, *[value() for _ in range(12)]) for i in range(n)]
        want = np.array([[_bits(v) for v in r[1:]] for r in rows], dtype=np.uint64)
        for blob in (samplechunks.pack(rows, Ts), samplechunks.raw(rows)):
            got = samplechunks.decode(blob, n, 1000)
            assert np.array_equal(got.view(np.uint64), want)
    with pytest.raises(ValueError, match="is not 3 ticks"):
        samplechunks.decode(samplechunks.raw(rows[:2]), 3)
    with pytest.raises(ValueError, match="unknown sample chunk kind 9"):
        samplechunks.decode(b"\x09abc", 1)


def test_the_predictions_hold_on_the_live_tick_so_a_twin_chunk_is_small() -> None:
    # t = (k - k_ref) Ts, e = ref - theta, u = u_raw (unsaturated), u1/u2 = eq. (2): the writer
    # computes them that way, so their columns pack to (nearly) nothing.
    rows = _twin_samples(samplechunks.CHUNK_TICKS, 5000)
    blob = samplechunks.pack(rows, Ts)
    per_tick = len(blob) / len(rows)
    print(f"\na packed twin chunk: {per_tick:.1f} B/tick (v2: 134 B/tick)")
    assert per_tick < 44.4  # 32 MB per rig-hour
    assert all(s.e == s.ref - s.theta for s in rows)


# ------------------------------------------------------------------ through the recorder
def test_every_column_of_every_sample_round_trips_through_the_recorder(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    first = _awkward_samples(1000, 100, seed=2)
    after_gap = _awkward_samples(300, 1110, seed=3)  # k jumps: 1100..1109 never arrive
    want = first + after_gap
    with RunStore(db) as store:
        rid = store.begin_run(META).result(5)
        assert rid is not None
        for i in range(0, len(want), 5):  # 25 ms frames, as the hub hands them over
            store.on_samples(want[i : i + 5])
            if i % 40 == 0:
                assert store.flush()  # many commits: raw pieces while a chunk fills
        assert store.flush()
        # while the run is recorded: packed chunks and the open chunk's raw pieces
        kinds = _kinds(db, rid)
        assert samplechunks.RAW in kinds and samplechunks.PACKED in kinds
        _assert_exact(*_read(db, rid), want)
        store.end_run("stopped")
        assert store.flush()
    # ended: every chunk packed, none longer than CHUNK_TICKS, none across the gap
    assert set(_kinds(db, rid)) == {samplechunks.PACKED}
    k, cols = _read(db, rid)
    _assert_exact(k, cols, want)
    con = rundata.connect_ro(db)
    try:
        chunks = con.execute("SELECT k0, n FROM sample_chunks WHERE run_id=? ORDER BY k0", (rid,))
        spans = [(k0, k0 + n) for k0, n in chunks]
        assert all(b - a <= samplechunks.CHUNK_TICKS for a, b in spans)
        assert not any(a < 1110 < b for a, b in spans)
        # the view SQL tools use: one row per stored tick
        ks = [r[0] for r in con.execute("SELECT k FROM samples WHERE run_id=? ORDER BY k", (rid,))]
        assert ks == [s.k for s in want]
        run = rundata.get_run(con, rid)
        assert (run["ticks"], run["k_first"], run["k_last"]) == (1300, 100, 1409)
        # the other readers: the REST columns (None for non-finite), the CSV
        page = rundata.read_samples(con, rid, offset=0, limit=5000)
        for j, c in enumerate(TRACE_COLUMNS):
            exp = [s[j] if (j == 0 or math.isfinite(s[j])) else None for s in want]
            assert [None if v is None else _bits(v) if j else v for v in page[c]] == [
                None if v is None else _bits(v) if j else v for v in exp
            ], c
        stepped = rundata.read_samples(con, rid, offset=3, limit=50, step=7)
        assert stepped["k"] == [s.k for s in want if s.k >= 103 and (s.k - 100) % 7 == 0][:50]
    finally:
        con.close()
    csv = "".join(rundata.iter_csv_chunks(db, rid, chunk_rows=333)).splitlines()
    assert csv[0] == ",".join(TRACE_COLUMNS)
    assert csv[1:] == [rundata.format_csv_row(tuple(s))[:-1] for s in want]
    tr = rundata.load_run_trace(str(db), rid)
    _assert_exact(tr.k, {c: tr[c] for c in TRACE_COLUMNS[1:]}, want)


def test_a_failed_commit_loses_its_own_ticks_only_and_the_rest_stays_exact(
    tmp_path: Path,
) -> None:
    db = tmp_path / "runs.db"
    ticks = _awkward_samples(900, 0, seed=11)
    failed = {200, 395, 400}  # mid-chunk, the commit that would close a chunk, the one after
    with RunStore(db) as store:
        rid = store.begin_run(META).result(5)
        for i in range(0, len(ticks), 5):
            assert store.flush()
            if i in failed:
                store.fail_next_commit = sqlite3.OperationalError("disk I/O error")
            store.on_samples(ticks[i : i + 5])
        store.end_run("stopped")
        assert store.flush()
    want = [s for s in ticks if s.k - s.k % 5 not in failed]
    _assert_exact(*_read(db, rid), want)
    assert set(_kinds(db, rid)) == {samplechunks.PACKED}
    con = rundata.connect_ro(db)
    run = rundata.get_run(con, rid)
    con.close()
    assert run["samples_dropped"] == 15 and run["ticks"] == len(want) and run["incomplete"]


def test_a_crashed_run_keeps_its_raw_pieces_and_the_next_open_packs_them(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    want = _awkward_samples(530, 7, seed=5)
    store = RunStore(db).open()
    rid = store.begin_run(META).result(5)
    for i in range(0, len(want), 5):
        store.on_samples(want[i : i + 5])
        if i % 50 == 0:
            assert store.flush()
    # a kill: no end of run, no checkpoint, no close
    assert store.flush()
    store._q.put((6,))  # _STOP
    assert store._thread is not None
    store._thread.join(5)
    assert store._con is not None
    store._con.close()
    assert samplechunks.RAW in _kinds(db, rid)
    _assert_exact(*_read(db, rid), want)
    with RunStore(db) as again:
        assert again.interrupted_on_open == [rid]
    assert set(_kinds(db, rid)) == {samplechunks.PACKED}
    _assert_exact(*_read(db, rid), want)
    con = rundata.connect_ro(db)
    run = rundata.get_run(con, rid)
    con.close()
    e = [s.e for s in want if math.isfinite(s.e)]
    assert run["ended"] == "interrupted" and run["ticks"] == len(want)
    assert run["rmse_deg"] == math.sqrt(sum(x * x for x in e) / len(e))  # as the writer adds


# ------------------------------------------------------------------ version 2 -> 3
# The schema-2 samples table and row as the schema-2 run store wrote them (server/runs/storage.py
# with pam_control/runs/schema.py at version 2), frozen here on purpose: never generate these.
V2_DDL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id                INTEGER PRIMARY KEY AUTOINCREMENT,
    kind              TEXT NOT NULL DEFAULT 'control',
    started_at        TEXT NOT NULL,
    started_unix      REAL NOT NULL,
    stopped_at        TEXT,
    updated_at        TEXT,
    ended             TEXT,
    incomplete        INTEGER NOT NULL DEFAULT 0,
    incomplete_reason TEXT,
    plant             TEXT,
    controller_type   TEXT,
    mode              TEXT,
    gains             TEXT,
    reference         TEXT,
    Ts                REAL NOT NULL DEFAULT 0.005,
    k_first           INTEGER,
    k_last            INTEGER,
    ticks             INTEGER NOT NULL DEFAULT 0,
    samples_dropped   INTEGER NOT NULL DEFAULT 0,
    sum_n             INTEGER NOT NULL DEFAULT 0,
    sum_e2            REAL NOT NULL DEFAULT 0.0,
    max_abs_e_deg     REAL,
    settings          TEXT,
    summary           TEXT,
    label             TEXT,
    notes             TEXT
);
CREATE TABLE IF NOT EXISTS events (
    seq     INTEGER PRIMARY KEY,
    run_id  INTEGER NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
    k       INTEGER,
    kind    TEXT NOT NULL,
    payload TEXT
);
CREATE INDEX IF NOT EXISTS events_by_run ON events(run_id, seq);
CREATE TABLE IF NOT EXISTS samples (
    run_id  INTEGER NOT NULL,
    k       INTEGER NOT NULL,
    t, ref, theta, e, s, p_hat, u_raw, u, u1, u2, load_kg, p_true,
    PRIMARY KEY (run_id, k)
) WITHOUT ROWID;
"""
V2_INSERT_SAMPLE = (
    "INSERT OR REPLACE INTO samples (run_id,k,t,ref,theta,e,s,p_hat,u_raw,u,u1,u2,load_kg,p_true)"
    " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)"
)


def _make_v2_db(path: Path, runs: list[list[Sample]]) -> None:
    con = sqlite3.connect(str(path), isolation_level=None)
    con.execute("PRAGMA auto_vacuum=INCREMENTAL")
    con.execute("PRAGMA journal_mode=WAL")
    con.executescript(V2_DDL)
    con.execute("INSERT INTO meta (key, value) VALUES ('schema_version', '2')")
    for rid, rows in enumerate(runs, 1):
        con.execute("BEGIN")
        con.execute(
            "INSERT INTO runs (kind, started_at, started_unix, plant, Ts, settings, ended, ticks,"
            " k_first, k_last, label) VALUES ('control', ?, ?, 'twin', 0.005, ?, 'stopped', ?, ?,"
            " ?, ?)",
            (
                f"2026-12-0{rid}T08:00:00.000Z",
                1.8e9 + rid,
                json.dumps(META),
                len(rows),
                rows[0].k,
                rows[-1].k,
                f"v2 run {rid}",
            ),
        )
        # the old writer's rows: (run_id, k, *map(float, sample[1:])), NaN stored as NULL
        con.executemany(V2_INSERT_SAMPLE, [(rid, s.k, *map(float, s[1:])) for s in rows])
        con.execute(
            "INSERT INTO events (run_id, k, kind, payload) VALUES (?, ?, 'load', ?)",
            (rid, rows[0].k + 3, '{"mass_kg": 2.0}'),
        )
        con.execute("COMMIT")
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()


def _v2_rows(path: Path) -> list[tuple[Any, ...]]:
    con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        return con.execute("SELECT * FROM samples ORDER BY run_id, k").fetchall()
    finally:
        con.close()


def test_a_v2_file_of_the_old_writer_is_backed_up_and_migrated_bit_for_bit(
    tmp_path: Path,
) -> None:
    db = tmp_path / "runs.db"
    runs = [
        _awkward_samples(1234, 50, seed=7),  # several chunks
        _awkward_samples(3, 9000, seed=8),
        _awkward_samples(450, 20, seed=9)[:200] + _awkward_samples(450, 20, seed=9)[260:],
    ]
    _make_v2_db(db, runs)
    before = _v2_rows(db)
    assert len(before) == sum(map(len, runs))
    assert any(v is None for r in before for v in r)  # v2 kept NaN as NULL
    with RunStore(db) as store:  # what `pam-control serve` does when it opens the file
        assert store.begin_run(META).result(5) == 4
        store.end_run()
    con = rundata.connect_ro(db)
    try:
        assert read_schema_version(con) == SCHEMA_VERSION == 3
        kind = con.execute("SELECT type FROM sqlite_master WHERE name='samples'").fetchone()
        assert kind == ("view",)
        listed = {r["id"]: r for r in rundata.list_runs(con)}
        assert [listed[i]["label"] for i in (1, 2, 3)] == ["v2 run 1", "v2 run 2", "v2 run 3"]
        assert rundata.run_events(con, 1)[0]["mass_kg"] == 2.0
    finally:
        con.close()
    for rid, rows in enumerate(runs, 1):
        # v2 gave NaN back as a canonical NaN (NULL): every other value, bit for bit
        want = [Sample(s.k, *[math.nan if math.isnan(v) else v for v in s[1:]]) for s in rows]
        _assert_exact(*_read(db, rid), want)
    # the backup is the file as the old writer left it, at version 2
    bak = tmp_path / "runs.db.v2.bak"
    assert bak.is_file() and _v2_rows(bak) == before
    bcon = sqlite3.connect(str(bak))
    assert read_schema_version(bcon) == 2
    bcon.close()
    assert db.stat().st_size < bak.stat().st_size  # the pages freed went back


# ------------------------------------------------------------------ kill -9 of the loop process
@pytest.fixture
def loop_server(live_server_factory: Callable[..., LiveServer]) -> Iterator[LiveServer]:
    srv = live_server_factory("--plant", "twin", env={"PAM_LOOP_PROCESS": "1"})
    pids: list[int] = []
    try:
        pids.append(int(httpx.get(srv.base_url + "/api/loop").json()["pid"]))
        srv.pids = pids  # type: ignore[attr-defined]
        yield srv
    finally:
        srv.stop()
        for pid in pids:  # a loop process this test started, if it outlived its server
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_kill_9_of_the_loop_process_loses_at_most_100_ms_and_the_file_is_sound(
    loop_server: LiveServer,
) -> None:
    srv = loop_server
    pids: list[int] = srv.pids  # type: ignore[attr-defined]
    db = Path(srv.env["PAM_DB"])
    cols: dict[str, list[Any]] = {c: [] for c in TRACE_COLUMNS}
    with srv.client() as c, connect(srv.ws_url, open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
        k0 = c.post("/api/start").json()["k"]
        # past a full chunk (CHUNK_TICKS) and into the next: packed chunks and raw pieces
        target = k0 + samplechunks.CHUNK_TICKS + 150
        while not cols["k"] or cols["k"][-1] < target:
            m = json.loads(ws.recv(timeout=10))
            if m["type"] == "samples":
                for col in TRACE_COLUMNS:
                    cols[col].extend(m[col])
        os.kill(pids[0], signal.SIGKILL)
        while True:  # the stream ends with the last ticks the loop made, then says why
            m = json.loads(ws.recv(timeout=10))
            if m["type"] == "samples":
                for col in TRACE_COLUMNS:
                    cols[col].extend(m[col])
            elif m["type"] == "event" and m["kind"] == "loop" and m.get("alive") is False:
                break
        streamed_last = cols["k"][-1]
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            rid, ended = con.execute("SELECT id, ended FROM runs ORDER BY id DESC").fetchone()
            stored_last = con.execute(
                "SELECT max(k) FROM samples WHERE run_id=?", (rid,)
            ).fetchone()[0]
            kinds = {bytes(d)[0] for (d,) in con.execute("SELECT data FROM sample_chunks")}
        finally:
            con.close()
        lost = streamed_last - stored_last
        print(
            f"\nkill -9 of the loop process: run from k={k0}, last tick streamed k={streamed_last},"
            f" last stored k={stored_last}: {lost} ticks ({lost * Ts * 1e3:.0f} ms) lost;"
            f" chunk kinds on disk {sorted(kinds)}"
        )
        assert ended is None  # nobody ended it: the loop process died
        assert 0 <= lost <= round(0.100 / Ts)
        assert kinds == {samplechunks.RAW, samplechunks.PACKED}
        # a new loop process opens the file: the run is interrupted, its pieces packed
        info = c.post("/api/loop/restart").json()
        pids.append(int(info["pid"]))
        assert info["alive"] is True

        def _marked() -> bool:
            return bool(c.get(f"/api/runs/{rid}").json()["ended"] == "interrupted")

        assert wait_until(_marked)
    con = rundata.connect_ro(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        run = rundata.get_run(con, rid)
        assert run["k_first"] == k0 and run["k_last"] == stored_last
        assert run["ticks"] == stored_last - k0 + 1 and run["incomplete"]
        kinds = [bytes(d)[0] for (d,) in con.execute(
            "SELECT data FROM sample_chunks WHERE run_id=?", (rid,))]  # fmt: skip
        assert set(kinds) == {samplechunks.PACKED}
        stored = rundata.read_samples(con, rid, 0, run["ticks"], 1, TRACE_COLUMNS)
    finally:
        con.close()
    # what the stream showed (JSON: null for NaN) is what was stored, bit for bit
    i0 = cols["k"].index(k0)
    n = run["ticks"]
    assert stored["k"] == cols["k"][i0 : i0 + n]
    for col in TRACE_COLUMNS[1:]:
        a = [None if v is None else _bits(v) for v in stored[col]]
        b = [None if v is None else _bits(v) for v in cols[col][i0 : i0 + n]]
        assert a == b, col
