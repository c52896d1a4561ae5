"""Export a recorded run: trace CSV, Parquet, MATLAB ``.mat`` and MCAP, with units and settings.

Every format holds the run's samples in the trace columns (:data:`~pam_control.loop.TRACE_COLUMNS`,
bit for bit what the database holds, NaN kept as NaN where the format has it), the unit of each
column (:data:`TRACE_UNITS`) and the run's settings as metadata (:func:`run_metadata`: controller,
model, reference, plant, load, start time, schema version, ...):

========= =============================================================================
format    layout
========= =============================================================================
csv       the trace CSV of the contract (units and settings are not in it: use the others)
parquet   one table, one column per trace column; each field's metadata ``unit``; the
          schema's metadata ``pam_control.run`` (JSON: :func:`run_metadata`) and
          ``pam_control.events`` (JSON list of the run's events)
mat       one column vector per trace column (``k`` int64, the rest double); ``units`` a
          struct of unit strings; ``meta`` a struct of the scalar settings; ``settings_json``
          and ``events_json`` the whole settings and events as JSON text
mcap      JSON-encoded messages (Foxglove Studio and PlotJuggler open them): topic
          ``/pam/samples``, one message per tick with every column (NaN is ``null``), JSON
          schema ``pam_control.Sample`` whose properties carry the unit; topic
          ``/pam/events``, one message per event at its tick; metadata records
          ``pam_control.run`` (every value JSON text) and ``pam_control.units``. Log
          time: the run's start (UTC, ns since the epoch) plus (k - k_first) Ts
========= =============================================================================

Parquet and MCAP need the optional packages ``pyarrow`` and ``mcap`` (``pip install
pam-control[export]``); :class:`ExportUnavailableError` says so when they are missing. Files are
written beside the target and renamed, so a failed export leaves nothing half-written.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from .. import names
from ..loop import TRACE_COLUMNS
from ..simulate import Trace
from .data import connect_ro, iter_csv_chunks, load_run_trace
from .schema import read_schema_version

__all__ = [
    "FORMATS",
    "MCAP_EVENTS_TOPIC",
    "MCAP_SAMPLES_TOPIC",
    "TRACE_UNITS",
    "ExportResult",
    "ExportUnavailableError",
    "export_run",
    "export_trace",
    "iter_file",
    "media_type",
    "run_metadata",
    "suffix",
]

#: The export formats, in the order a reply lists them (written in :mod:`pam_control.names`).
FORMATS: tuple[str, ...] = names.EXPORT_FORMATS

#: The unit of every trace column (design.md section 5, *The trace CSV*); ``s`` is deg/s for the
#: hardware ASMC (its surface is in deg/s: ``run_metadata`` names the kind).
TRACE_UNITS: dict[str, str] = {
    "k": "tick",
    "t": "s",
    "ref": "deg",
    "theta": "deg",
    "e": "deg",
    "s": "deg",
    "p_hat": "deg",
    "u_raw": "V",
    "u": "V",
    "u1": "V",
    "u2": "V",
    "load_kg": "kg",
    "p_true": "deg",
}

MCAP_SAMPLES_TOPIC = "/pam/samples"
MCAP_EVENTS_TOPIC = "/pam/events"


def _version() -> str:
    try:
        return version("pam-control")
    except PackageNotFoundError:  # a source tree without the distribution installed
        return "unknown"


_SUFFIX = {"csv": ".csv", "parquet": ".parquet", "mat": ".mat", "mcap": ".mcap"}
_MEDIA = {
    "csv": "text/csv; charset=utf-8",
    "parquet": "application/vnd.apache.parquet",
    "mat": "application/x-matlab-data",
    "mcap": "application/octet-stream",
}


class ExportUnavailableError(RuntimeError):
    """A format whose optional package is not installed (the message names the package)."""


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_run` wrote: the file, the format and the number of ticks."""

    path: Path
    format: str
    ticks: int


def media_type(fmt: str) -> str:
    """The HTTP media type of a format."""
    return _MEDIA[_check_format(fmt)]


def suffix(fmt: str) -> str:
    """The file suffix of a format (``.parquet``)."""
    return _SUFFIX[_check_format(fmt)]


def _check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    return fmt


def run_metadata(trace: Trace, schema_version: int | None = None) -> dict[str, Any]:
    """The settings and identity of a recorded run, as written into every export.

    Parameters
    ----------
    trace : Trace
        From :func:`pam_control.runs.data.load_run_trace` (its ``params``).
    schema_version : int, optional
        The run database's schema version.

    Returns
    -------
    dict
        ``run_id``, ``kind``, ``plant``, ``started_at`` (UTC, ISO 8601), ``ended``,
        ``incomplete``, ``incomplete_reason``, ``samples_dropped`` (ticks lost before the
        file), ``ticks_skipped`` (deadlines the loop skipped in the run: ticks missing from its
        time; None for a run recorded before they were counted), ``Ts`` (s), ``k_first``,
        ``ticks``, ``controller``, ``preset``, ``model``, ``reference``, ``load_kg`` (kg),
        ``settings`` (all of them), ``schema_version``, ``units`` (:data:`TRACE_UNITS`) and
        ``exported_by``.
    """
    p = trace.params
    settings = p.get("settings") or {}
    k = trace.columns["k"]
    return {
        "run_id": p.get("run_id"),
        "kind": p.get("kind"),
        "plant": p.get("plant"),
        "started_at": p.get("started_at"),
        "ended": p.get("ended"),
        "incomplete": p.get("incomplete"),
        "incomplete_reason": p.get("incomplete_reason"),
        "samples_dropped": p.get("samples_dropped"),
        "ticks_skipped": p.get("ticks_skipped"),
        "Ts": trace.Ts,
        "k_first": int(k[0]) if len(k) else None,
        "ticks": len(trace),
        "controller": settings.get("controller"),
        "preset": settings.get("preset"),
        "model": settings.get("model"),
        "reference": settings.get("reference"),
        "load_kg": settings.get("load_kg"),
        "settings": settings,
        "schema_version": schema_version,
        "units": dict(TRACE_UNITS),
        "exported_by": f"pam-control {_version()}",
    }


def _json(obj: Any) -> str:
    # NaN/inf are not JSON: null, as the REST replies do.
    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {str(a): fix(b) for a, b in v.items()}
        if isinstance(v, list | tuple):
            return [fix(x) for x in v]
        return v

    return json.dumps(fix(obj), separators=(",", ":"), sort_keys=False)


def _write_parquet(trace: Trace, meta: dict[str, Any], events: list[Any], path: Path) -> None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ExportUnavailableError(
            "format parquet needs the package pyarrow (pip install pam-control[export])"
        ) from None
    fields = [
        pa.field(
            c,
            pa.int64() if c == "k" else pa.float64(),
            metadata={"unit": TRACE_UNITS[c]},
        )
        for c in TRACE_COLUMNS
    ]
    schema = pa.schema(
        fields,
        metadata={"pam_control.run": _json(meta), "pam_control.events": _json(events)},
    )
    table = pa.table([pa.array(trace.columns[c]) for c in TRACE_COLUMNS], schema=schema)
    pq.write_table(table, path, compression="zstd")


def _mat_scalar(v: Any) -> Any:
    if v is None:
        return ""  # MATLAB has no null: an empty string
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, dict | list):
        return _json(v)
    return v


def _write_mat(trace: Trace, meta: dict[str, Any], events: list[Any], path: Path) -> None:
    from scipy.io import savemat

    data: dict[str, Any] = {c: np.asarray(trace.columns[c]) for c in TRACE_COLUMNS}
    data["units"] = dict(TRACE_UNITS)
    data["meta"] = {
        key: _mat_scalar(v) for key, v in meta.items() if key not in ("settings", "units")
    }
    data["settings_json"] = _json(meta["settings"])
    data["events_json"] = _json(events)
    with open(path, "wb") as fh:
        savemat(fh, data, do_compression=True, oned_as="column", long_field_names=True)


def _start_ns(started_at: object) -> int:
    if isinstance(started_at, str) and started_at:
        try:
            dt = datetime.fromisoformat(started_at.replace("Z", "+00:00"))
        except ValueError:
            return 0
        if dt.tzinfo is None:
            dt = dt.replace(tzinfo=UTC)
        return round(dt.timestamp() * 1e6) * 1000
    return 0


def _sample_schema() -> dict[str, Any]:
    props: dict[str, Any] = {
        c: {
            "type": "integer" if c == "k" else ["number", "null"],
            "description": f"{c} ({TRACE_UNITS[c]}); null for NaN",
        }
        for c in TRACE_COLUMNS
    }
    return {
        "title": "pam_control.Sample",
        "description": "one tick of the loop: the trace columns (docs/design.md section 5)",
        "type": "object",
        "properties": props,
        "required": list(TRACE_COLUMNS),
    }


_EVENT_SCHEMA = {
    "title": "pam_control.Event",
    "description": "a change in the run (load step, gain change, reference, model, run start/end)",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "description": "tick at whose boundary it applied"},
        "kind": {"type": "string"},
    },
    "required": ["k", "kind"],
}


def _write_mcap(trace: Trace, meta: dict[str, Any], events: list[Any], path: Path) -> None:
    try:
        from mcap.writer import CompressionType, Writer
    except ImportError:
        raise ExportUnavailableError(
            "format mcap needs the package mcap (pip install pam-control[export])"
        ) from None
    import orjson

    t0 = _start_ns(meta.get("started_at"))
    ts_ns = trace.Ts * 1e9
    k = trace.columns["k"]
    k0 = int(k[0]) if len(k) else 0
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"pam-control {_version()}")
        sid = w.register_schema(
            name="pam_control.Sample",
            encoding="jsonschema",
            data=json.dumps(_sample_schema()).encode(),
        )
        ch = w.register_channel(
            topic=MCAP_SAMPLES_TOPIC,
            message_encoding="json",
            schema_id=sid,
            metadata={"units": json.dumps(TRACE_UNITS)},
        )
        eid = w.register_schema(
            name="pam_control.Event", encoding="jsonschema", data=json.dumps(_EVENT_SCHEMA).encode()
        )
        ech = w.register_channel(topic=MCAP_EVENTS_TOPIC, message_encoding="json", schema_id=eid)
        cols = [trace.columns[c].tolist() for c in TRACE_COLUMNS]
        dumps = orjson.dumps  # NaN -> null
        for seq, row in enumerate(zip(*cols, strict=True)):
            when = t0 + round((row[0] - k0) * ts_ns)
            w.add_message(ch, when, dumps(dict(zip(TRACE_COLUMNS, row, strict=True))), when, seq)
        for seq, ev in enumerate(events):
            ek = ev.get("k")
            when = t0 + round(((ek if isinstance(ek, int) else k0) - k0) * ts_ns)
            w.add_message(ech, max(when, 0), _json(ev).encode(), max(when, 0), seq)
        w.add_metadata(
            "pam_control.run",
            {key: _json(v) for key, v in meta.items()},  # every value JSON text
        )
        w.add_metadata("pam_control.units", dict(TRACE_UNITS))
        w.finish()


_WRITERS: dict[str, Callable[[Trace, dict[str, Any], list[Any], Path], None]] = {
    "parquet": _write_parquet,
    "mat": _write_mat,
    "mcap": _write_mcap,
}


def export_trace(
    trace: Trace, fmt: str, path: str | os.PathLike[str], schema_version: int | None = None
) -> ExportResult:
    """Write a trace (a recorded run's, with its ``params``) in ``fmt`` to ``path``.

    Parameters
    ----------
    trace : Trace
        The run (:func:`pam_control.runs.data.load_run_trace`); its ``params`` give the metadata.
    fmt : {"csv", "parquet", "mat", "mcap"}
        The format (:data:`FORMATS`).
    path : path-like
        The file to write; replaced atomically.
    schema_version : int, optional
        The database's schema version, recorded in the metadata.

    Raises
    ------
    ValueError
        An unknown format.
    ExportUnavailableError
        The format's optional package is missing.
    """
    _check_format(fmt)
    meta = run_metadata(trace, schema_version)
    events = list(trace.params.get("events") or [])

    def write(tmp: Path) -> None:
        if fmt == "csv":
            trace.to_csv(tmp)
        else:
            _WRITERS[fmt](trace, meta, events, tmp)

    out = Path(path)
    _atomic(out, write)
    return ExportResult(out, fmt, len(trace))


def export_run(
    db_path: str | os.PathLike[str] | None,
    run_id: int,
    fmt: str,
    path: str | os.PathLike[str],
) -> ExportResult:
    """Export recorded run ``run_id`` of the database in ``fmt`` to ``path``.

    The CSV is streamed from the database chunk by chunk (:func:`.data.iter_csv_chunks`);
    the other formats read the run into memory (about 110 bytes a tick: 80 MB for an hour).

    Parameters
    ----------
    db_path : path-like or None
        The run database (None: ``$PAM_DB`` or the default).
    run_id : int
        The run.
    fmt : {"csv", "parquet", "mat", "mcap"}
        The format.
    path : path-like
        The file to write (replaced atomically; a failure leaves nothing).

    Returns
    -------
    ExportResult

    Raises
    ------
    ValueError
        An unknown format.
    FileNotFoundError, pam_control.runs.data.RunNotFoundError
        No database, no such run.
    ExportUnavailableError
        The format's optional package is missing.

    Examples
    --------
    >>> export_run("runs.db", 3, "parquet", "run-3.parquet")  # doctest: +SKIP
    """
    _check_format(fmt)
    out = Path(path)
    if fmt == "csv":
        chunks = iter_csv_chunks(db_path, run_id)
        n = [-1]

        def write_csv(tmp: Path) -> None:
            with open(tmp, "w", newline="") as fh:
                for chunk in chunks:
                    fh.write(chunk)
                    n[0] += chunk.count("\n")

        _atomic(out, write_csv)
        return ExportResult(out, fmt, n[0])
    con = connect_ro(db_path)
    try:
        version = read_schema_version(con)
    finally:
        con.close()
    trace = load_run_trace(None if db_path is None else str(db_path), run_id)
    return export_trace(trace, fmt, out, version)


def _atomic(out: Path, write: Callable[[Path], None]) -> None:
    fd, name = tempfile.mkstemp(prefix=out.name + ".", suffix=".part", dir=out.parent or ".")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def iter_file(path: Path, chunk: int = 1 << 20) -> Iterator[bytes]:
    """A file's bytes in chunks (for streaming an export over HTTP)."""
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            yield block
