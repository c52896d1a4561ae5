"""Run storage: every run of the live loop, every event and every tick, in SQLite (WAL).

This module owns the run database's *writes*. A run starts with Start and ends with Stop, E-stop,
a trip or shutdown; a run the server never ended (a crash, ``kill -9``) is marked
``interrupted`` the next time the database is opened. Reads live in
:mod:`pam_control.runs.data` so the offline command line shares them.

Timing is the point of the design. The loop side only calls :meth:`RunStore.on_samples` and
:meth:`RunStore.on_event`, which append to an in-memory queue and return: the loop never waits
on the disk, on a lock held by SQLite, or on a commit. A writer thread drains the queue and
commits at least every ``commit_interval_s`` (default 25 ms, at most 100 ms), so a crash loses at
most that much. In WAL mode with ``synchronous=NORMAL`` a committed transaction survives the
process being killed (it is in the OS page cache); only a power cut can lose the last commits.

A write error (a full disk, an I/O error, a read-only file) never reaches the loop: the writer
drops the batch, marks the run ``incomplete`` with the reason and the number of samples lost,
and raises an alarm once per run through ``on_alarm``, then reports the growing count through
``on_loss``; control carries on. A run the database refuses at its start keeps its count and
gets its row when the file takes writes again; a run that ends meanwhile is stored then. If the
writer falls more than ``max_backlog_s`` behind, the listener drops new samples the same way
rather than grow memory without bound; a writer stuck in one database call (a locked file) is
alarmed by :meth:`RunStore.check_stall`, and a file removed while recording is replaced.
Deadlines the loop skipped during a run (``skipped_fn``, the end event's ``ticks_skipped``) are
stored as ``summary.ticks_skipped`` and make the run incomplete: every hole is flagged.

Retention: finished runs are deleted oldest first when the database outgrows
``Retention.max_bytes`` or a run is older than ``Retention.max_age_s``; the run being recorded is
never deleted.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import resource
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from pam_control.loop import TRACE_COLUMNS, Sample
from pam_control.runs.chunks import CHUNK_TICKS, RAW, pack, pack_array, raw
from pam_control.runs.data import iter_sample_chunks, read_columns
from pam_control.runs.schema import INSERT_CHUNK_SQL, SCHEMA_VERSION, ensure_schema
from server.jsonenc import dumps_text
from server.port.events import AnyEvent

__all__ = [
    "ENDINGS",
    "META_FIELDS",
    "SCHEMA_VERSION",
    "Retention",
    "RunStore",
    "ServiceRecorder",
    "add_annotation",
    "iso_utc",
    "write_meta",
]

#: The keys of a run's start event that are the event's own, not the run's settings.
_NOT_SETTINGS = frozenset(("kind", "k", "t", "action", "starts_run", "ends_run", "wall_time", "by"))

log = logging.getLogger("pam_control.server.storage")

#: How a run can end.
ENDINGS: tuple[str, ...] = ("stopped", "estop", "trip", "shutdown", "interrupted")

# The schema (its DDL, version and migrations) lives next to its reader: pam_control.runs.schema;
# the chunks' layout is pam_control.runs.chunks.
_INSERT_CHUNK = INSERT_CHUNK_SQL
_DELETE_PIECES = "DELETE FROM sample_chunks WHERE run_id=? AND k0>=? AND k0<?"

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


def add_annotation(
    con: sqlite3.Connection,
    text: str,
    *,
    run_id: int | None = None,
    t: float | None = None,
    k: int | None = None,
    by: Mapping[str, str] | None = None,
    recording: int | None = None,
) -> dict[str, Any]:
    """Add an ``annotation`` event to a recorded run on ``con`` (in the caller's transaction).

    Where: ``run_id`` with ``t`` (run time, s, from its first tick ``k_first``) or ``k``, or
    ``k`` alone (the newest run whose ticks ``[k_first, k_last]`` hold it). ``recording`` is
    the run being recorded, which takes notes through the loop instead.

    Returns
    -------
    dict
        The event as :func:`pam_control.runs.data.run_events` reads it, with ``run_id``.

    Raises
    ------
    ValueError
        Naming the field first (``run_id: ...``, ``t: ...``, ``k: ...``): no such run, the run
        being recorded, or a time outside the run's ticks.
    """
    if run_id is not None:
        row = con.execute(
            "SELECT id, k_first, k_last, Ts FROM runs WHERE id=?", (run_id,)
        ).fetchone()
        if row is None:
            raise ValueError(f"run_id: run {run_id} not found")
    else:
        if k is None:
            raise ValueError("run_id: give run_id (with t or k) or k")
        row = con.execute(
            "SELECT id, k_first, k_last, Ts FROM runs WHERE k_first<=? AND k_last>=?"
            " AND id IS NOT ? ORDER BY id DESC LIMIT 1",
            (k, k, recording),
        ).fetchone()
        if row is None:
            raise ValueError(f"k: tick {k} is outside every run (the one in progress included)")
    rid, k_first, k_last, Ts = int(row[0]), row[1], row[2], float(row[3] or 0.005)
    if recording is not None and rid == recording:
        raise ValueError(
            f"run_id: run {rid} is being recorded; annotate it live (POST /api/annotations "
            "with k or without a time)"
        )
    if k_first is None or k_last is None:
        raise ValueError(f"run_id: run {rid} holds no samples to note a time in")
    if t is not None:
        span = (k_last - k_first) * Ts
        if not -Ts / 2 <= t <= span + Ts / 2:
            raise ValueError(f"t: {t:g} s is outside run {rid} (0 to {span:g} s)")
        k = min(max(k_first + round(t / Ts), k_first), k_last)
    elif k is None:
        raise ValueError("t: give t (run time, s) or k for the note")
    elif not k_first <= k <= k_last:
        raise ValueError(f"k: tick {k} is outside run {rid} (ticks {k_first} to {k_last})")
    payload: dict[str, Any] = {"t": (k - k_first) * Ts, "wall_time": time.time(), "text": text}
    if by:
        payload["by"] = dict(by)
    con.execute(
        "INSERT INTO events (run_id, k, kind, payload) VALUES (?,?,?,?)",
        (rid, k, "annotation", dumps_text(payload)),
    )
    return {"run_id": rid, "kind": "annotation", "k": k, **payload}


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
    """The writer thread's view of the run being recorded.

    ``id`` is None while the run has no row yet (the database refused it at the start): its
    samples are counted as lost and the row is tried again at most every
    :data:`RETRY_CREATE_S`, so a store that recovers records the rest of the run with the count.
    """

    id: int | None
    meta: dict[str, Any] = field(default_factory=dict)
    unix_s: float = 0.0
    fut: Any = None
    on_id: Callable[[int], None] | None = None
    retry_at: float = 0.0
    pending_meta: dict[str, str | None] = field(default_factory=dict)
    k_first: int | None = None
    k_last: int | None = None
    ticks: int = 0
    sum_n: int = 0
    sum_e2: float = 0.0
    max_e: float | None = None
    dropped: int = 0
    #: The loop's skipped-deadline counter when the run started (``skipped_fn``), and the run's
    #: skipped deadlines so far (ticks missing from its time: a stalled or stopped loop).
    skipped0: int = 0
    skipped: int = 0
    incomplete_reason: str | None = None
    alarmed: bool = False
    dirty: bool = False
    #: What the last loss report said (samples lost, skipped ticks) and when (monotonic s).
    reported: tuple[int, int] = (0, 0)
    reported_at: float = 0.0
    failing: bool = False
    end_error: str | None = None
    #: The chunk being filled: its rows ``(k, t, ...)`` (consecutive k, at most CHUNK_TICKS),
    #: of which the first ``open_written`` are in the database as raw pieces.
    open_rows: list[tuple[Any, ...]] = field(default_factory=list)
    open_written: int = 0

    def lost_view(self) -> dict[str, Any]:
        """The run's losses for ``status()``: db id, ticks stored, samples lost, ticks skipped."""
        return {
            "db_run_id": self.id,
            "ticks_recorded": self.ticks,
            "samples_lost": self.dropped,
            "ticks_skipped": self.skipped,
            "incomplete_reason": self.incomplete_reason,
            "stored": self.id is not None and not self.failing,
        }


#: Seconds between attempts to create a run's row the database refused at the run's start.
RETRY_CREATE_S = 1.0
#: Seconds between updates of the recording alarm while losses continue.
LOSS_REPORT_S = 0.5
#: Skipped deadlines in a run that raise the recording alarm (20: 0.1 s, a stalled loop); fewer
#: (an overrun or two on a loaded machine) are counted in the run without an alarm.
SKIP_ALARM_TICKS = 20
#: A database call in the writer running longer than this (s) raises the "stalled" alarm.
STALL_ALARM_S = 1.0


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
    on_loss : callable, optional
        ``on_loss(message)`` from the writer thread when the count of a run's lost samples or
        skipped ticks changed after its alarm (at most every :data:`LOSS_REPORT_S`, and once
        more when the store recovers or the run ends); the sink updates the alarm in place.
    skipped_fn : callable, optional
        ``skipped_fn() -> int``: the loop's count of skipped deadlines since it started (read by
        the writer at a run's start and at every commit; a plain integer read).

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
        on_loss: Callable[[str], None] | None = None,
        skipped_fn: Callable[[], int] | None = None,
    ) -> None:
        if not (math.isfinite(commit_interval_s) and 0.0 < commit_interval_s <= 0.1):
            raise ValueError(f"commit_interval_s must be in (0, 0.1] s (got {commit_interval_s})")
        if not (math.isfinite(max_backlog_s) and max_backlog_s > 0):
            raise ValueError(f"max_backlog_s must be > 0 s (got {max_backlog_s})")
        self.path = Path(path).expanduser()
        self.commit_interval_s = float(commit_interval_s)
        self.retention = retention if retention is not None else Retention()
        self.on_alarm = on_alarm
        self.on_loss = on_loss
        self.skipped_fn = skipped_fn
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
        #: The losses of the last run that ended (visible even if its row could not be written).
        self.last_run: dict[str, Any] | None = None
        self._last_obj: _Run | None = None
        #: Runs that ended while the file refused writes: (run, ended, unix_s, reason).
        self._unstored: list[tuple[_Run, str, float, str | None]] = []
        self._unstored_retry = 0.0
        # When the writer entered the database call it is in (monotonic s; 0: none), and
        # whether that stall was alarmed (the loop process's pump checks: check_stall()).
        self._busy_since = 0.0
        self._stall_alarmed = False
        self._ino: tuple[int, int] | None = None
        self._detached = False  # the file vanished and no new one could be created yet
        self._ino_checked = 0.0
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
        pam_control.runs.schema.SchemaVersionError
            The file has a newer schema version than this code's (it is left untouched).
        pam_control.runs.schema.SchemaError
            Not a run database, or a migration failed (rolled back).
        """
        if self._thread is not None:
            return self
        con = self._connect()
        try:
            self.interrupted_on_open = self._mark_interrupted(con)
            self._apply_retention(con)
        except BaseException:
            con.close()
            raise
        self._con = con
        self._ino = self._file_id()
        self._thread = threading.Thread(target=self._writer, name="pam-run-writer", daemon=True)
        self._thread.start()
        return self

    def _connect(self) -> sqlite3.Connection:
        """Open (or create, or migrate) the file: a connection in WAL mode, for the writer."""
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
        except BaseException:
            con.close()
            raise
        return con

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
        self,
        meta: Mapping[str, Any] | None = None,
        kind: str = "control",
        on_id: Callable[[int], None] | None = None,
    ) -> Future[int | None]:
        """Open a new run (ending the one open, if any, as ``stopped``).

        Parameters
        ----------
        meta : mapping, optional
            Settings in force: ``plant``, ``controller`` (the contract's dict), ``reference``,
            ``model``, ``load_kg``, ``Ts``, ... (default: ``meta_fn()``).
        kind : str
            ``"control"`` or ``"identify"``.
        on_id : callable, optional
            ``on_id(run_id)`` from the writer thread if the run's row is created only later
            (the database refused it at the start and recovered during the run).

        Returns
        -------
        Future of int or None
            Resolves to the run id once the writer has created it, or to None at once when the
            database refused it (the alarm says why; the row is tried again during the run).
        """
        if self._recording:
            self.end_run("stopped")
        m = dict(meta) if meta is not None else dict(self.meta_fn() if self.meta_fn else {})
        m.setdefault("kind", kind)
        fut: Future[int | None] = Future()
        self._recording = True
        self._dropping = False
        self._q.put((_BEGIN, m, time.time(), fut, on_id))
        return fut

    def end_run(
        self,
        ended: str = "stopped",
        reason: str | None = None,
        *,
        ticks: int | None = None,
        ticks_skipped: int | None = None,
    ) -> None:
        """Close the open run; ``ended`` is one of :data:`ENDINGS`.

        Parameters
        ----------
        ended : str
            How it ended.
        reason : str, optional
            Why (stored as ``summary.end_reason``).
        ticks : int, optional
            The ticks the loop ran in the run (its end event's count): what the store has not
            got of them (lost before reaching it) is counted in ``samples_dropped``.
        ticks_skipped : int, optional
            The deadlines the loop skipped during the run (its end event's count); default:
            what ``skipped_fn`` says.
        """
        if ended not in ENDINGS:
            raise ValueError(f"ended must be one of {', '.join(ENDINGS)} (got {ended!r})")
        if not self._recording:
            return
        self._recording = False
        self._q.put((_END, ended, time.time(), reason, ticks, ticks_skipped))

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
    def call(
        self, fn: Callable[[sqlite3.Connection], Any], *, transaction: bool = True
    ) -> Future[Any]:
        """Run ``fn(connection)`` in the writer thread, in order with queued data, then commit.

        With ``transaction=False`` ``fn`` runs outside a transaction (it opens its own if it
        writes), so it runs even while the file refuses writes.
        """
        fut: Future[Any] = Future()
        if self._thread is None or self._closed:
            fut.set_exception(RuntimeError("the run store is not open"))
            return fut
        self._q.put((_CALL, fn, fut, transaction))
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

    def set_meta_of(
        self, begin: Future[int | None], changes: Mapping[str, str | None]
    ) -> Future[dict[str, Any] | None]:
        """Set ``label`` / ``notes`` of the run :meth:`begin_run` returned ``begin`` for.

        Queued in order after that run's start, so it never waits for the run's id: resolves to
        ``{"id", "label", "notes"}`` once written, or to None when the run has no row yet (the
        database refused it): the changes are then written with the row, if it is ever created.
        """

        def _set(con: sqlite3.Connection) -> dict[str, Any] | None:
            rid = begin.result(0) if begin.done() else None
            run = self._run
            if rid is None and run is not None and run.fut is begin:
                if run.id is None:
                    run.pending_meta.update(changes)
                    return None
                rid = run.id  # created after the start was answered
            if rid is None:
                return None
            con.execute("BEGIN IMMEDIATE")
            try:
                out = write_meta(con, int(rid), changes)
                con.execute("COMMIT")
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                raise
            return out

        return self.call(_set, transaction=False)

    def add_annotation(
        self,
        text: str,
        *,
        run_id: int | None = None,
        t: float | None = None,
        k: int | None = None,
        by: Mapping[str, str] | None = None,
    ) -> Future[dict[str, Any]]:
        """Add a note to a recorded run (:func:`add_annotation`), in order with queued data;
        never to the run being recorded (the loop notes that one)."""

        def _add(con: sqlite3.Connection) -> dict[str, Any]:
            recording = self._run.id if self._run is not None else None
            return add_annotation(con, text, run_id=run_id, t=t, k=k, by=by, recording=recording)

        return self.call(_add)

    @property
    def current_run_id(self) -> int | None:
        """Id of the run the writer is recording (None between runs, or while it has no row)."""
        r = self._run
        return None if r is None else r.id

    def status(self) -> dict[str, Any]:
        """Figures for ``/api/status`` and ``/metrics``.

        ``run`` has the losses of the run being recorded and ``last_run`` those of the last
        one that ended (:meth:`_Run.lost_view`: ``db_run_id``, ``ticks_recorded``,
        ``samples_lost``, ``ticks_skipped``, ``incomplete_reason``, ``stored``), so a count is
        visible even when the database never took it; ``stalled_s`` is how long the writer has
        been in one database call (0 when it is not).
        """
        run = self._run
        busy = self._busy_since
        return {
            "db": str(self.path),
            "recording": self._recording,
            "run_id": self.current_run_id,
            "backlog": self.backlog,
            "commits": self.commits,
            "commit_errors": self.commit_errors,
            "last_commit_ms": round(self.last_commit_ms, 3),
            "max_commit_ms": round(self.max_commit_ms, 3),
            "stalled_s": round(time.monotonic() - busy, 3) if busy else 0.0,
            "run": None if run is None else run.lost_view(),
            "last_run": self.last_run,
            "alarms": list(self.alarms[-10:]),
        }

    def check_stall(self) -> float:
        """Raise the recording alarm once when a database call has run :data:`STALL_ALARM_S`.

        Called from outside the writer (the loop process's pump, every 10 ms): a locked file
        or a stalled disk holds the writer inside SQLite, where it cannot say so itself.
        Samples meanwhile wait in memory (up to ``max_backlog_s``, then they are dropped and
        counted). Returns the stall so far (s; 0: none).
        """
        busy = self._busy_since
        if not busy:
            return 0.0
        stalled = time.monotonic() - busy
        if stalled >= STALL_ALARM_S and not self._stall_alarmed:
            self._stall_alarmed = True
            self._raise_alarm(
                f"recording: the run writer has been stuck for {stalled:.1f} s in a database "
                f"call on {self.path} (locked by another process, or a stalled disk); ticks "
                "wait in memory and are counted as lost past "
                f"{self._max_backlog} ticks; control continues"
            )
        return stalled

    # ------------------------------------------------------------------ writer thread
    def _writer(self) -> None:
        q = self._q
        while True:
            now = time.monotonic()
            due = self._deadline
            if self._unstored:  # wake up to store them even if nothing arrives
                due = min(due, self._unstored_retry)
            timeout = None if due == math.inf else max(0.0, due - now)
            try:
                op = q.get(timeout=timeout) if timeout is None or timeout > 0 else q.get_nowait()
            except queue.Empty:
                self._guarded_commit()
                continue
            code = op[0]
            if code == _STOP:
                self._guarded_commit()
                if self._con is not None:
                    self._retry_unstored(self._con, force=True)
                return
            con = self._con
            assert con is not None
            self._busy_since = time.monotonic()
            try:
                self._handle(con, op)
            except Exception:  # never let the writer die: the loop would silently lose data
                log.exception("run writer: unexpected error")
            finally:
                self._idle()
            if time.monotonic() >= self._deadline:
                self._guarded_commit()

    def _idle(self) -> None:
        self._busy_since = 0.0
        self._stall_alarmed = False

    def _guarded_commit(self) -> None:
        con = self._con
        assert con is not None
        self._busy_since = time.monotonic()
        try:
            self._commit(con)
        except Exception:  # pragma: no cover - never let the writer die
            log.exception("run writer: unexpected error")
        finally:
            self._idle()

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
            self._begin(con, op[1], op[2], op[3], op[4])
        elif code == _END:
            self._end(con, op[1], op[2], op[3], op[4], op[5])
        elif code == _DROPPED:
            if self._run is not None:
                self._lose(op[1], op[2])
        elif code == _CALL:
            fn, fut = op[1], op[2]
            self._commit(con)
            if not fut.set_running_or_notify_cancel():
                return
            if not op[3]:
                try:
                    fut.set_result(fn(con))
                except Exception as exc:
                    fut.set_exception(exc)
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

    def _skipped_now(self) -> int:
        fn = self.skipped_fn
        if fn is None:
            return 0
        try:
            return int(fn())
        except Exception:  # pragma: no cover - a counter that cannot be read counts nothing
            return 0

    def _begin(
        self,
        con: sqlite3.Connection,
        meta: dict[str, Any],
        unix_s: float,
        fut: Any,
        on_id: Callable[[int], None] | None,
    ) -> None:
        self._commit(con, final=True)
        if self._run is not None:  # an END was lost: close the old run first
            self._finish(con, "stopped", unix_s, None, None, None)
        run = _Run(None, meta=meta, unix_s=unix_s, fut=fut, on_id=on_id)
        run.skipped0 = self._skipped_now()
        self._run = run
        try:
            self._create_row(con, run)
        except (sqlite3.Error, OSError) as exc:
            self.commit_errors += 1
            run.retry_at = time.monotonic() + RETRY_CREATE_S
            run.failing = True
            run.incomplete_reason = self._write_error(exc)
            run.alarmed = True
            self._raise_alarm(
                f"recording: cannot create the run in {self.path} ({self._write_error(exc)}); "
                "its ticks are "
                "counted as lost until the database takes them; control continues"
            )
        if not fut.done():
            fut.set_result(run.id)

    def _create_row(self, con: sqlite3.Connection, run: _Run) -> None:
        """INSERT the run's row (raises the database's error); ``run.id`` once it is stored."""
        meta = run.meta
        ctrl = meta.get("controller") or {}
        gains = {k: v for k, v in ctrl.items() if k not in ("type", "mode")}
        settings = {k: v for k, v in meta.items() if k not in ("kind",)}
        now = time.time()
        con.execute("BEGIN")
        try:
            cur = con.execute(
                "INSERT INTO runs (kind, started_at, started_unix, updated_at, plant,"
                " controller_type, mode, gains, reference, Ts, settings, incomplete,"
                " incomplete_reason, samples_dropped, summary)"
                " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (
                    str(meta.get("kind", "control")),
                    iso_utc(run.unix_s),
                    run.unix_s,
                    iso_utc(now),
                    meta.get("plant"),
                    ctrl.get("type"),
                    ctrl.get("mode"),
                    dumps_text(gains),
                    dumps_text(meta.get("reference") or {}),
                    float(meta.get("Ts") or 0.005),
                    dumps_text(settings),
                    1 if run.incomplete_reason else 0,
                    run.incomplete_reason,
                    run.dropped,
                    dumps_text({"ticks_skipped": run.skipped}),
                ),
            )
            run_id = int(cur.lastrowid or 0)
            if run.pending_meta:
                write_meta(con, run_id, run.pending_meta)
            con.execute("COMMIT")
        except BaseException:
            with contextlib.suppress(sqlite3.Error):
                con.execute("ROLLBACK")
            raise
        run.id = run_id
        run.pending_meta = {}
        self.commits += 1
        if run.fut is not None and run.fut.done() and run.on_id is not None:
            try:  # created late: the start was answered with None
                run.on_id(run_id)
            except Exception:  # pragma: no cover
                log.exception("on_id failed")

    def _end(
        self,
        con: sqlite3.Connection,
        ended: str,
        unix_s: float,
        reason: str | None,
        ticks: int | None,
        skipped: int | None,
    ) -> None:
        self._commit(con, final=True)
        if self._run is None:
            return
        self._finish(con, ended, unix_s, reason, ticks, skipped)
        if time.monotonic() - self._last_retention > 60.0:
            try:
                self._apply_retention(con)
            except sqlite3.Error as exc:  # pragma: no cover - retention is best effort
                log.warning("retention failed: %s", exc)

    def _finish(
        self,
        con: sqlite3.Connection,
        ended: str,
        unix_s: float,
        reason: str | None,
        ticks: int | None,
        skipped: int | None,
    ) -> None:
        run = self._run
        assert run is not None
        self._run = None
        # The loop's own counts settle what the store saw: ticks it never got (lost on the way)
        # are lost samples; deadlines skipped are ticks missing from the run's time.
        if ticks is not None:
            missing = int(ticks) - run.ticks - run.dropped - len(self._pending_rows())
            if missing > 0:
                run.dropped += missing
                if run.incomplete_reason is None:
                    run.incomplete_reason = f"{missing} ticks never reached the recorder"
        run.skipped = int(skipped) if skipped is not None else self._skipped_now() - run.skipped0
        self._note_skipped(run)
        self._last_obj = run
        if not self._store_end(con, run, ended, unix_s, reason):
            # Kept in memory and tried again (every RETRY_CREATE_S) until the file takes it.
            self._unstored.append((run, ended, unix_s, reason))
            self._unstored_retry = time.monotonic() + RETRY_CREATE_S
            self._raise_alarm(
                f"recording: run {run.id if run.id is not None else '(not in the database)'}"
                f" ended but cannot be stored ({run.end_error}); {run.dropped} samples lost, "
                f"{run.skipped} ticks skipped; stored when the database takes writes again"
            )
        self._report_loss(run, force=True)
        self.last_run = {**run.lost_view(), "ended": ended}

    def _store_end(
        self, con: sqlite3.Connection, run: _Run, ended: str, unix_s: float, reason: str | None
    ) -> bool:
        """Write a finished run's end (creating its row if it has none); False on an error."""
        try:
            if run.id is None:  # refused at the start: one more try, so the count is stored
                self._create_row(con, run)
            con.execute("BEGIN")
            try:
                con.execute(
                    "UPDATE runs SET ended=?, stopped_at=?, updated_at=?,"
                    " incomplete=MAX(incomplete, ?),"
                    " incomplete_reason=COALESCE(incomplete_reason, ?),"
                    " ticks=?, k_first=?, k_last=?, sum_n=?, sum_e2=?, max_abs_e_deg=?,"
                    " samples_dropped=?,"
                    " summary=json_set(COALESCE(summary, '{}'), '$.ticks_skipped', ?)"
                    " WHERE id=?",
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
                        run.skipped,
                        run.id,
                    ),
                )
                if reason:
                    con.execute(
                        "UPDATE runs SET summary=json_set(COALESCE(summary, '{}'),"
                        " '$.end_reason', ?) WHERE id=?",
                        (reason, run.id),
                    )
                con.execute("COMMIT")
            except BaseException:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
                raise
        except (sqlite3.Error, OSError) as exc:
            self.commit_errors += 1
            run.failing = True
            run.end_error = self._write_error(exc)
            return False
        self.commits += 1
        run.failing = False
        return True

    def _retry_unstored(self, con: sqlite3.Connection, force: bool = False) -> None:
        """Store the ends of runs the file refused, once it takes writes again."""
        if not self._unstored or (not force and time.monotonic() < self._unstored_retry):
            return
        self._unstored_retry = time.monotonic() + RETRY_CREATE_S
        keep = []
        for item in self._unstored:
            run, ended = item[0], item[1]
            if not self._store_end(con, *item):
                keep.append(item)
                continue
            self._report_loss(run, force=True, recovered=True)
            if self._last_obj is run:
                self.last_run = {**run.lost_view(), "ended": ended}
        self._unstored = keep

    def _pending_rows(self) -> list[Any]:
        return [p for p in self._pending if p[0] != "__event__"]

    def _note_skipped(self, run: _Run) -> None:
        """Mark the run incomplete once the loop has skipped deadlines in it."""
        if run.skipped > 0 and run.incomplete_reason is None:
            run.incomplete_reason = (
                f"the loop skipped deadlines: ticks missing from the run's time "
                f"(a stalled or stopped loop process; {run.skipped} at first count)"
            )
            run.dirty = True

    @staticmethod
    def _chunk_ops(
        run: _Run, rows: list[tuple[Any, ...]], final: bool
    ) -> tuple[list[tuple[str, tuple[Any, ...]]], list[tuple[Any, ...]], int]:
        """The statements that store ``rows`` (``(k, t, ...)``), and the open chunk after them.

        A failed transaction puts ``run``'s open chunk back as it was (its pieces are still in
        the file), and the next rows, no longer consecutive, close it.
        """
        rid = run.id
        Ts = float(run.meta.get("Ts") or 0.005)
        ops: list[tuple[str, tuple[Any, ...]]] = []
        # Appended to in place (copying it every commit would cost more than the rest): if the
        # transaction fails, _commit truncates it back to its length before.
        open_rows, written = run.open_rows, run.open_written

        def close() -> None:
            nonlocal open_rows, written
            if open_rows:
                k0, n = int(open_rows[0][0]), len(open_rows)
                if written:
                    ops.append((_DELETE_PIECES, (rid, k0, k0 + n)))
                ops.append((_INSERT_CHUNK, (rid, k0, n, pack(open_rows, Ts))))
            open_rows, written = [], 0

        for r in rows:
            if open_rows and r[0] != open_rows[-1][0] + 1:
                close()
            open_rows.append(r)
            if len(open_rows) >= CHUNK_TICKS:
                close()
        if final:
            close()
        if len(open_rows) > written:
            piece = open_rows[written:]
            ops.append((_INSERT_CHUNK, (rid, int(piece[0][0]), len(piece), raw(piece))))
            written = len(open_rows)
        return ops, open_rows, written

    def _commit(self, con: sqlite3.Connection, final: bool = False) -> None:
        """Write the pending samples and events of the open run in one transaction.

        The ticks go into the chunk being filled: a raw piece per commit (what is new since the
        last), and once the chunk is full (or k jumps, or ``final``: the run ends) one packed
        chunk in place of its pieces (:mod:`pam_control.runs.chunks`).
        """
        self._deadline = math.inf
        self._retry_unstored(con)
        run = self._run
        if run is None:
            self._pending = []
            return
        skipped = self._skipped_now() - run.skipped0
        if skipped > run.skipped:
            run.skipped = skipped
            run.dirty = True
            self._note_skipped(run)
        self._check_file(run)
        con = self._con or con  # a new file if the old one vanished
        if run.id is None:
            if time.monotonic() < run.retry_at:
                self._drop_pending(run, "the database refused the run at its start")
                return
            try:
                self._create_row(con, run)
            except (sqlite3.Error, OSError) as exc:
                self.commit_errors += 1
                run.retry_at = time.monotonic() + RETRY_CREATE_S
                self._drop_pending(run, self._write_error(exc))
                return
        pending, self._pending = self._pending, []
        if not pending and not run.dirty and not (final and run.open_rows):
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
            if k_last is not None and k <= k_last:  # the loop's k only grows: never seen
                log.warning("run %s: tick %d after tick %d not stored", rid, k, k_last)
                continue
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
            rows.append((k, *map(float, item[1:])))
        saved_open = (run.open_rows, len(run.open_rows), run.open_written)
        chunk_ops, open_rows, open_written = self._chunk_ops(run, rows, final)
        try:
            if self.fail_next_commit is not None:
                injected, self.fail_next_commit = self.fail_next_commit, None
                raise injected
            con.execute("BEGIN")
            try:
                for sql, params in chunk_ops:
                    con.execute(sql, params)
                if events:
                    con.executemany(
                        "INSERT INTO events (run_id, k, kind, payload) VALUES (?,?,?,?)", events
                    )
                con.execute(
                    "UPDATE runs SET updated_at=?, ticks=?, k_first=?, k_last=?, sum_n=?,"
                    " sum_e2=?, max_abs_e_deg=?, samples_dropped=?,"
                    " incomplete=MAX(incomplete, ?),"
                    " incomplete_reason=COALESCE(incomplete_reason, ?),"
                    " summary=CASE WHEN ? > 0 THEN json_set(COALESCE(summary, '{}'),"
                    " '$.ticks_skipped', ?) ELSE summary END WHERE id=?",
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
                        run.skipped,
                        run.skipped,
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
            run.failing = True
            opened, n_open, n_written = saved_open  # the open chunk as it was before
            del opened[n_open:]
            run.open_rows, run.open_written = opened, n_written
            self._lose(len(rows), self._write_error(exc))
            if events:
                log.warning("run %d: %d events lost to a write error", rid, len(events))
            return
        run.k_first, run.k_last, run.ticks = k_first, k_last, ticks
        run.sum_n, run.sum_e2, run.max_e = sum_n, sum_e2, max_e
        run.open_rows, run.open_written = open_rows, open_written
        run.dirty = False
        if run.failing:  # the store took data again: say so, with the final count
            run.failing = False
            self._report_loss(run, force=True, recovered=True)
        elif run.skipped != run.reported[1]:
            self._report_loss(run)
        self.commits += 1
        ms = (time.perf_counter() - t0) * 1e3
        self.last_commit_ms = ms
        self.max_commit_ms = max(self.max_commit_ms, ms)

    def _drop_pending(self, run: _Run, reason: str) -> None:
        """The run has no row: its pending samples are lost (counted), its events logged."""
        pending, self._pending = self._pending, []
        n = sum(1 for p in pending if p[0] != "__event__")
        if len(pending) > n:
            log.warning("run without a row: %d events lost", len(pending) - n)
        if n:
            self._lose(n, reason)

    def _check_file(self, run: _Run) -> None:
        """Once a second: is the file we write still the one at the path (not deleted)?

        Deleted or replaced, what would be written goes to a file nobody can open again, and
        the run's stored part is gone with it. The writer lets go of it (closing it removes its
        WAL, which must not meet a new file), writes nowhere meanwhile (every write fails and is
        counted) and creates a database at the path again, trying once a second; the run goes on
        in it, the ticks stored before counted as lost.
        """
        now = time.monotonic()
        if now - self._ino_checked < 1.0:
            return
        self._ino_checked = now
        if not self._detached:
            if self._file_id() == self._ino:
                return
            gone = run.ticks
            self.commit_errors += 1
            old = self._con
            if old is not None:
                with contextlib.suppress(sqlite3.Error):
                    old.close()
            # no tables: every write fails (counted as lost) until a file is there again
            self._con = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
            self._detached = True
            run.id = None
            run.retry_at = 0.0
            run.dropped += gone
            run.k_first = run.k_last = None
            run.ticks, run.sum_n, run.sum_e2, run.max_e = 0, 0, 0.0, None
            run.open_rows, run.open_written = [], 0
            run.failing = True
            reason = f"the run database {self.path} was removed or replaced while recording"
            run.incomplete_reason = run.incomplete_reason or reason
            run.alarmed = True
            self._raise_alarm(
                f"recording: {reason}: {gone} ticks lost with it; a new database is created "
                "there and the run goes on in it; control continues"
            )
        try:
            new = self._connect()
        except Exception as exc:  # tried again in a second; the alarm stands
            log.warning("run database %s cannot be created again: %s", self.path, exc)
            return
        mem = self._con
        self._con = new
        self._ino = self._file_id()
        self._detached = False
        if mem is not None:
            mem.close()

    def _write_error(self, exc: BaseException) -> str:
        """``write error: ...`` with SQLite's error name and, where it can be told, the cause.

        SQLite reports a failed ``write()`` as a plain "disk I/O error"; the two usual causes
        are checked here (cheap, and only after an error): the process's file-size limit
        (EFBIG) and a full file system (ENOSPC).
        """
        text = f"write error: {exc}"
        name = getattr(exc, "sqlite_errorname", None)
        causes: list[str] = [str(name)] if name else []
        try:
            soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
            if soft != resource.RLIM_INFINITY:
                causes.append(f"file-size limit of {soft} bytes on this process: EFBIG")
        except (OSError, ValueError):  # pragma: no cover
            pass
        try:
            free = shutil.disk_usage(self.path.parent).free
            if free < 1024 * 1024:
                causes.append(f"file system full, {free} bytes free: ENOSPC")
        except OSError:  # pragma: no cover
            pass
        return f"{text} ({'; '.join(causes)})" if causes else text

    def _file_id(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return (st.st_dev, st.st_ino)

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
            run.reported = (run.dropped, run.skipped)
            run.reported_at = time.monotonic()
            self._raise_alarm(
                f"recording: run {run.id} is incomplete, {n} samples lost ({reason}); "
                "control continues"
            )
        else:
            self._report_loss(run)

    def _report_loss(self, run: _Run, force: bool = False, recovered: bool = False) -> None:
        """Tell ``on_loss`` the run's counts (at most every :data:`LOSS_REPORT_S` unless forced)."""
        counts = (run.dropped, run.skipped)
        if counts == run.reported and not recovered:
            return
        if run.dropped == 0 and run.skipped < SKIP_ALARM_TICKS:
            return  # a few overruns: counted in the run and in the loop's figures, no alarm
        now = time.monotonic()
        if not force and now - run.reported_at < LOSS_REPORT_S:
            return
        run.reported, run.reported_at = counts, now
        name = f"run {run.id}" if run.id is not None else "the run (not in the database)"
        state = (
            "recording again"
            if recovered
            else ("still failing" if run.failing else "ended" if self._run is not run else "")
        )
        msg = (
            f"recording: {name} is incomplete, {run.dropped} samples lost, "
            f"{run.skipped} ticks skipped ({run.incomplete_reason})"
            + (f"; {state}" if state else "")
            + "; control continues"
        )
        log.warning("%s", msg)
        if self.on_loss is not None:
            try:
                self.on_loss(msg)
            except Exception:  # pragma: no cover - the sink must not kill the writer
                log.exception("on_loss failed")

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
        ids = con.execute("SELECT id, Ts FROM runs WHERE ended IS NULL").fetchall()
        for rid, Ts in ids:
            con.execute("BEGIN IMMEDIATE")
            try:
                RunStore._interrupted(con, rid, float(Ts or 0.005))
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise
        return [rid for rid, _Ts in ids]

    @staticmethod
    def _interrupted(con: sqlite3.Connection, rid: int, Ts: float) -> None:
        """Mark run ``rid`` interrupted (in the caller's transaction), its figures from disk."""
        # Its open chunk is raw pieces: packed now, as the run's end would have.
        RunStore._compact(con, rid, Ts)
        # The stats were committed with the samples, but recompute them from what survived:
        # this is the one place the truth is only on disk. As the writer counts them: the
        # finite e, e*e added in tick order.
        k, ev = read_columns(con, rid, ("e",))
        e = ev["e"][np.isfinite(ev["e"])]
        n, sn = len(k), len(e)
        k0 = int(k[0]) if n else None
        k1 = int(k[-1]) if n else None
        with np.errstate(over="ignore"):  # a huge e: inf, as the writer's own sum
            se2 = float(np.cumsum(e * e)[-1]) if sn else 0.0
        mx = float(np.abs(e).max()) if sn else None
        con.execute(
            "UPDATE runs SET ended='interrupted', stopped_at=COALESCE(updated_at, started_at),"
            " incomplete=1, incomplete_reason="
            "'the server stopped without ending the run (crash or kill)'"
            " || COALESCE('; before: ' || incomplete_reason, ''),"
            " ticks=?, k_first=?, k_last=?, sum_n=?, sum_e2=?, max_abs_e_deg=? WHERE id=?",
            (n, k0, k1, sn, se2, mx, rid),
        )

    @staticmethod
    def _compact(con: sqlite3.Connection, rid: int, Ts: float) -> int:
        """Pack a run's raw pieces into chunks (consecutive k, at most CHUNK_TICKS each).

        Returns the number of pieces replaced.
        """
        pieces = con.execute(
            "SELECT k0, n FROM sample_chunks WHERE run_id=? AND substr(data, 1, 1)=? ORDER BY k0",
            (rid, bytes((RAW,))),
        ).fetchall()
        if not pieces:
            return 0
        groups: list[list[tuple[int, int]]] = []
        for k0, n in pieces:
            g = groups[-1] if groups else None
            if g and k0 == g[-1][0] + g[-1][1] and sum(p[1] for p in g) + n <= CHUNK_TICKS:
                g.append((k0, n))
            else:
                groups.append([(k0, n)])
        for g in groups:
            lo, hi = g[0][0], g[-1][0] + g[-1][1]
            parts = [v for _k0, v in iter_sample_chunks(con, rid, lo, hi)]
            values = np.concatenate(parts)[: hi - lo]
            con.execute(_DELETE_PIECES, (rid, lo, hi))
            con.execute(_INSERT_CHUNK, (rid, lo, hi - lo, pack_array(values, lo, Ts)))
        return len(pieces)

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
                con.execute("DELETE FROM sample_chunks WHERE run_id=?", (rid,))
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
        #: The service's run counter -> the database run id (a future, resolved by the writer;
        #: None when the database refused the run, replaced by the id if it is created later).
        self.db_ids: dict[int, Future[int | None]] = {}

    def on_samples(self, samples: list[Sample]) -> None:
        """Queue ticks (only while a run is open)."""
        self.store.on_samples(samples)

    def on_event(self, event: AnyEvent) -> None:
        """Queue an event; open or close a run on ``run`` events."""
        if event.get("kind") == "run" and event.get("starts_run"):
            meta = {k: v for k, v in event.items() if k not in _NOT_SETTINGS}
            meta["Ts"] = self.Ts
            meta["k_start"] = event.get("k")
            kind = "identify" if event.get("label") == "identify" else "control"
            rid = event.get("run_id")
            on_id = self._late_id(rid) if isinstance(rid, int) else None
            fut = self.store.begin_run(meta, kind=kind, on_id=on_id)
            if isinstance(rid, int):
                self.db_ids[rid] = fut
                if len(self.db_ids) > 1000:  # a long-lived server: forget the oldest
                    del self.db_ids[min(self.db_ids)]
            self.store.on_event(event)
            return
        self.store.on_event(event)
        if event.get("kind") == "run" and event.get("ends_run"):
            ev: Mapping[str, Any] = event
            action = str(ev.get("action", "stop"))
            reason = ev.get("reason")
            ticks = ev.get("ticks")
            skipped = ev.get("ticks_skipped")
            self.store.end_run(
                _ENDED_BY_ACTION.get(action, "stopped"),
                str(reason) if reason else None,
                ticks=ticks if isinstance(ticks, int) else None,
                ticks_skipped=skipped if isinstance(skipped, int) else None,
            )

    def _late_id(self, svc_run: int) -> Callable[[int], None]:
        def _set(db_id: int) -> None:  # writer thread; a dict item assignment is atomic
            fut: Future[int | None] = Future()
            fut.set_result(int(db_id))
            self.db_ids[svc_run] = fut

        return _set

    def set_meta_of_run(
        self, svc_run: int, changes: Mapping[str, str | None]
    ) -> Future[dict[str, Any] | None]:
        """Set ``label`` / ``notes`` of the service's run ``svc_run`` without waiting for its id.

        Call after the run's start event has reached this listener (the hub pumped). Resolves
        to ``{"id", "label", "notes"}``, or to None when the run has no row yet (the changes go
        with the row if the database takes it later); raises ``LookupError`` for a run this
        recorder never saw.
        """
        begin = self.db_ids.get(svc_run)
        if begin is None:
            fut: Future[dict[str, Any] | None] = Future()
            fut.set_exception(LookupError(f"run {svc_run} was not seen by the recorder"))
            return fut
        return self.store.set_meta_of(begin, changes)
