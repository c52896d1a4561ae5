"""The run database's sample chunks: a run's ticks packed column-wise, bit-exact.

Since schema version 3 a run's samples are stored in ``sample_chunks`` rows, each holding the
trace columns (``t`` ... ``p_true``) of ``n`` ticks with consecutive k from ``k0``:

- a **packed** chunk (up to :data:`CHUNK_TICKS` ticks) stores, per column, the IEEE bits of each
  value XORed with a prediction -- ``t`` with ``(k - k_ref) Ts``, ``e`` with ``ref - theta``,
  ``u`` with ``u_raw``, ``u1`` / ``u2`` with eq. (2)'s valve voltages of ``u``, every other
  column with its previous tick's value -- byte-shuffled (the 8 bytes of the values in 8
  planes) and compressed with zstd. A prediction that holds makes the column zeros; one that
  does not costs bytes, never bits: XOR is its own inverse, so every value (NaN and its
  payload, -0.0, +-inf, subnormals) comes back as it was.
- a **raw** piece stores the values as they are (float64, tick by tick): the recorder writes one
  per commit (every ~25 ms) while a chunk fills, so a killed process loses no more than it did
  with one row per tick, and replaces the pieces by one packed chunk once it is full (or the run
  ends, or k jumps).

The first byte of ``data`` says which (:data:`RAW`, :data:`PACKED`). The readers
(:mod:`pam_control.runs.data`) decode both with :func:`decode`; the writer is
``server/runs/storage.py``.

Examples
--------
>>> import math
>>> rows = [(k, 0.005 * k, 1.0, 0.5, 0.5, -0.0, math.nan, 1.0, 1.0, 3.0, 1.0, 0.0, math.inf)
...         for k in range(10, 13)]
>>> blob = pack(rows, 0.005)
>>> [v.hex() for v in decode(blob, 3)[:, 4].tolist()]  # s
['-0x0.0p+0', '-0x0.0p+0', '-0x0.0p+0']
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from ..loop import TRACE_COLUMNS
from ..valves import U0_V, VALVE_MAX_V, VALVE_MIN_V

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "CHUNK_TICKS",
    "PACKED",
    "RAW",
    "VALUE_COLUMNS",
    "ZSTD_LEVEL",
    "decode",
    "pack",
    "pack_array",
    "raw",
    "raw_array",
]

#: The trace columns a chunk stores (``k`` is ``k0 + i``).
VALUE_COLUMNS: tuple[str, ...] = tuple(c for c in TRACE_COLUMNS if c != "k")

#: Ticks in a full packed chunk (2 s at 200 Hz): measured on a twin hour, 25.7 MB per rig-hour
#: (200: 29.6, 1000: 24.0; ``benchmarks/bench_storage.py``).
CHUNK_TICKS = 400

#: zstd's level for packed chunks (3: its default; 9 saves 1 % for twice the time).
ZSTD_LEVEL = 3

#: ``data[0]`` of a raw piece and of a packed chunk.
RAW = 0
PACKED = 1

_NV = len(VALUE_COLUMNS)
_I = {c: i for i, c in enumerate(VALUE_COLUMNS)}
# header of a packed chunk after its first byte: k_ref (int64) and Ts (float64) of t's prediction
_HEAD = struct.Struct("<qd")


def raw_array(values: np.ndarray) -> bytes:
    """A raw piece of ``values`` (``n`` x 12 float64, the value columns in trace order)."""
    import numpy as np

    return bytes((RAW,)) + np.ascontiguousarray(values, dtype="<f8").tobytes()


def raw(rows: Sequence[Sequence[Any]]) -> bytes:
    """A raw piece of ``rows`` (``(k, t, ref, ...)`` in trace order, consecutive k)."""
    # struct, not numpy: the recorder writes one of a few ticks every commit
    flat = [float(v) for r in rows for v in r[1:]]
    return bytes((RAW,)) + struct.pack(f"<{len(flat)}d", *flat)


def _predict(c: str, v: np.ndarray, k_ref: int, Ts: float, k0: int) -> np.ndarray | None:
    """Column ``c``'s predicted values (float64) from the columns of ``v`` it depends on."""
    import numpy as np

    with np.errstate(invalid="ignore", over="ignore"):
        if c == "t":
            k = np.arange(k0, k0 + len(v), dtype=np.int64)
            return (k - k_ref).astype(np.float64) * Ts
        if c == "e":
            return v[:, _I["ref"]] - v[:, _I["theta"]]
        if c == "u":
            return v[:, _I["u_raw"]]
        if c == "u1":
            return np.clip(U0_V + v[:, _I["u"]], VALVE_MIN_V, VALVE_MAX_V)
        if c == "u2":
            return np.clip(U0_V - v[:, _I["u"]], VALVE_MIN_V, VALVE_MAX_V)
    return None


# Decoding order: a predicted column after the columns it is predicted from.
_ORDER = ("ref", "theta", "s", "p_hat", "u_raw", "load_kg", "p_true", "t", "e", "u", "u1", "u2")
assert sorted(_ORDER) == sorted(VALUE_COLUMNS)


def pack_array(values: np.ndarray, k0: int, Ts: float) -> bytes:
    """A packed chunk of ``values`` (``n`` x 12 float64) for the ticks ``k0 .. k0 + n - 1``.

    ``Ts`` (s) is the run's sample time, for ``t``'s prediction.
    """
    import numpy as np
    import zstandard

    v = np.ascontiguousarray(values, dtype=np.float64)
    n = len(v)
    t0 = float(v[0, _I["t"]]) if n else 0.0
    k_ref = k0 - round(t0 / Ts) if n and Ts > 0 and abs(t0 / Ts) < 2.0**62 else k0
    bits = v.view(np.uint64)
    planes = np.empty((_NV, n), dtype=np.uint64)
    for j, c in enumerate(_ORDER):
        x = bits[:, _I[c]]
        p = _predict(c, v, k_ref, Ts, k0)
        if p is not None:
            planes[j] = x ^ p.view(np.uint64)
        else:
            planes[j, :1] = x[:1]
            np.bitwise_xor(x[1:], x[:-1], out=planes[j, 1:])
    # byte shuffle: plane b holds byte b of every value of every column
    shuffled = planes.astype("<u8").view(np.uint8).reshape(_NV, n, 8).transpose(0, 2, 1)
    body = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(shuffled.tobytes())
    return bytes((PACKED,)) + _HEAD.pack(int(k_ref), float(Ts)) + body


def pack(rows: Sequence[Sequence[Any]], Ts: float) -> bytes:
    """A packed chunk of ``rows`` (``(k, t, ref, ...)`` in trace order, consecutive k)."""
    import numpy as np

    a = np.array(rows, dtype=np.float64)
    return pack_array(a[:, 1:], int(rows[0][0]), Ts)


def decode(data: bytes, n: int, k0: int = 0) -> np.ndarray:
    """The values of a chunk or piece: ``n`` x 12 float64, the value columns in trace order.

    Parameters
    ----------
    data : bytes
        ``sample_chunks.data``.
    n : int
        ``sample_chunks.n``, its ticks.
    k0 : int
        ``sample_chunks.k0``, its first tick (for ``t``'s prediction).

    Raises
    ------
    ValueError
        Not a chunk this code knows, or not ``n`` ticks of it.
    """
    import numpy as np

    data = bytes(data)
    kind = data[0] if data else -1
    if kind == RAW:
        if len(data) != 1 + 8 * _NV * n:
            raise ValueError(f"raw sample piece of {len(data)} bytes is not {n} ticks")
        return np.frombuffer(data, dtype="<f8", offset=1).reshape(n, _NV).astype(np.float64)
    if kind != PACKED:
        raise ValueError(f"unknown sample chunk kind {kind}")
    import zstandard

    k_ref, Ts = _HEAD.unpack_from(data, 1)
    body = zstandard.ZstdDecompressor().decompress(data[1 + _HEAD.size :])
    if len(body) != 8 * _NV * n:
        raise ValueError(f"packed sample chunk of {len(body)} bytes is not {n} ticks")
    planes = (
        np.frombuffer(body, dtype=np.uint8)
        .reshape(_NV, 8, n)
        .transpose(0, 2, 1)
        .copy()
        .view("<u8")
        .reshape(_NV, n)
        .astype(np.uint64)
    )
    out = np.empty((n, _NV), dtype=np.float64)
    bits = out.view(np.uint64)
    for j, c in enumerate(_ORDER):
        p = _predict(c, out, k_ref, Ts, k0)  # from the columns decoded before it
        if p is not None:
            bits[:, _I[c]] = planes[j] ^ p.view(np.uint64)
        else:
            bits[:, _I[c]] = np.bitwise_xor.accumulate(planes[j])
    return out
