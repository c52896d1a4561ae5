"""Run storage (server/runs/storage.py) and its reader (pam_control/runs/data.py), without a server.

Samples come from the real tick function on the ARX plant, so what is stored is what the loop
produces; the reader's trace and CSV are checked against the simulator's own :class:`Trace`.
"""

from __future__ import annotations

import math
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pam_control.controllers import TABLE2_GAINS, SlidingModeController
from pam_control.loop import TRACE_COLUMNS, Sample, hold_tick, tick
from pam_control.model import PAPER_MODEL
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from pam_control.runs.data import (
    RunNotFoundError,
    connect_ro,
    default_db_path,
    get_run,
    iter_csv_chunks,
    list_runs,
    load_run_trace,
    resolve_db_path,
    run_events,
    run_segments,
)
from pam_control.simulate import Trace
from server.runs.storage import Retention, RunStore, iso_utc

META = {
    "plant": "arx",
    "controller": TABLE2_GAINS["smc"].to_dict(),
    "reference": Reference("pure_sine", 20.0, 0.5).to_dict(),
    "model": PAPER_MODEL.to_dict("paper"),
    "load_kg": 0.0,
    "Ts": 0.005,
}


def _samples(n: int, k0: int = 0, hold_every: int = 0) -> list[Sample]:
    """n consecutive ticks of SMC on the noisy ARX plant (hold ticks give NaN s and p_hat)."""
    plant = ArxPlant(noise_std_deg=0.05, seed=1)
    ctrl = SlidingModeController(TABLE2_GAINS["smc"])
    ref = Reference("pure_sine", 20.0, 0.5)
    out = []
    for k in range(k0, k0 + n):
        if hold_every and k % hold_every == 0:
            out.append(hold_tick(k, plant, ref))
        else:
            out.append(tick(k, plant, ctrl, ref))
    return out


def _feed(store: RunStore, samples: list[Sample], chunk: int = 7) -> None:
    for i in range(0, len(samples), chunk):
        store.on_samples(samples[i : i + chunk])


@pytest.fixture
def db(tmp_path: Path) -> Path:
    return tmp_path / "sub" / "runs.db"


def test_round_trip_trace_and_csv_are_exactly_the_loops(db: Path) -> None:
    samples = _samples(1000, k0=40, hold_every=97)
    with RunStore(db) as store:
        fut = store.begin_run(META)
        store.on_event({"kind": "run", "k": 40, "action": "start"})
        _feed(store, samples[:500])
        store.on_event({"kind": "load", "k": 540, "mass_kg": 5.0})
        _feed(store, samples[500:])
        store.end_run("stopped")
        run_id = fut.result(5)
        assert store.flush()
    assert db.is_file()
    expected = Trace.from_samples(samples, 0.005)
    tr = load_run_trace(str(db), run_id)
    assert len(tr) == 1000
    for name in TRACE_COLUMNS:
        np.testing.assert_array_equal(tr[name], expected[name], err_msg=name)
    assert tr.k.dtype == np.int64
    assert np.isnan(tr.s[97 - 40]) and np.isnan(tr.p_hat[97 - 40])  # the hold tick at k = 97
    # byte-exact CSV, streamed in small chunks
    chunks = list(iter_csv_chunks(str(db), run_id, chunk_rows=64))
    assert len(chunks) > 10
    assert "".join(chunks) == expected.to_csv_string()
    # metadata, events, stats
    con = connect_ro(db)
    meta = get_run(con, run_id)
    events = run_events(con, run_id)
    con.close()
    assert meta is not None
    assert meta["ended"] == "stopped" and not meta["incomplete"]
    assert meta["plant"] == "arx" and meta["controller_type"] == "smc"
    assert meta["settings"]["reference"]["freq_hz"] == 0.5
    assert (meta["k_first"], meta["k_last"], meta["ticks"]) == (40, 1039, 1000)
    e = expected.e
    assert meta["rmse_deg"] == pytest.approx(math.sqrt(float(np.mean(e * e))), rel=1e-12)
    assert meta["max_abs_e_deg"] == pytest.approx(float(np.max(np.abs(e))), rel=1e-12)
    assert [(ev["kind"], ev["k"]) for ev in events] == [("run", 40), ("load", 540)]
    assert events[1]["mass_kg"] == 5.0
    assert tr.params["run_id"] == run_id and tr.params["settings"]["plant"] == "arx"


def test_first_sample_of_a_hold_tick_has_nan(db: Path) -> None:
    samples = _samples(10, hold_every=5)  # k = 0 and 5 are hold ticks
    with RunStore(db) as store:
        rid = store.begin_run(META).result(5)
        store.on_samples(samples)
    tr = load_run_trace(str(db), rid)
    assert np.isnan(tr.s[0]) and np.isnan(tr.s[5]) and not np.isnan(tr.s[1])


def test_samples_outside_a_run_are_not_stored_and_runs_list_newest_first(db: Path) -> None:
    s = _samples(30)
    with RunStore(db) as store:
        store.on_samples(s[:10])  # no run open
        store.on_event({"kind": "reference", "k": 3})
        ids = []
        for i in range(3):
            ids.append(store.begin_run(META).result(5))
            store.on_samples(s[10 * i : 10 * i + 10])
            store.end_run(("stopped", "estop", "trip")[i])
        store.flush()
    con = connect_ro(db)
    runs = list_runs(con, limit=2)
    assert [r["id"] for r in runs] == [ids[2], ids[1]]
    assert [r["ended"] for r in list_runs(con, limit=5, offset=1)] == ["estop", "stopped"]
    n_samples = con.execute("SELECT count(*) FROM samples").fetchone()[0]
    n_events = con.execute("SELECT count(*) FROM events").fetchone()[0]
    con.close()
    assert n_samples == 30 and n_events == 0


def test_starting_a_run_ends_the_open_one(db: Path) -> None:
    with RunStore(db) as store:
        a = store.begin_run(META)
        store.on_samples(_samples(5))
        b = store.begin_run(META)
        store.flush()
        assert store.current_run_id == b.result(5)
    con = connect_ro(db)
    assert get_run(con, a.result(5))["ended"] == "stopped"  # type: ignore[index]
    assert get_run(con, b.result(5))["ended"] == "shutdown"  # type: ignore[index]
    con.close()


def test_commits_happen_without_a_flush(db: Path) -> None:
    """The writer commits on its own (every commit_interval_s); a reader sees the data."""
    with RunStore(db, commit_interval_s=0.02) as store:
        rid = store.begin_run(META).result(5)
        store.on_samples(_samples(20))
        deadline = time.monotonic() + 10.0
        seen = 0
        while time.monotonic() < deadline and seen < 20:
            con = connect_ro(db)
            seen = con.execute("SELECT count(*) FROM samples WHERE run_id=?", (rid,)).fetchone()[0]
            con.close()
            time.sleep(0.01)
        assert seen == 20
        assert store.recording


def _crash(store: RunStore) -> None:
    """Stop the writer the way a kill would: no end of run, no checkpoint, no close."""
    store.flush()
    store._q.put((6,))  # _STOP: the writer commits what it has and returns
    assert store._thread is not None
    store._thread.join(5)
    assert store._con is not None
    store._con.close()


def test_a_run_left_open_is_marked_interrupted_on_open(db: Path) -> None:
    store = RunStore(db).open()
    rid = store.begin_run(META).result(5)
    store.on_samples(_samples(50))
    _crash(store)
    with RunStore(db) as again:
        assert again.interrupted_on_open == [rid]
    con = connect_ro(db)
    meta = get_run(con, rid)
    con.close()
    assert meta is not None
    assert meta["ended"] == "interrupted" and meta["incomplete"]
    assert "crash" in meta["incomplete_reason"]
    assert meta["ticks"] == 50 and meta["stopped_at"] is not None


def test_write_error_raises_one_alarm_marks_incomplete_and_recording_goes_on(db: Path) -> None:
    alarms: list[str] = []
    samples = _samples(300)
    with RunStore(db, on_alarm=alarms.append) as store:
        rid = store.begin_run(META).result(5)
        _feed(store, samples[:100])
        store.flush()
        store.fail_next_commit = sqlite3.OperationalError("disk I/O error")
        _feed(store, samples[100:150])
        store.flush()
        store.fail_next_commit = sqlite3.OperationalError("disk I/O error")
        _feed(store, samples[150:160])
        store.flush()
        _feed(store, samples[160:])
        store.end_run("stopped")
    assert len(alarms) == 1 and "incomplete" in alarms[0] and "disk I/O error" in alarms[0]
    con = connect_ro(db)
    meta = get_run(con, rid)
    ks = [r[0] for r in con.execute("SELECT k FROM samples WHERE run_id=? ORDER BY k", (rid,))]
    con.close()
    assert meta is not None and meta["incomplete"] and meta["ended"] == "stopped"
    assert meta["samples_dropped"] == 60
    assert "disk I/O error" in meta["incomplete_reason"]
    assert ks == list(range(100)) + list(range(160, 300))


def test_a_full_database_raises_the_alarm_and_the_run_is_marked(db: Path) -> None:
    alarms: list[str] = []
    samples = _samples(4000)
    with RunStore(db, on_alarm=alarms.append, retention=Retention(None)) as store:
        rid = store.begin_run(META).result(5)
        pages = store.call(lambda c: c.execute("PRAGMA page_count").fetchone()[0]).result(5)
        # SQLite's own limit stands in for a full disk: same error path (SQLITE_FULL).
        store.call(lambda c: c.execute(f"PRAGMA max_page_count={pages + 8}")).result(5)
        for i in range(0, 4000, 200):
            store.on_samples(samples[i : i + 200])
            store.flush()  # one commit per 200 ticks (1 s), as the writer would
        store.call(lambda c: c.execute("PRAGMA max_page_count=1000000")).result(5)
        store.end_run("stopped")
    assert len(alarms) == 1 and "full" in alarms[0]
    con = connect_ro(db)
    meta = get_run(con, rid)
    con.close()
    assert meta is not None and meta["incomplete"] and "full" in meta["incomplete_reason"]
    assert 0 < meta["ticks"] < 4000
    assert meta["ticks"] + meta["samples_dropped"] == 4000


def test_a_stalled_writer_drops_samples_knowingly_instead_of_growing(db: Path) -> None:
    alarms: list[str] = []
    gate = threading.Event()
    with RunStore(db, on_alarm=alarms.append, max_backlog_s=0.5) as store:  # 100 ticks
        rid = store.begin_run(META).result(5)
        stalled = store.call(lambda _c: gate.wait(10))
        samples = _samples(400)
        for s in samples:
            store.on_samples([s])  # the loop side: must return at once
        assert store.backlog <= 101
        gate.set()
        stalled.result(10)
        store.end_run("stopped")
    assert len(alarms) == 1 and "fell behind" in alarms[0]
    con = connect_ro(db)
    meta = get_run(con, rid)
    con.close()
    assert meta is not None and meta["incomplete"]
    assert meta["ticks"] + meta["samples_dropped"] == 400
    assert meta["ticks"] == 101


def test_retention_by_age_keeps_recent_runs(db: Path) -> None:
    with RunStore(db) as store:
        old = store.begin_run(META).result(5)
        store.on_samples(_samples(10))
        store.end_run()
        new = store.begin_run(META).result(5)
        store.end_run()
        store.flush()
        store.call(
            lambda c: c.execute(
                "UPDATE runs SET started_unix=? WHERE id=?", (time.time() - 3 * 86400, old)
            )
        ).result(5)
    with RunStore(db, retention=Retention(None, 2 * 86400.0)):
        pass
    con = connect_ro(db)
    assert [r["id"] for r in list_runs(con)] == [new]
    assert con.execute("SELECT count(*) FROM samples WHERE run_id=?", (old,)).fetchone()[0] == 0
    con.close()


def test_retention_by_size_deletes_oldest_first_and_shrinks_the_file(db: Path) -> None:
    with RunStore(db, retention=Retention(None)) as store:
        ids = []
        for _ in range(4):
            ids.append(store.begin_run(META).result(5))
            _feed(store, _samples(6000), chunk=500)
            store.end_run()
        store.flush()
    big = db.stat().st_size
    assert big > 512 * 1024  # 24,000 ticks: 0.8 MB packed (schema 3)
    limit = big // 2
    with RunStore(db, retention=Retention(max_bytes=limit)):
        pass
    con = connect_ro(db)
    kept = [r["id"] for r in list_runs(con)]
    con.close()
    assert kept == [ids[3], ids[2]] or kept == [ids[3]]
    assert db.stat().st_size <= limit


def test_delete_refuses_the_run_being_recorded(db: Path) -> None:
    with RunStore(db) as store:
        a = store.begin_run(META).result(5)
        store.end_run()
        b = store.begin_run(META).result(5)
        with pytest.raises(ValueError, match="being recorded"):
            store.delete_run(b).result(5)
        assert store.delete_run(a).result(5) is True
        assert store.delete_run(a).result(5) is False


def test_reader_errors_name_the_problem(db: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no run database"):
        load_run_trace(str(tmp_path / "nope.db"), 1)
    assert not (tmp_path / "nope.db").exists()
    with RunStore(db):
        pass
    with pytest.raises(RunNotFoundError, match="run 7 not found"):
        load_run_trace(str(db), 7)
    with pytest.raises(RunNotFoundError):
        iter_csv_chunks(str(db), 7)


def test_default_paths() -> None:
    assert default_db_path({"XDG_DATA_HOME": "/data"}) == Path("/data/pam-control/runs.db")
    home = Path.home()
    assert default_db_path({}) == home / ".local/share/pam-control/runs.db"
    assert default_db_path({"XDG_DATA_HOME": "rel"}) == home / ".local/share/pam-control/runs.db"
    assert resolve_db_path("x.db", {"PAM_DB": "/y.db"}) == Path("x.db")
    assert resolve_db_path(None, {"PAM_DB": "/y.db"}) == Path("/y.db")
    assert resolve_db_path(None, {"XDG_DATA_HOME": "/d"}) == Path("/d/pam-control/runs.db")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"commit_interval_s": 0.0}, "commit_interval_s must be in"),
        ({"commit_interval_s": 0.2}, "commit_interval_s must be in"),
        ({"commit_interval_s": math.nan}, "commit_interval_s"),
        ({"max_backlog_s": -1.0}, "max_backlog_s must be > 0"),
    ],
)
def test_bad_store_settings_are_rejected(db: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        RunStore(db, **kwargs)


def test_bad_retention_and_ending_are_rejected(db: Path) -> None:
    with pytest.raises(ValueError, match="max_bytes must be > 0"):
        Retention(max_bytes=0)
    with pytest.raises(ValueError, match="max_age_s must be > 0"):
        Retention(max_age_s=0.0)
    with RunStore(db) as store:
        store.begin_run(META)
        with pytest.raises(ValueError, match="ended must be one of"):
            store.end_run("exploded")


def test_iso_utc() -> None:
    assert iso_utc(0.0) == "1970-01-01T00:00:00.000Z"
    assert iso_utc(1.2345) == "1970-01-01T00:00:01.234Z"


def test_segments_are_cut_at_events_and_bounded(db: Path) -> None:
    samples = _samples(100, k0=10)
    with RunStore(db) as store:
        rid = store.begin_run(META).result(5)
        store.on_event({"kind": "run", "action": "start", "k": 10})
        store.on_samples(samples[:30])
        for k in range(40, 100, 10):  # events at k = 40, 50, ..., 90
            store.on_event({"kind": "reference", "k": k})
            store.on_samples(samples[k - 10 : k])
        store.on_samples(samples[90:])
        store.end_run()
    con = connect_ro(db)
    segs = run_segments(con, rid)
    few = run_segments(con, rid, max_segments=3)
    first_two = run_events(con, rid, limit=2)
    con.close()
    assert [(s["k_from"], s["k_to"]) for s in segs] == [
        (10, 40),
        (40, 50),
        (50, 60),
        (60, 70),
        (70, 80),
        (80, 90),
        (90, 110),
    ]
    assert sum(s["ticks"] for s in segs) == 100
    e = Trace.from_samples(samples, 0.005).e
    assert segs[-1]["max_abs_e_deg"] == pytest.approx(float(np.max(np.abs(e[80:]))))
    assert segs[0]["opened_by"] == ["run:start"] and segs[1]["opened_by"] == ["reference"]
    assert few == segs[:3]
    assert [ev["k"] for ev in first_two] == [10, 40]


def _read_only(store: RunStore, on: bool) -> None:
    """Make the writer's connection refuse (or take again) every write: SQLITE_READONLY."""
    assert store._con is not None
    store._con.execute(f"PRAGMA query_only={1 if on else 0}")


def test_a_run_refused_at_start_keeps_its_count_and_is_created_when_the_file_recovers(
    db: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("server.runs.storage.RETRY_CREATE_S", 0.0)  # retry at every commit
    alarms: list[str] = []
    losses: list[str] = []
    late: list[int] = []
    samples = _samples(300)
    with RunStore(db, on_alarm=alarms.append, on_loss=losses.append) as store:
        _read_only(store, True)
        fut = store.begin_run(META, on_id=late.append)
        assert fut.result(5) is None  # answered at once: no id, the alarm says why
        assert len(alarms) == 1 and "cannot create the run" in alarms[0]
        _feed(store, samples[:100])
        store.flush()
        assert store.status()["run"]["samples_lost"] == 100
        assert store.status()["run"]["db_run_id"] is None
        label = store.set_meta_of(fut, {"label": "late"}).result(5)
        assert label is None  # kept for the row
        _read_only(store, False)
        _feed(store, samples[100:])
        store.flush()
        store.end_run("stopped", ticks=300)
    assert len(late) == 1
    con = connect_ro(db)
    meta = get_run(con, late[0])
    con.close()
    assert meta is not None and meta["incomplete"] and meta["label"] == "late"
    assert "readonly" in meta["incomplete_reason"]
    assert meta["ticks"] + meta["samples_dropped"] == 300 and meta["ticks"] == 200
    assert meta["k_first"] == 100 and meta["k_last"] == 299
    assert any("recording again" in m or "ended" in m for m in losses)


def test_a_run_that_ends_while_the_file_refuses_writes_is_stored_when_it_recovers(
    db: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("server.runs.storage.RETRY_CREATE_S", 0.05)
    samples = _samples(200)
    with RunStore(db) as store:
        rid = store.begin_run(META).result(5)
        _feed(store, samples[:100])
        store.flush()
        _read_only(store, True)
        _feed(store, samples[100:])
        store.end_run("estop", "e-stop", ticks=200)
        store.flush()
        assert store.status()["last_run"]["stored"] is False
        assert store.status()["last_run"]["samples_lost"] == 100
        _read_only(store, False)
        assert _wait(lambda: store.status()["last_run"]["stored"] is True, 10.0)
    con = connect_ro(db)
    meta = get_run(con, rid)
    con.close()
    assert meta is not None and meta["ended"] == "estop" and meta["incomplete"]
    assert meta["ticks"] == 100 and meta["samples_dropped"] == 100


def test_skipped_deadlines_and_ticks_that_never_arrived_are_counted_in_the_run(db: Path) -> None:
    skipped = [7]
    samples = _samples(200)
    with RunStore(db, skipped_fn=lambda: skipped[0]) as store:
        rid = store.begin_run(META).result(5)
        _feed(store, samples[:100])
        store.flush()
        skipped[0] += 40  # the loop stalled: 40 deadlines passed without a tick
        _feed(store, samples[100:190])  # and 10 ticks never reached the recorder
        store.flush()
        con = connect_ro(db)
        live = get_run(con, rid)
        con.close()
        assert live is not None and live["ticks_skipped"] == 40 and live["incomplete"]
        store.end_run("stopped", ticks=200, ticks_skipped=41)  # the loop's own count wins
    con = connect_ro(db)
    meta = get_run(con, rid)
    con.close()
    assert meta is not None and meta["ticks_skipped"] == 41 and meta["incomplete"]
    assert "skipped" in meta["incomplete_reason"]
    assert meta["ticks"] == 190 and meta["samples_dropped"] == 10


def _wait(cond: Any, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def test_a_database_file_removed_while_recording_is_alarmed_and_recreated(db: Path) -> None:
    alarms: list[str] = []
    samples = _samples(300)
    with RunStore(db, on_alarm=alarms.append) as store:
        store.begin_run(META).result(5)
        _feed(store, samples[:100])
        store.flush()
        for p in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
            p.unlink(missing_ok=True)
        store._ino_checked = 0.0  # the once-a-second check is due now
        _feed(store, samples[100:200])
        store.flush()
        assert any("removed or replaced" in a for a in alarms)
        assert db.exists()
        _feed(store, samples[200:])
        store.flush()
        rid = store.current_run_id
        assert rid is not None
        store.end_run("stopped", ticks=300)
    con = connect_ro(db)
    meta = get_run(con, rid)
    con.close()
    assert meta is not None and meta["incomplete"] and "removed" in meta["incomplete_reason"]
    # the 100 stored before went with the old file; the rest is in the new one
    assert meta["ticks"] + meta["samples_dropped"] == 300 and meta["samples_dropped"] >= 100


def test_a_writer_stuck_in_the_database_is_alarmed_by_check_stall(db: Path) -> None:
    alarms: list[str] = []
    gate = threading.Event()
    with RunStore(db, on_alarm=alarms.append) as store:
        store.begin_run(META).result(5)
        held = store.call(lambda _c: gate.wait(20))  # a lock held elsewhere, a stalled disk
        assert store.check_stall() < 1.0 and not alarms
        assert _wait(lambda: store.check_stall() >= 1.0, 10.0)
        store.check_stall()  # once per stall
        assert len(alarms) == 1 and "stuck" in alarms[0]
        assert store.status()["stalled_s"] >= 1.0
        gate.set()
        held.result(10)
        assert _wait(lambda: store.status()["stalled_s"] == 0.0, 10.0)
        store.end_run("stopped")
