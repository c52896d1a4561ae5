"""Run storage: every run of the live loop, every event and every tick, in SQLite (WAL).

This module owns the run database's *writes*. A run starts with Start and ends with Stop, E-stop,
a trip or shutdown; a run the server never ended (a crash, ``kill -9``) is marked
``interrupted`` the next time the database is opened. Reads live in
:mod:`pam_control.rundata` so the offline command line shares them.

Timing is the point of the design. The loop side only calls :meth:`RunStore.on_samples` and
:meth:`RunStore.on_event`, which append to an in-memory queue and return: the loop never waits
on the disk, on a lock held by SQLite, or on a commit. A writer thread drains the queue and
commits at least every ``commit_interval_s`` (default 25 ms, at most 100 ms), so a crash loses at
most that much. In WAL mode with ``synchronous=NORMAL`` a committed transaction survives the
process being killed (it is in the OS page cache); only a power cut can lose the last commits.

A write error (a full disk, an I/O error, a read-only file) never reaches the loop: the writer
drops the batch, marks the run ``incomplete`` with the reason and the number of samples lost,
and raises an alarm once per run through ``on_alarm``; control carries on. If the writer falls
more than ``max_backlog_s`` behind, the listener drops new samples the same way rather than grow
memory without bound.

Retention: finished runs are deleted oldest first when the database outgrows
``Retention.max_bytes`` or a run is older than ``Retention.max_age_s``; the run being recorded is
never deleted.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pam_control.loop import TRACE_COLUMNS, Sample
from pam_control.runschema import INSERT_SAMPLE_SQL, SCHEMA_VERSION, ensure_schema

from .events import AnyEvent
from .jsonenc import dumps_text

__all__ = [
    "ENDINGS",
    "META_FIELDS",
    "SCHEMA_VERSION",
    "Retention",
    "RunStore",
    "ServiceRecorder",
    "iso_utc",
    "write_meta",
]

log = logging.getLogger("pam_control.server.storage")

#: How a run can end.
ENDINGS: tuple[str, ...] = ("stopped", "estop", "trip", "shutdown", "interrupted")

# The schema (its DDL, version and migrations) lives next to its reader: pam_control.runschema.
_INSERT_SAMPLE = INSERT_SAMPLE_SQL

_E_INDEX = TRACE_COLUMNS.index("e")


def iso_utc(unix_s: float) -> str:
    """ISO 8601 UTC timestamp with milliseconds, e.g. ``2026-05-09T07:35:25.123Z``."""
    return (
        datetime.fromtimestamp(unix_s, UTC)
        .isoformat(timespec="milliseconds")
        .replace("+00:00", "Z")
    )


@dataclass(frozen=True)
class Retention:
    """When finished runs are deleted (oldest first).

    Parameters
    ----------
    max_bytes : int or None
        Keep the database file below this size (bytes); None: no size limit.
    max_age_s : float or None
        Delete runs that started longer ago than this (s); None: keep forever.
    """

    max_bytes: int | None = 2 * 1024**3
    max_age_s: float | None = None

    def __post_init__(self) -> None:
        if self.max_bytes is not None and not (
            isinstance(self.max_bytes, int) and self.max_bytes > 0
        ):
            raise ValueError(f"retention max_bytes must be > 0 or None (got {self.max_bytes})")
        if self.max_age_s is not None and not (
            math.isfinite(self.max_age_s) and self.max_age_s > 0
        ):
            raise ValueError(f"retention max_age_s must be > 0 s or None (got {self.max_age_s})")


#: The run fields :meth:`RunStore.set_meta` (``PATCH /api/runs/{id}``) may change.
META_FIELDS: tuple[str, ...] = ("label", "notes")


def write_meta(
    con: sqlite3.Connection, run_id: int, changes: Mapping[str, str | None]
) -> dict[str, Any]:
    """Set a run's ``label`` / ``notes`` on ``con`` (in the caller's transaction).

    Returns
    -------
    dict
        ``{"id", "label", "notes"}`` after the change.

    Raises
    ------
    LookupError
        No such run.
    ValueError
        A key that is not one of :data:`META_FIELDS`.
    """
    bad = [k for k in changes if k not in META_FIELDS]
    if bad:
        raise ValueError(f"{bad[0]!r} is not a run field one may set ({', '.join(META_FIELDS)})")
    if con.execute("SELECT 1 FROM runs WHERE id=?", (run_id,)).fetchone() is None:
        raise LookupError(f"run {run_id} not found")
    for name, value in changes.items():  # names from META_FIELDS only
        con.execute(f"UPDATE runs SET {name}=? WHERE id=?", (value, run_id))
    label, notes = con.execute("SELECT label, notes FROM runs WHERE id=?", (run_id,)).fetchone()
    return {"id": run_id, "label": label, "notes": notes}


# Queue operations (tuples; the first element says what it is).
_SAMPLES = 0  # (_SAMPLES, rows)
_EVENT = 1  # (_EVENT, event_dict)
_BEGIN = 2  # (_BEGIN, meta, unix_s, future)
_END = 3  # (_END, ended, unix_s, reason)
_DROPPED = 4  # (_DROPPED, n, reason): samples the listener could not queue
_CALL = 5  # (_CALL, fn, future): run fn(con) in the writer thread, commit, resolve the future
_STOP = 6  # (_STOP,)


@dataclass
class _Run:
    """The writer thread's view of the run being recorded."""

    id: int
    k_first: int | None = None
    k_last: int | None = None
    ticks: int = 0
    sum_n: int = 0
    sum_e2: float = 0.0
    max_e: float | None = None
    dropped: int = 0
    incomplete_reason: str | None = None
    alarmed: bool = False
    dirty: bool = False


class RunStore:
    """The run database and its writer thread; also the loop service's listener.

    Parameters
    ----------
    path : str or Path
        The SQLite file; created (with its directory) on first use.
    commit_interval_s : float
        Longest time between commits while data arrives, in (0, 0.1] s.
    retention : Retention
        When to delete old runs.
    on_alarm : callable, optional
        ``on_alarm(message)`` from the writer thread when data is lost; must be thread-safe.
    max_backlog_s : float
        Samples waiting for the writer beyond this many seconds of ticks are dropped (and
        reported) instead of queued.
    Ts : float
        The loop's sample time (s), used to size the backlog.
    meta_fn : callable, optional
        ``meta_fn() -> dict`` returning the settings in force (plant, controller, reference,
        model, load_kg, Ts); called on the loop side when a run starts, so it must be cheap.

    Notes
    -----
    The loop-side methods (:meth:`on_samples`, :meth:`on_event`, :meth:`begin_run`,
    :meth:`end_run`) only append to a queue. Everything else runs in the writer thread.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        commit_interval_s: float = 0.025,
        retention: Retention | None = None,
        on_alarm: Callable[[str], None] | None = None,
        max_backlog_s: float = 60.0,
        Ts: float = 0.005,
        meta_fn: Callable[[], Mapping[str, Any]] | None = None,
    ) -> None:
        if not (math.isfinite(commit_interval_s) and 0.0 < commit_interval_s <= 0.1):
            raise ValueError(f"commit_interval_s must be in (0, 0.1] s (got {commit_interval_s})")
        if not (math.isfinite(max_backlog_s) and max_backlog_s > 0):
            raise ValueError(f"max_backlog_s must be > 0 s (got {max_backlog_s})")
        self.path = Path(path).expanduser()
        self.commit_interval_s = float(commit_interval_s)
        self.retention = retention if retention is not None else Retention()
        self.on_alarm = on_alarm
        self.meta_fn = meta_fn
        self._max_backlog = max(1, int(max_backlog_s / Ts))
        self._q: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._con: sqlite3.Connection | None = None
        # Loop side: whether a run is open (decides if samples are queued at all), and the
        # count of samples queued. The writer counts what it has taken; each counter has a
        # single writer thread, so their difference is a race-free backlog.
        self._recording = False
        self._enqueued = 0
        self._taken = 0
        self._dropping = False
        # Writer side.
        self._run: _Run | None = None
        self._pending: list[tuple[Any, ...]] = []
        self._in_txn = False
        self._deadline = math.inf
        self.alarms: list[str] = []
        self.commits = 0
        self.commit_errors = 0
        self.last_commit_ms = 0.0
        self.max_commit_ms = 0.0
        self.interrupted_on_open: list[int] = []
        self._last_retention = 0.0
        self._closed = False
        #: Test hook: raise this from the next commit (simulates an I/O error).
        self.fail_next_commit: BaseException | None = None

    # ------------------------------------------------------------------ life cycle
    def open(self) -> RunStore:
        """Create or open the database, mark runs left open as interrupted, start the writer.

        Returns
        -------
        RunStore
            ``self``, so ``store = RunStore(p).open()`` reads well.

        Raises
        ------
        pam_control.runschema.SchemaVersionError
            The file has a newer schema version than this code's (it is left untouched).
        pam_control.runschema.SchemaError
            Not a run database, or a migration failed (rolled back).
        """
        if self._thread is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        con = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
        try:
            con.execute("PRAGMA synchronous=NORMAL")
            con.execute("PRAGMA foreign_keys=ON")
            con.execute("PRAGMA busy_timeout=5000")
            # Reads schema_version first: creates a new file (auto_vacuum=INCREMENTAL, so
            # retention gives the space of deleted runs back), migrates an older one (after a
            # backup), refuses a newer one (SchemaVersionError) before anything is written to it.
            opened = ensure_schema(con, self.path)
            mode = con.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise sqlite3.OperationalError(f"cannot use WAL on {self.path} (got {mode})")
            if opened.found is not None and opened.found != opened.version:
                log.warning(
                    "run database %s migrated from schema version %d to %d (backup: %s)",
                    self.path,
                    opened.found,
                    opened.version,
                    opened.backup,
                )
            self.interrupted_on_open = self._mark_interrupted(con)
            self._apply_retention(con)
        except BaseException:
            con.close()
            raise
        self._con = con
        self._thread = threading.Thread(target=self._writer, name="pam-run-writer", daemon=True)
        self._thread.start()
        return self

    def close(self, ended: str = "shutdown", timeout_s: float = 10.0) -> None:
        """End the open run (as ``ended``), commit everything queued and stop the writer."""
        if self._thread is None or self._closed:
            return
        self._closed = True
        if self._recording:
            self.end_run(ended)
        self._q.put((_STOP,))
        self._thread.join(timeout_s)
        if self._thread.is_alive():  # pragma: no cover - a disk stalled for timeout_s
            log.error("run writer did not stop within %.1f s", timeout_s)
            return
        if self._con is not None:
            with contextlib.suppress(sqlite3.Error):
                self._con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            self._con.close()
            self._con = None

    def __enter__(self) -> RunStore:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ loop side (enqueue only)
    @property
    def recording(self) -> bool:
        """True between a run's start and its end (as seen by the loop side)."""
        return self._recording

    @property
    def backlog(self) -> int:
        """Samples queued and not yet taken by the writer."""
        return self._enqueued - self._taken

    def begin_run(
        self, meta: Mapping[str, Any] | None = None, kind: str = "control"
    ) -> Future[int]:
        """Open a new run (ending the one open, if any, as ``stopped``).

        Parameters
        ----------
        meta : mapping, optional
            Settings in force: ``plant``, ``controller`` (the contract's dict), ``reference``,
            ``model``, ``load_kg``, ``Ts``, ... (default: ``meta_fn()``).
        kind : str
            ``"control"`` or ``"identify"``.

        Returns
        -------
        Future of int
            Resolves to the run id once the writer has created it (None on a write error).
        """
        if self._recording:
            self.end_run("stopped")
        m = dict(meta) if meta is not None else dict(self.meta_fn() if self.meta_fn else {})
        m.setdefault("kind", kind)
        fut: Future[int] = Future()
        self._recording = True
        self._dropping = False
        self._q.put((_BEGIN, m, time.time(), fut))
        return fut

    def end_run(self, ended: str = "stopped", reason: str | None = None) -> None:
        """Close the open run; ``ended`` is one of :data:`ENDINGS`."""
        if ended not in ENDINGS:
            raise ValueError(f"ended must be one of {', '.join(ENDINGS)} (got {ended!r})")
        if not self._recording:
            return
        self._recording = False
        self._q.put((_END, ended, time.time(), reason))

    def on_samples(self, samples: Sequence[Sequence[Any]]) -> None:
        """Queue tick samples (:class:`~pam_control.loop.Sample` or tuples in trace order)."""
        if not self._recording or not samples:
            return
        if self._enqueued - self._taken > self._max_backlog:
            # The writer is far behind (a stalled disk): lose these samples knowingly rather
            # than grow memory; the writer marks the run incomplete and raises the alarm.
            if not self._dropping:
                self._dropping = True
            self._q.put((_DROPPED, len(samples), "the run writer fell behind (disk too slow)"))
            return
        self._dropping = False
        self._enqueued += len(samples)
        self._q.put((_SAMPLES, samples))

    def on_event(self, event: Mapping[str, Any]) -> None:
        """Record an event (``{"kind", "k", ...}``) in the open run."""
        if self._recording:
            self._q.put((_EVENT, dict(event)))

    def record_event(self, event: Mapping[str, Any]) -> None:
        """Alias of :meth:`on_event` for callers that are not the loop."""
        self.on_event(event)

    # ------------------------------------------------------------------ any thread
    def call(self, fn: Callable[[sqlite3.Connection], Any]) -> Future[Any]:
        """Run ``fn(connection)`` in the writer thread, in order with queued data, then commit."""
        fut: Future[Any] = Future()
        if self._thread is None or self._closed:
            fut.set_exception(RuntimeError("the run store is not open"))
            return fut
        self._q.put((_CALL, fn, fut))
        return fut

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued so far is committed; False on timeout or error."""
        try:
            self.call(lambda _con: None).result(timeout_s)
        except Exception:
            return False
        return True

    def delete_run(self, run_id: int) -> Future[bool]:
        """Delete a finished run (samples and events); resolves to False if it does not exist.

        Raises (through the future) ``ValueError`` for the run being recorded.
        """

        def _delete(con: sqlite3.Connection) -> bool:
            if self._run is not None and self._run.id == run_id:
                raise ValueError(f"run {run_id} is being recorded; stop it first")
            return self._delete_runs(con, [run_id]) > 0

        return self.call(_delete)

    def set_summary(self, run_id: int, summary: Mapping[str, Any]) -> Future[None]:
        """Merge ``summary`` (JSON-able) into the run's ``summary`` (e.g. an ARX fit)."""

        def _set(con: sqlite3.Connection) -> None:
            row = con.execute("SELECT summary FROM runs WHERE id=?", (run_id,)).fetchone()
            if row is None:
                raise LookupError(f"run {run_id} not found")
            cur = json.loads(row[0]) if row[0] else {}
            cur.update(summary)
            con.execute("UPDATE runs SET summary=? WHERE id=?", (dumps_text(cur), run_id))

        return self.call(_set)

    def set_meta(self, run_id: int, changes: Mapping[str, str | None]) -> Future[dict[str, Any]]:
        """Set a run's ``label`` and/or ``notes`` (None clears one); also the run being recorded.

        Resolves to ``{"id", "label", "notes"}`` as stored; raises (through the future)
        ``LookupError`` for a run that does not exist, ``ValueError`` for another key.
        """
        return self.call(lambda con: write_meta(con, run_id, changes))

    @property
    def current_run_id(self) -> int | None:
        """Id of the run the writer is recording (None between runs)."""
        r = self._run
        return None if r is None else r.id

    def status(self) -> dict[str, Any]:
        """Figures for ``/api/status`` and ``/metrics``."""
        return {
            "db": str(self.path),
            "recording": self._recording,
            "run_id": self.current_run_id,
            "backlog": self.backlog,
            "commits": self.commits,
            "commit_errors": self.commit_errors,
            "last_commit_ms": round(self.last_commit_ms, 3),
            "max_commit_ms": round(self.max_commit_ms, 3),
            "alarms": list(self.alarms[-10:]),
        }

    # ------------------------------------------------------------------ writer thread
    def _writer(self) -> None:
        con = self._con
        assert con is not None
        q = self._q
        while True:
            now = time.monotonic()
            timeout = None if self._deadline == math.inf else max(0.0, self._deadline - now)
            try:
                op = q.get(timeout=timeout) if timeout is None or timeout > 0 else q.get_nowait()
            except queue.Empty:
                self._commit(con)
                continue
            code = op[0]
            if code == _STOP:
                self._commit(con)
                return
            try:
                self._handle(con, op)
            except Exception:  # never let the writer die: the loop would silently lose data
                log.exception("run writer: unexpected error")
            if time.monotonic() >= self._deadline:
                self._commit(con)

    def _arm(self) -> None:
        if self._deadline == math.inf:
            self._deadline = time.monotonic() + self.commit_interval_s

    def _handle(self, con: sqlite3.Connection, op: tuple[Any, ...]) -> None:
        code = op[0]
        if code == _SAMPLES:
            rows = op[1]
            self._taken += len(rows)
            if self._run is not None:
                self._pending.extend(rows)
                self._arm()
        elif code == _EVENT:
            if self._run is not None:
                self._pending_event(op[1])
                self._arm()
        elif code == _BEGIN:
            self._begin(con, op[1], op[2], op[3])
        elif code == _END:
            self._end(con, op[1], op[2], op[3])
        elif code == _DROPPED:
            if self._run is not None:
                self._lose(op[1], op[2])
        elif code == _CALL:
            fn, fut = op[1], op[2]
            self._commit(con)
            if not fut.set_running_or_notify_cancel():
                return
            try:
                con.execute("BEGIN IMMEDIATE")
                try:
                    result = fn(con)
                    con.execute("COMMIT")
                except BaseException:
                    con.execute("ROLLBACK")
                    raise
            except Exception as exc:
                fut.set_exception(exc)
            else:
                fut.set_result(result)

    # Events are kept in order with samples: a marker in the pending list.
    def _pending_event(self, ev: dict[str, Any]) -> None:
        self._pending.append(("__event__", ev))

    def _begin(
        self, con: sqlite3.Connection, meta: dict[str, Any], unix_s: float, fut: Any
    ) -> None:
        self._commit(con)
        if self._run is not None:  # an END was lost: close the old run first
            self._finish(con, "stopped", unix_s, None)
        ctrl = meta.get("controller") or {}
        gains = {k: v for k, v in ctrl.items() if k not in ("type", "mode")}
        settings = {k: v for k, v in meta.items() if k not in ("kind",)}
        try:
            cur = con.execute(
                "INSERT INTO runs (kind, started_at, started_unix, updated_at, plant,"
                " controller_type, mode, gains, reference, Ts, settings)"
                " VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (
                    str(meta.get("kind", "control")),
                    iso_utc(unix_s),
                    unix_s,
                    iso_utc(unix_s),
                    meta.get("plant"),
                    ctrl.get("type"),
                    ctrl.get("mode"),
                    dumps_text(gains),
                    dumps_text(meta.get("reference") or {}),
                    float(meta.get("Ts") or 0.005),
                    dumps_text(settings),
                ),
            )
            run_id = int(cur.lastrowid or 0)
        except (sqlite3.Error, OSError) as exc:
            self.commit_errors += 1
            self._raise_alarm(f"recording failed: cannot create the run ({exc}); not recorded")
            self._run = None
            if not fut.done():
                fut.set_result(None)
            return
        self._run = _Run(run_id)
        if not fut.done():
            fut.set_result(run_id)

    def _end(self, con: sqlite3.Connection, ended: str, unix_s: float, reason: str | None) -> None:
        self._commit(con)
        if self._run is None:
            return
        self._finish(con, ended, unix_s, reason)
        if time.monotonic() - self._last_retention > 60.0:
            try:
                self._apply_retention(con)
            except sqlite3.Error as exc:  # pragma: no cover - retention is best effort
                log.warning("retention failed: %s", exc)

    def _finish(
        self, con: sqlite3.Connection, ended: str, unix_s: float, reason: str | None
    ) -> None:
        run = self._run
        assert run is not None
        self._run = None
        for attempt in range(2):
            try:
                con.execute(
                    "UPDATE runs SET ended=?, stopped_at=?, updated_at=?,"
                    " incomplete=MAX(incomplete, ?),"
                    " incomplete_reason=COALESCE(?, incomplete_reason),"
                    " ticks=?, k_first=?, k_last=?, sum_n=?, sum_e2=?, max_abs_e_deg=?,"
                    " samples_dropped=? WHERE id=?",
                    (
                        ended,
                        iso_utc(unix_s),
                        iso_utc(unix_s),
                        1 if run.incomplete_reason else 0,
                        run.incomplete_reason,
                        run.ticks,
                        run.k_first,
                        run.k_last,
                        run.sum_n,
                        run.sum_e2,
                        run.max_e,
                        run.dropped,
                        run.id,
                    ),
                )
                if reason:
                    con.execute(
                        "UPDATE runs SET summary=json_set(COALESCE(summary, '{}'),"
                        " '$.end_reason', ?) WHERE id=?",
                        (reason, run.id),
                    )
                self.commits += 1
                return
            except (sqlite3.Error, OSError) as exc:
                self.commit_errors += 1
                if attempt == 1:
                    self._raise_alarm(f"run {run.id}: cannot store its end ({exc})")

    def _commit(self, con: sqlite3.Connection) -> None:
        """Write the pending samples and events of the open run in one transaction."""
        self._deadline = math.inf
        pending, self._pending = self._pending, []
        run = self._run
        if run is None or (not pending and not run.dirty):
            return
        t0 = time.perf_counter()
        # Stats are computed on a copy so a failed transaction leaves them as stored.
        k_first, k_last, ticks = run.k_first, run.k_last, run.ticks
        sum_n, sum_e2, max_e = run.sum_n, run.sum_e2, run.max_e
        rows: list[tuple[Any, ...]] = []
        events: list[tuple[Any, ...]] = []
        rid = run.id
        ei = _E_INDEX
        for item in pending:
            if item[0] == "__event__":
                ev = item[1]
                payload = {k: v for k, v in ev.items() if k not in ("k", "kind", "type")}
                events.append((rid, ev.get("k"), str(ev.get("kind", "event")), dumps_text(payload)))
                continue
            k = int(item[0])
            if k_first is None:
                k_first = k
            k_last = k
            ticks += 1
            e = item[ei]
            if e == e and e is not None:  # finite or inf; NaN != NaN
                ef = float(e)
                if math.isfinite(ef):
                    sum_n += 1
                    sum_e2 += ef * ef
                    ae = abs(ef)
                    if max_e is None or ae > max_e:
                        max_e = ae
            rows.append((rid, k, *map(float, item[1:])))
        try:
            if self.fail_next_commit is not None:
                exc, self.fail_next_commit = self.fail_next_commit, None
                raise exc
            con.execute("BEGIN")
            try:
                if rows:
                    con.executemany(_INSERT_SAMPLE, rows)
                if events:
                    con.executemany(
                        "INSERT INTO events (run_id, k, kind, payload) VALUES (?,?,?,?)", events
                    )
                con.execute(
                    "UPDATE runs SET updated_at=?, ticks=?, k_first=?, k_last=?, sum_n=?,"
                    " sum_e2=?, max_abs_e_deg=?, samples_dropped=?,"
                    " incomplete=MAX(incomplete, ?),"
                    " incomplete_reason=COALESCE(incomplete_reason, ?) WHERE id=?",
                    (
                        iso_utc(time.time()),
                        ticks,
                        k_first,
                        k_last,
                        sum_n,
                        sum_e2,
                        max_e,
                        run.dropped,
                        1 if run.incomplete_reason else 0,
                        run.incomplete_reason,
                        rid,
                    ),
                )
                con.execute("COMMIT")
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                raise
        except (sqlite3.Error, OSError) as exc:
            self.commit_errors += 1
            self._lose(len(rows), f"write error: {exc}")
            if events:
                log.warning("run %d: %d events lost to a write error", rid, len(events))
            return
        run.k_first, run.k_last, run.ticks = k_first, k_last, ticks
        run.sum_n, run.sum_e2, run.max_e = sum_n, sum_e2, max_e
        run.dirty = False
        self.commits += 1
        ms = (time.perf_counter() - t0) * 1e3
        self.last_commit_ms = ms
        self.max_commit_ms = max(self.max_commit_ms, ms)

    def _lose(self, n: int, reason: str) -> None:
        run = self._run
        if run is None:
            return
        run.dropped += n
        run.dirty = True
        if run.incomplete_reason is None:
            run.incomplete_reason = reason
        if not run.alarmed:
            run.alarmed = True
            self._raise_alarm(
                f"recording: run {run.id} is incomplete, {n} samples lost ({reason}); "
                "control continues"
            )

    def _raise_alarm(self, message: str) -> None:
        log.error("%s", message)
        self.alarms.append(message)
        if self.on_alarm is not None:
            try:
                self.on_alarm(message)
            except Exception:  # pragma: no cover - the alarm sink must not kill the writer
                log.exception("on_alarm failed")

    # ------------------------------------------------------------------ maintenance
    @staticmethod
    def _mark_interrupted(con: sqlite3.Connection) -> list[int]:
        ids = [r[0] for r in con.execute("SELECT id FROM runs WHERE ended IS NULL")]
        for rid in ids:
            # The stats were committed with the samples, but recompute them from what survived:
            # this is the one place the truth is only on disk.
            n, k0, k1, sn, se2, mx = con.execute(
                "SELECT count(*), min(k), max(k), count(e), COALESCE(sum(e*e), 0.0),"
                " max(abs(e)) FROM samples WHERE run_id=?",
                (rid,),
            ).fetchone()
            con.execute(
                "UPDATE runs SET ended='interrupted', stopped_at=COALESCE(updated_at, started_at),"
                " incomplete=1, incomplete_reason=COALESCE(incomplete_reason,"
                " 'the server stopped without ending the run (crash or kill)'),"
                " ticks=?, k_first=?, k_last=?, sum_n=?, sum_e2=?, max_abs_e_deg=? WHERE id=?",
                (n, k0, k1, sn, se2, mx, rid),
            )
        return ids

    def _apply_retention(self, con: sqlite3.Connection) -> int:
        """Delete old finished runs per :attr:`retention`; returns how many were deleted."""
        self._last_retention = time.monotonic()
        ret = self.retention
        current = self._run.id if self._run is not None else -1
        doomed: list[int] = []
        if ret.max_age_s is not None:
            cutoff = time.time() - ret.max_age_s
            doomed += [
                r[0]
                for r in con.execute(
                    "SELECT id FROM runs WHERE started_unix < ? AND ended IS NOT NULL AND id != ?",
                    (cutoff, current),
                )
            ]
        deleted = self._delete_runs(con, doomed, vacuum=True) if doomed else 0
        if ret.max_bytes is None:
            return deleted
        # By size: estimate how many of the oldest runs to drop from their share of the ticks,
        # delete them, then measure again (pages are not exactly proportional to ticks).
        for _ in range(100):
            page = con.execute("PRAGMA page_size").fetchone()[0]
            used = (
                con.execute("PRAGMA page_count").fetchone()[0]
                - con.execute("PRAGMA freelist_count").fetchone()[0]
            ) * page
            if used <= ret.max_bytes:
                break
            runs = con.execute(
                "SELECT id, ticks FROM runs WHERE ended IS NOT NULL AND id != ? ORDER BY id",
                (current,),
            ).fetchall()
            if not runs:
                break  # only the run being recorded is left; it is never deleted
            total_ticks = con.execute("SELECT COALESCE(sum(ticks), 0) FROM runs").fetchone()[0]
            per_tick = used / max(1, total_ticks)
            batch: list[int] = []
            for rid, ticks in runs:
                batch.append(rid)
                used -= (ticks or 0) * per_tick + page
                if used <= ret.max_bytes:
                    break
            deleted += self._delete_runs(con, batch, vacuum=True)
        return deleted

    @staticmethod
    def _delete_runs(con: sqlite3.Connection, ids: Iterable[int], vacuum: bool = False) -> int:
        ids = list(ids)
        own_txn = not con.in_transaction
        if own_txn:
            con.execute("BEGIN")
        try:
            n = 0
            for rid in ids:
                con.execute("DELETE FROM samples WHERE run_id=?", (rid,))
                con.execute("DELETE FROM events WHERE run_id=?", (rid,))
                n += con.execute("DELETE FROM runs WHERE id=?", (rid,)).rowcount
            if own_txn:
                con.execute("COMMIT")
        except BaseException:
            if own_txn:
                con.execute("ROLLBACK")
            raise
        if vacuum and n and not con.in_transaction:
            # executescript steps the pragma to completion (execute() frees a single page);
            # the passive checkpoint then lets the main file shrink without waiting on readers.
            con.executescript("PRAGMA incremental_vacuum;")
            con.execute("PRAGMA wal_checkpoint(PASSIVE)")
        return n


#: The loop service's ``run`` event actions that end a run, and how the run is stored as ended.
_ENDED_BY_ACTION = {"stop": "stopped", "estop": "estop", "trip": "trip", "shutdown": "shutdown"}


class ServiceRecorder:
    """The loop service's listener that turns its sample and event stream into stored runs.

    A ``run`` event with ``starts_run`` opens a run with the settings the event carries (the
    service puts its settings snapshot in it); one with ``ends_run`` closes it, ``action``
    saying how (stop, estop, trip, shutdown). Every event in between is stored with its k, and
    every sample. Called by the hub in tick order; it only enqueues.

    Parameters
    ----------
    store : RunStore
        Where runs go.
    Ts : float
        The loop's sample time (s), stored with each run.
    """

    def __init__(self, store: RunStore, Ts: float = 0.005) -> None:
        self.store = store
        self.Ts = float(Ts)
        #: The service's run counter -> the database run id (a future, resolved by the writer).
        self.db_ids: dict[int, Future[int]] = {}

    def on_samples(self, samples: list[Sample]) -> None:
        """Queue ticks (only while a run is open)."""
        self.store.on_samples(samples)

    def on_event(self, event: AnyEvent) -> None:
        """Queue an event; open or close a run on ``run`` events."""
        if event.get("kind") == "run" and event.get("starts_run"):
            meta = {
                k: v
                for k, v in event.items()
                if k not in ("kind", "k", "t", "action", "starts_run", "ends_run", "wall_time")
            }
            meta["Ts"] = self.Ts
            meta["k_start"] = event.get("k")
            kind = "identify" if event.get("label") == "identify" else "control"
            fut = self.store.begin_run(meta, kind=kind)
            rid = event.get("run_id")
            if isinstance(rid, int):
                self.db_ids[rid] = fut
                if len(self.db_ids) > 1000:  # a long-lived server: forget the oldest
                    del self.db_ids[min(self.db_ids)]
            self.store.on_event(event)
            return
        self.store.on_event(event)
        if event.get("kind") == "run" and event.get("ends_run"):
            action = str(event.get("action", "stop"))
            reason = event.get("reason")
            self.store.end_run(
                _ENDED_BY_ACTION.get(action, "stopped"), str(reason) if reason else None
            )
