"""Read recorded runs from the run database (read-only, stdlib :mod:`sqlite3`).

The live server (``server/runs/storage.py``) records every run of the loop -- metadata, events and
one row per tick in the trace columns -- in an SQLite file. This module reads it back for the
offline side: :func:`load_run_trace` gives a :class:`~pam_control.simulate.Trace` (so
``pam-control identify --run ID`` fits a recorded run exactly like a trace CSV), and
:func:`iter_csv_chunks` streams a run as trace CSV text, chunk by chunk, never holding the run in
memory. Nothing here writes: connections are opened with SQLite's ``mode=ro``, and refuse a file
whose schema version is not this code's (the schema, its version and its migrations are in
:mod:`pam_control.runs.schema`).

It also owns where the database lives by default (:func:`default_db_path`), so the server and the
command line agree on it.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..controllers.registry import key_gains
from ..loop import TRACE_COLUMNS
from ..valves import U_MAX_V
from .chunks import CHUNK_TICKS, VALUE_COLUMNS, decode
from .schema import CHUNK_SELECT_SQL, check_readable

# numpy and what needs it are imported by the functions that build arrays: listing runs
# (``pam-control runs list``) and streaming one as CSV need none of it.
if TYPE_CHECKING:
    import numpy as np

    from ..simulate import Trace

__all__ = [
    "COMMAND_METRICS",
    "DB_ENV",
    "ENVELOPE_MAX_BUCKETS",
    "CommandColumns",
    "RunNotFoundError",
    "connect_ro",
    "count_runs",
    "default_db_path",
    "format_csv_row",
    "get_run",
    "iter_csv_chunks",
    "iter_sample_chunks",
    "list_runs",
    "load_run_trace",
    "read_columns",
    "read_command_columns",
    "read_envelope",
    "read_samples",
    "resolve_db_path",
    "run_command_metrics",
    "run_events",
    "run_segments",
    "run_step_metrics",
]

#: Environment variable naming the run database (the server's ``PAM_DB`` setting).
DB_ENV = "PAM_DB"

#: Rows fetched per round trip when streaming a run (bounded memory: ~13 floats per row).
_CHUNK_ROWS = 5000

_VALUE_INDEX = {c: i for i, c in enumerate(VALUE_COLUMNS)}


class RunNotFoundError(LookupError, ValueError):
    """No run with this id in the database (a ``ValueError`` too, so CLIs report it in one line)."""

    def __init__(self, run_id: int, db_path: str | Path) -> None:
        self.run_id = run_id
        super().__init__(f"run {run_id} not found in {db_path}")


def default_db_path(env: Mapping[str, str] | None = None) -> Path:
    """The default run database: ``$XDG_DATA_HOME/pam-control/runs.db``.

    ``XDG_DATA_HOME`` falls back to ``~/.local/share`` when unset, empty or relative (the XDG
    base-directory rule).

    Parameters
    ----------
    env : mapping, optional
        Environment to read (``os.environ`` by default).
    """
    env = os.environ if env is None else env
    base = env.get("XDG_DATA_HOME", "")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".local" / "share"
    return root / "pam-control" / "runs.db"


def resolve_db_path(
    db: str | os.PathLike[str] | None, env: Mapping[str, str] | None = None
) -> Path:
    """The database to use: ``db`` if given, else ``$PAM_DB``, else :func:`default_db_path`."""
    env = os.environ if env is None else env
    if db is not None and str(db) != "":
        return Path(db).expanduser()
    if env.get(DB_ENV):
        return Path(env[DB_ENV]).expanduser()
    return default_db_path(env)


def connect_ro(db_path: str | os.PathLike[str] | None) -> sqlite3.Connection:
    """Open the run database read-only.

    Raises
    ------
    FileNotFoundError
        If there is no database at the path (a read never creates one).
    pam_control.runs.schema.SchemaVersionError
        The file's schema version is not the one this code reads
        (:func:`.schema.check_readable`).
    """
    path = resolve_db_path(db_path)
    if not path.is_file():
        raise FileNotFoundError(f"no run database at {path}")
    # mode=ro: a reader can never create, migrate or lock the file for writing. A WAL database
    # opened read-only still sees every committed transaction (the -shm file exists while the
    # server has it open).
    con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False)
    con.execute("PRAGMA busy_timeout=5000")
    try:
        check_readable(con, path)
    except BaseException:
        con.close()
        raise
    return con


def _run_row_to_dict(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    for key in ("settings", "summary"):
        raw = d.get(key)
        d[key] = json.loads(raw) if raw else {}
    d["incomplete"] = bool(d.get("incomplete"))
    # Deadlines the loop skipped during the run (ticks missing from its time: a stalled or
    # stopped loop); counted since issue 19, None for a run recorded before.
    skipped = d["summary"].get("ticks_skipped") if isinstance(d["summary"], dict) else None
    d["ticks_skipped"] = int(skipped) if isinstance(skipped, int | float) else None
    ticks = int(d.get("ticks") or 0)
    d["ticks"] = ticks
    d["duration_s"] = ticks * float(d.get("Ts") or 0.0)
    n = int(d.pop("sum_n", 0) or 0)
    sum_e2 = d.pop("sum_e2", None)
    d["rmse_deg"] = math.sqrt(sum_e2 / n) if n and sum_e2 is not None else None
    # What the run started with, for telling runs apart in a list: the preset (None: custom
    # settings, or a run recorded before presets were stored) and the kind's key gains.
    ctrl = d["settings"].get("controller")
    d["preset"] = d["settings"].get("preset")
    d["key_gains"] = key_gains(ctrl if isinstance(ctrl, dict) else None)
    return d


_RUN_FIELDS = (
    "id, kind, started_at, stopped_at, ended, incomplete, incomplete_reason, plant, "
    "controller_type, mode, Ts, k_first, k_last, ticks, samples_dropped, sum_n, sum_e2, "
    "max_abs_e_deg, settings, summary, label, notes"
)


def list_runs(con: sqlite3.Connection, limit: int = 50, offset: int = 0) -> list[dict[str, Any]]:
    """Runs newest first (``limit`` rows from ``offset``), with their whole-run metrics."""
    con.row_factory = sqlite3.Row
    rows = con.execute(
        f"SELECT {_RUN_FIELDS} FROM runs ORDER BY id DESC LIMIT ? OFFSET ?", (limit, offset)
    ).fetchall()
    return [_run_row_to_dict(r) for r in rows]


def count_runs(con: sqlite3.Connection) -> int:
    """How many runs the database holds."""
    return int(con.execute("SELECT count(*) FROM runs").fetchone()[0])


def get_run(con: sqlite3.Connection, run_id: int) -> dict[str, Any] | None:
    """One run's metadata (None if there is no such run)."""
    con.row_factory = sqlite3.Row
    row = con.execute(f"SELECT {_RUN_FIELDS} FROM runs WHERE id=?", (run_id,)).fetchone()
    return None if row is None else _run_row_to_dict(row)


def run_events(
    con: sqlite3.Connection, run_id: int, limit: int | None = None
) -> list[dict[str, Any]]:
    """A run's events in order: ``{"k", "kind", ...payload}`` (the first ``limit`` if given)."""
    out: list[dict[str, Any]] = []
    for k, kind, payload in con.execute(
        "SELECT k, kind, payload FROM events WHERE run_id=? ORDER BY seq LIMIT ?",
        (run_id, -1 if limit is None else limit),
    ):
        ev = json.loads(payload) if payload else {}
        ev["k"] = k
        ev["kind"] = kind
        out.append(ev)
    return out


def format_csv_row(row: tuple[Any, ...], _repr: Any = repr) -> str:
    """One trace CSV line, formatted exactly as :meth:`Trace.to_csv` does (NULL/NaN -> empty).

    ``row`` is ``(k, t, ref, ...)`` as read from the database: an int and floats or None (the
    writer stores floats only, so ``repr`` gives what ``repr(float(v))`` gives in the trace).
    """
    # v != v is NaN; the per-row cost is ~12 float reprs, so keep everything else minimal.
    return (
        str(row[0])
        + ","
        + ",".join(["" if v is None or v != v else _repr(v) for v in row[1:]])
        + "\n"
    )


def iter_sample_chunks(
    con: sqlite3.Connection, run_id: int, k_from: int | None = None, k_to: int | None = None
) -> Iterator[tuple[int, np.ndarray]]:
    """A run's stored ticks, chunk by chunk in k order: ``(k0, values)``.

    ``values`` is ``n`` x 12 float64 (the trace columns after ``k``, in order) for the ticks
    ``k0 .. k0 + n - 1`` (:mod:`pam_control.runs.chunks`; NaN as stored). Only the chunks
    holding a tick in ``k_from <= k < k_to`` are read (None: no bound); they are not trimmed.
    """
    q, params = "SELECT k0, n, data FROM sample_chunks WHERE run_id=?", [run_id]
    if k_from is not None:  # a chunk holds at most CHUNK_TICKS ticks: the index bounds it
        q += " AND k0>?"
        params.append(int(k_from) - CHUNK_TICKS)
    if k_to is not None:
        q += " AND k0<?"
        params.append(int(k_to))
    cur = con.execute(q + " ORDER BY k0" if len(params) > 1 else CHUNK_SELECT_SQL, params)
    for k0, n, data in cur:
        if k_from is not None and k0 + n <= k_from:
            continue
        yield int(k0), decode(data, int(n), int(k0))


def read_columns(
    con: sqlite3.Connection,
    run_id: int,
    columns: tuple[str, ...] = VALUE_COLUMNS,
    k_from: int | None = None,
    k_to: int | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A run's ``k`` (int64) and ``columns`` (float64, NaN as stored) for ``k_from <= k < k_to``.

    Raises
    ------
    ValueError
        A column that is not a trace column after ``k``.
    """
    import numpy as np

    bad = [c for c in columns if c not in _VALUE_INDEX]
    if bad:
        raise ValueError(f"columns: unknown column {bad[0]!r} (one of {', '.join(VALUE_COLUMNS)})")
    idx = [_VALUE_INDEX[c] for c in columns]
    ks: list[np.ndarray] = []
    vs: list[np.ndarray] = []
    for k0, v in iter_sample_chunks(con, run_id, k_from, k_to):
        k = np.arange(k0, k0 + len(v), dtype=np.int64)
        keep = np.ones(len(k), dtype=bool)
        if k_from is not None:
            keep &= k >= k_from
        if k_to is not None:
            keep &= k < k_to
        ks.append(k[keep])
        vs.append(v[keep][:, idx])
    k_all = np.concatenate(ks) if ks else np.empty(0, dtype=np.int64)
    v_all = np.concatenate(vs) if vs else np.empty((0, len(idx)))
    return k_all, {c: v_all[:, j].copy() for j, c in enumerate(columns)}


def iter_csv_chunks(
    db_path: str | os.PathLike[str] | None, run_id: int, chunk_rows: int = _CHUNK_ROWS
) -> Iterator[str]:
    """Stream a run as trace CSV text: the header, then chunks of ``chunk_rows`` lines.

    Memory stays bounded by one chunk whatever the run's length. The connection is opened
    before the first chunk is yielded, so a missing run raises at once.

    Raises
    ------
    FileNotFoundError, RunNotFoundError
    """
    con = connect_ro(db_path)
    try:
        if con.execute("SELECT 1 FROM runs WHERE id=?", (run_id,)).fetchone() is None:
            raise RunNotFoundError(run_id, resolve_db_path(db_path))
    except BaseException:
        con.close()
        raise
    return _csv_gen(con, run_id, chunk_rows)


def _csv_gen(con: sqlite3.Connection, run_id: int, chunk_rows: int) -> Iterator[str]:
    try:
        yield ",".join(TRACE_COLUMNS) + "\n"
        lines: list[str] = []
        fmt = format_csv_row
        for k0, v in iter_sample_chunks(con, run_id):
            lines.extend(fmt((k, *row)) for k, row in enumerate(v.tolist(), k0))
            while len(lines) >= chunk_rows:
                yield "".join(lines[:chunk_rows])
                del lines[:chunk_rows]
        if lines:
            yield "".join(lines)
    finally:
        con.close()


def load_run_trace(db_path: str | None, run_id: int) -> Trace:
    """A recorded run as a :class:`~pam_control.simulate.Trace`.

    Parameters
    ----------
    db_path : str or None
        The run database; None means ``$PAM_DB`` or :func:`default_db_path`.
    run_id : int
        The run's id (``pam-control runs list``).

    Returns
    -------
    Trace
        Columns in the trace order (``k`` int64, the rest float64, NULL read as NaN),
        ``Ts`` of the run, and ``params`` holding the run's metadata (``run_id``, ``kind``,
        ``plant``, ``settings``, ``ended``, ``incomplete``, ``incomplete_reason``,
        ``samples_dropped``, ``ticks_skipped``, ``events``).

    Raises
    ------
    FileNotFoundError
        No database at the path.
    RunNotFoundError
        No such run.

    Examples
    --------
    >>> tr = load_run_trace("runs.db", 3)  # doctest: +SKIP
    >>> tr.theta[:3]                        # doctest: +SKIP
    """

    from ..simulate import Trace

    con = connect_ro(db_path)
    try:
        meta = get_run(con, run_id)
        if meta is None:
            raise RunNotFoundError(run_id, resolve_db_path(db_path))
        con.row_factory = None
        k, values = read_columns(con, run_id)
        events = run_events(con, run_id)
    finally:
        con.close()
    cols: dict[str, Any] = {"k": k, **values}
    cols = {name: cols[name] for name in TRACE_COLUMNS}
    Ts = float(meta.get("Ts") or 0.005)
    params = {
        "run_id": run_id,
        "kind": meta.get("kind"),
        "plant": meta.get("plant"),
        "settings": meta.get("settings", {}),
        "ended": meta.get("ended"),
        "incomplete": meta.get("incomplete"),
        "incomplete_reason": meta.get("incomplete_reason"),
        "samples_dropped": meta.get("samples_dropped"),
        "ticks_skipped": meta.get("ticks_skipped"),
        "started_at": meta.get("started_at"),
        "events": events,
    }
    return Trace(cols, Ts, params)


#: The command figures of a run and of each segment (:func:`.metrics.command_metrics`).
COMMAND_METRICS: tuple[str, ...] = ("saturated_fraction", "chattering_v", "du_sign_flips_per_s")


class CommandColumns:
    """A run's commands tick by tick: ``k``, ``u``, ``u_raw`` (V) and the ``u_max`` in force (V).

    ``u_max`` comes from the controller the run started with (``settings.controller``) and every
    ``controller`` event after it (a change applies from its k on).
    """

    __slots__ = ("Ts", "k", "u", "u_max", "u_raw")

    def __init__(
        self,
        k: np.ndarray,
        u: np.ndarray,
        u_raw: np.ndarray,
        u_max: np.ndarray,
        Ts: float,
    ) -> None:
        self.k = k
        self.u = u
        self.u_raw = u_raw
        self.u_max = u_max
        self.Ts = Ts

    def metrics(self, k_from: int | None = None, k_to: int | None = None) -> dict[str, Any]:
        """:data:`COMMAND_METRICS` over the ticks ``k_from <= k < k_to`` (None: no bound).

        Ticks with a non-finite ``u`` are left out; each figure is None when no tick is left.
        """
        import numpy as np

        from ..metrics import command_metrics

        lo = 0 if k_from is None else int(np.searchsorted(self.k, k_from, "left"))
        hi = len(self.k) if k_to is None else int(np.searchsorted(self.k, k_to, "left"))
        u, ur, um = self.u[lo:hi], self.u_raw[lo:hi], self.u_max[lo:hi]
        ok = np.isfinite(u)
        if not ok.any():
            return dict.fromkeys(COMMAND_METRICS)
        ur = np.where(np.isfinite(ur[ok]), ur[ok], 0.0)
        return command_metrics(u[ok], ur, um[ok], self.Ts)


def _u_max_of(controller: object) -> float | None:
    if isinstance(controller, Mapping):
        v = controller.get("u_max")
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
            return float(v)
    return None


def read_command_columns(
    con: sqlite3.Connection, run_id: int, events: list[dict[str, Any]] | None = None
) -> CommandColumns:
    """A run's ``k``, ``u``, ``u_raw`` and the ``u_max`` in force at each tick.

    Raises
    ------
    RunNotFoundError
        No such run.
    """
    import numpy as np

    row = con.execute("SELECT Ts, settings FROM runs WHERE id=?", (run_id,)).fetchone()
    if row is None:
        raise RunNotFoundError(run_id, "the database")
    Ts = float(row[0] or 0.005)
    settings = json.loads(row[1]) if row[1] else {}
    evs = run_events(con, run_id) if events is None else events
    start = _u_max_of(settings.get("controller") if isinstance(settings, dict) else None)
    changes: list[tuple[int, float]] = []
    for ev in evs:
        um = _u_max_of(ev.get("controller")) if ev.get("kind") == "controller" else None
        if um is not None and isinstance(ev.get("k"), int):
            changes.append((int(ev["k"]), um))
    k, v = read_columns(con, run_id, ("u", "u_raw"))
    u_max = np.full(len(k), start if start is not None else U_MAX_V)
    for kc, um in sorted(changes):
        u_max[np.searchsorted(k, kc, "left") :] = um
    return CommandColumns(k, v["u"], v["u_raw"], u_max, Ts)


def run_command_metrics(
    con: sqlite3.Connection,
    run_id: int,
    events: list[dict[str, Any]] | None = None,
    columns: CommandColumns | None = None,
) -> dict[str, Any]:
    """A whole run's :data:`COMMAND_METRICS`: saturated fraction (|u_raw| > the u_max in force),
    mean |du| per tick (V) and command reversals per second (1/s); None for a run without ticks.
    """
    cols = read_command_columns(con, run_id, events) if columns is None else columns
    return cols.metrics()


#: Event kinds that change nothing in the loop: they do not cut a run into segments.
NOT_CHANGES = frozenset({"annotation"})


def run_segments(
    con: sqlite3.Connection,
    run_id: int,
    events: list[dict[str, Any]] | None = None,
    max_segments: int | None = None,
    columns: CommandColumns | None = None,
) -> list[dict[str, Any]]:
    """Tracking and command metrics between consecutive events of a run.

    The run's ticks ``[k_first, k_last]`` are cut at every event's k (a change applies at the
    boundary before its tick, so an event at k opens the segment that starts at k). Each segment
    reports ``k_from``, ``k_to`` (exclusive), ``start_s``/``stop_s`` from the run's first tick
    (s), ``ticks`` and ``rmse_deg``, ``max_abs_e_deg`` over its finite e samples (None when it has
    none), the command figures of :data:`COMMAND_METRICS` (:class:`CommandColumns`), and the
    kinds of the events that open it (a note, :data:`NOT_CHANGES`, opens none).

    Parameters
    ----------
    con : sqlite3.Connection
        An open run database.
    run_id : int
        The run.
    events : list of dict, optional
        The run's events (:func:`run_events`), if already read.
    max_segments : int, optional
        Return at most this many (the first ones): a script that changes a gain at 20 Hz for an
        hour makes 72,000 segments.
    columns : CommandColumns, optional
        The run's commands (:func:`read_command_columns`), if already read.
    """
    row = con.execute("SELECT k_first, k_last, Ts FROM runs WHERE id=?", (run_id,)).fetchone()
    if row is None:
        raise RunNotFoundError(run_id, "the database")
    k_first, k_last, Ts = row
    if k_first is None or k_last is None:
        return []
    Ts = float(Ts or 0.005)
    evs = run_events(con, run_id) if events is None else events
    opened: dict[int, list[str]] = {}
    for ev in evs:
        k = ev.get("k")
        if ev.get("kind") in NOT_CHANGES:  # a note changes nothing: no new segment
            continue
        if isinstance(k, int) and k_first < k <= k_last:
            label = str(ev.get("kind"))
            if ev.get("action"):
                label += f":{ev['action']}"
            opened.setdefault(k, []).append(label)
    cuts = [k_first, *sorted(opened), k_last + 1]
    if max_segments is not None and len(cuts) - 1 > max_segments:
        cuts = cuts[: max_segments + 1]
    first_kinds = [
        f"{ev.get('kind')}:{ev['action']}" if ev.get("action") else str(ev.get("kind"))
        for ev in evs
        if ev.get("k") is not None and ev["k"] <= k_first
    ]
    cols = read_command_columns(con, run_id, evs) if columns is None else columns
    import numpy as np

    ks, ev = read_columns(con, run_id, ("e",), cuts[0], cuts[-1])
    e_all = ev["e"]
    out: list[dict[str, Any]] = []
    for i in range(len(cuts) - 1):
        a, b = cuts[i], cuts[i + 1]
        lo, hi = np.searchsorted(ks, [a, b], "left")
        e = e_all[lo:hi]
        e = e[~np.isnan(e)]  # version 2 stored NaN as NULL, which count(e) and sum(e*e) skip
        n, n_e = int(hi - lo), len(e)
        # cumsum adds in tick order, as SQL's sum(e*e) over the rows did
        with np.errstate(over="ignore"):
            se2 = float(np.cumsum(e * e)[-1]) if n_e else None
        mx = float(np.abs(e).max()) if n_e else None
        out.append(
            {
                "k_from": a,
                "k_to": b,
                "start_s": (a - k_first) * Ts,
                "stop_s": (b - k_first) * Ts,
                "ticks": int(n),
                "rmse_deg": math.sqrt(se2 / n_e) if n_e and se2 is not None else None,
                "max_abs_e_deg": float(mx) if mx is not None else None,
                **cols.metrics(a, b),
                "opened_by": first_kinds if i == 0 else opened.get(a, []),
            }
        )
    return out


def run_step_metrics(
    con: sqlite3.Connection, run_id: int, events: list[dict[str, Any]] | None = None
) -> list[dict[str, Any]]:
    """The step metrics of a run's reference steps and load steps
    (:func:`pam_control.stepmetrics.run_steps`), t from the run's first tick (s).

    Raises
    ------
    RunNotFoundError
        No such run.
    """

    from ..stepmetrics import run_steps

    row = con.execute("SELECT Ts FROM runs WHERE id=?", (run_id,)).fetchone()
    if row is None:
        raise RunNotFoundError(run_id, "the database")
    Ts = float(row[0] or 0.005)
    evs = run_events(con, run_id) if events is None else events
    k, v = read_columns(con, run_id, ("ref", "theta", "e"))
    if len(k) < 3:
        return []
    t = (k - k[0]) * Ts
    loads: list[tuple[int, float, float]] = []
    for ev in evs:
        if ev.get("kind") == "load" and isinstance(ev.get("k"), int):
            try:
                loads.append((int(ev["k"]), float(ev["previous_kg"]), float(ev["mass_kg"])))
            except (KeyError, TypeError, ValueError):
                continue
    return [dict(m) for m in run_steps(t, v["ref"], v["theta"], v["e"], k, loads, Ts)]


def read_samples(
    con: sqlite3.Connection,
    run_id: int,
    offset: int = 0,
    limit: int = 10_000,
    step: int = 1,
    columns: tuple[str, ...] = TRACE_COLUMNS,
) -> dict[str, Any]:
    """Part of a run's samples, column-wise (for plotting a past run over the live view).

    Parameters
    ----------
    offset : int
        First tick to return, counted from the run's first tick.
    limit : int
        Most rows to return.
    step : int
        Keep every ``step``-th tick (decimation for long runs).
    columns : tuple of str
        Trace columns to return (``k`` is always included).

    Returns
    -------
    dict
        ``{"k": [...], <column>: [...], "next_offset": int or None}``; NaN is None.
    """
    bad = [c for c in columns if c not in TRACE_COLUMNS]
    if bad:
        raise ValueError(f"columns: unknown column {bad[0]!r} (one of {', '.join(TRACE_COLUMNS)})")
    cols = ("k", *[c for c in columns if c != "k"])
    row = con.execute("SELECT k_first FROM runs WHERE id=?", (run_id,)).fetchone()
    if row is None:
        raise RunNotFoundError(run_id, "the database")
    import numpy as np

    k0 = row[0] if row[0] is not None else 0
    vals = [_VALUE_INDEX[c] for c in cols[1:]]
    ks: list[int] = []
    rows: list[list[float]] = []
    for c0, v in iter_sample_chunks(con, run_id, k0 + offset):
        k = np.arange(c0, c0 + len(v), dtype=np.int64)
        keep = (k >= k0 + offset) & ((k - k0) % step == 0)
        ks.extend(k[keep].tolist())
        rows.extend(v[keep][:, vals].tolist())
        if len(ks) > limit:
            break
    more = len(ks) > limit
    ks, rows = ks[:limit], rows[:limit]
    out: dict[str, Any] = {"k": ks}
    for j, c in enumerate(cols[1:]):
        out[c] = [v if math.isfinite(v) else None for v in (r[j] for r in rows)]
    out["next_offset"] = (ks[-1] - k0 + step) if more and ks else None
    return out


#: Most buckets :func:`read_envelope` returns (a chart is at most a few thousand pixels wide).
ENVELOPE_MAX_BUCKETS = 10_000


def read_envelope(
    con: sqlite3.Connection,
    run_id: int,
    columns: tuple[str, ...],
    buckets: int = 1000,
    k_from: int | None = None,
    k_to: int | None = None,
) -> dict[str, Any]:
    """A run's samples decimated to the min and max of equal buckets of ticks (for long windows).

    Parameters
    ----------
    columns : tuple of str
        Trace columns after ``k`` (values in their trace units: deg, V, kg).
    buckets : int
        How many equal buckets of ticks span ``[k_from, k_to)``, 1 ..
        :data:`ENVELOPE_MAX_BUCKETS` (cut to the number of ticks).
    k_from, k_to : int, optional
        The loop ticks covered, ``k_from <= k < k_to``; default: the run's first stored tick
        and one past its last (the run being recorded: its newest stored tick).

    Returns
    -------
    dict
        ``{"k_from", "k_to", "buckets", "bucket_ticks", "k": [...], <column>: {"min": [...],
        "max": [...]}}``: one entry per bucket holding a stored tick, ``k`` its first tick; a
        signal without a finite value in a bucket is None there. No stored tick: empty lists.
    """
    from ..decimate import MinMaxBuckets

    bad = [c for c in columns if c not in _VALUE_INDEX]
    if bad or not columns:
        raise ValueError(
            f"columns: {bad[0] if bad else '(none)'!r} is not a trace column "
            f"(one or more of {', '.join(VALUE_COLUMNS)})"
        )
    if not 1 <= buckets <= ENVELOPE_MAX_BUCKETS:
        raise ValueError(f"buckets: must be 1 .. {ENVELOPE_MAX_BUCKETS} (got {buckets})")
    if con.execute("SELECT 1 FROM runs WHERE id=?", (run_id,)).fetchone() is None:
        raise RunNotFoundError(run_id, "the database")
    if k_from is None or k_to is None:
        lo, hi = con.execute(
            "SELECT min(k0), max(k0 + n) FROM sample_chunks WHERE run_id=?", (run_id,)
        ).fetchone()
        k_from = int(lo) if k_from is None and lo is not None else k_from
        k_to = int(hi) if k_to is None and hi is not None else k_to
    out: dict[str, Any] = {"k_from": k_from, "k_to": k_to, "buckets": 0, "bucket_ticks": None}
    empty = {"k": [], **{c: {"min": [], "max": []} for c in columns}}
    if k_from is None or k_to is None or k_to <= k_from:
        return {**out, **empty}
    idx = [_VALUE_INDEX[c] for c in columns]
    acc = MinMaxBuckets(k_from, k_to, buckets, len(idx))
    import numpy as np

    for c0, v in iter_sample_chunks(con, run_id, k_from, k_to):
        acc.add(np.arange(c0, c0 + len(v), dtype=np.int64), v[:, idx])
    first, lo_v, hi_v = acc.result()

    def _list(a: np.ndarray) -> list[float | None]:
        return [x if math.isfinite(x) else None for x in a.tolist()]

    out.update(buckets=acc.buckets, bucket_ticks=(k_to - k_from) / acc.buckets)
    out["k"] = first.tolist()
    for j, c in enumerate(columns):
        out[c] = {"min": _list(lo_v[:, j]), "max": _list(hi_v[:, j])}
    return out
