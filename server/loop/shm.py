"""Shared memory between the loop process and the web process: one block, fixed layout.

The loop process (:mod:`server.loop.process`) writes, the web process (:mod:`server.loop.remote`)
reads; nothing in here pickles a Python object per tick. One ``multiprocessing.shared_memory``
block, created by the web process (which also unlinks it), holds:

``header``
    64 int64 slots: the loop's pid and current k, the e-stop request and acknowledgement counters
    (:data:`H_ESTOP_REQ` and :data:`H_ESTOP_REQ_K`), the web side's heartbeat
    (:data:`H_WEB_BEAT_NS`; those three are the slots the web side writes), the sample and event
    write counters, and the cumulative timing counters and lateness histogram.
``samples``
    A ring of ``ring_rows`` rows of float64: the trace columns of
    :data:`pam_control.loop.TRACE_COLUMNS` (k as a float, exact below 2**53), then the row's
    sequence number. Row ``n`` lives in slot ``n % ring_rows``.
``timing``
    The lateness, compute time and wake-up time (ns, int64) of the last ``window`` ticks, for the
    percentiles of ``/api/status`` (the web side sorts them, the loop only stores them).
``events``
    A ring of ``event_slots`` slots of ``event_bytes`` bytes: one event each, as JSON, with its
    index, its stamp (how many samples were written before it, so the reader can put it back in
    tick order among the samples) and its length.

Every ring is a single-writer sequence lock: the writer fills a slot, then its sequence number,
then the ring's counter; the reader copies a range, then reads the counter again and drops what
may have been overwritten meanwhile (older than counter - size), and checks each slot's own
sequence number. Stores are not reordered with other stores on x86-64 (TSO); on a weakly
ordered CPU the per-slot check still catches a slot seen before its data, at worst as a row
read one pump later.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import secrets
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np
import orjson

from pam_control.loop import TRACE_COLUMNS
from server.jsonenc import dumps
from server.port.timing import LATENESS_BUCKETS_S, TimingSnapshot, window_snapshot

__all__ = [
    "H_BEAT_NS",
    "H_ESTOP_DONE",
    "H_ESTOP_DONE_K",
    "H_ESTOP_REQ",
    "H_ESTOP_REQ_K",
    "H_K",
    "H_K_DONE",
    "H_PID",
    "H_WEB_BEAT_NS",
    "EventReader",
    "EventWriter",
    "Layout",
    "LoopShm",
    "SampleReader",
    "SampleWriter",
    "ShmTimingStats",
]

MAGIC = 0x50414D4C4F4F5031  # "PAMLOOP1"

# -- header slots (int64) ----------------------------------------------------------------------
H_MAGIC = 0
H_PID = 1  #: the loop process's pid
H_K = 2  #: the tick being started (written at each tick boundary, before the e-stop check)
H_ESTOP_REQ = 3  #: e-stop requests (the web side increments; the only slot it writes)
H_ESTOP_REQ_K = 4  #: H_K as the web side read it when it made the last request
H_ESTOP_DONE = 5  #: the last request the loop has applied
H_ESTOP_DONE_K = 6  #: the tick it applied at (first tick in the safe state)
H_SAMPLES = 7  #: rows written to the sample ring
H_EVENTS = 8  #: events written to the event ring
H_BEAT_NS = 9  #: time.monotonic_ns() of the last tick boundary
H_EVENTS_OVERSIZE = 10  #: events too large for a slot (stored as a stub)
H_K_DONE = 11  #: the next tick to run (written after each tick): ``k`` of ``/api/status``
#: time.monotonic_ns() when the web side's event loop last read the rings (the web side writes
#: it at its frame rate; 0: not armed, the loop does not watch it)
H_WEB_BEAT_NS = 12
# timing counters
H_T_TICKS = 16
H_T_OVERRUNS = 17
H_T_SKIPPED = 18
H_T_LATE_MAX = 19
H_T_LATE_SUM = 20
H_T_COMP_SUM = 21
H_T_I = 22
H_T_HIST = 24  # len(LATENESS_BUCKETS_S) + 1 slots
HEADER_SLOTS = 64

N_COLS = len(TRACE_COLUMNS)
ROW_COLS = N_COLS + 1  # the trace columns, then the row's sequence number
_ROW_DATA = struct.Struct(f"<{N_COLS}d")
_F64 = struct.Struct("<d")
_EV_META = struct.Struct("<qq")  # stamp, length (the index is written last, separately)
_I64 = struct.Struct("<q")

assert H_T_HIST + len(LATENESS_BUCKETS_S) + 1 <= HEADER_SLOTS


@dataclass(frozen=True)
class Layout:
    """Sizes of the block (picklable: the loop process attaches by ``name``).

    Parameters
    ----------
    name : str
        The shared-memory block's name.
    ring_rows : int
        Rows of the sample ring (ticks).
    window : int
        Ticks in the timing window (percentiles).
    event_slots : int
        Slots of the event ring.
    event_bytes : int
        Bytes per event slot (the JSON of one event, at most).
    """

    name: str
    ring_rows: int = 12_000
    window: int = 12_000
    event_slots: int = 512
    event_bytes: int = 8192

    @property
    def offsets(self) -> tuple[int, int, int, int, int]:
        """Byte offsets of header, samples, timing, event metadata, event data; and the size."""
        h = 0
        s = h + HEADER_SLOTS * 8
        t = s + self.ring_rows * ROW_COLS * 8
        em = t + self.window * 3 * 8
        ed = em + self.event_slots * 3 * 8
        return s, t, em, ed, ed + self.event_slots * self.event_bytes


class LoopShm:
    """The block, mapped, with numpy views of its parts.

    Use :meth:`create` (the web side) or :meth:`attach` (the loop process).
    """

    def __init__(self, shm: shared_memory.SharedMemory, layout: Layout, owner: bool) -> None:
        self.shm = shm
        self.layout = layout
        self.owner = owner
        s, t, em, ed, _size = layout.offsets
        buf = shm.buf
        assert buf is not None
        self.buf: memoryview = buf
        self.header = np.ndarray((HEADER_SLOTS,), dtype=np.int64, buffer=buf, offset=0)
        self.samples = np.ndarray(
            (layout.ring_rows, ROW_COLS), dtype=np.float64, buffer=buf, offset=s
        )
        self.timing = np.ndarray((layout.window, 3), dtype=np.int64, buffer=buf, offset=t)
        self.ev_meta = np.ndarray((layout.event_slots, 3), dtype=np.int64, buffer=buf, offset=em)
        self.ev_data_offset = ed
        self.samples_offset = s
        self.timing_offset = t
        self.ev_meta_offset = em
        self._closed = False

    @classmethod
    def create(
        cls,
        ring_rows: int = 12_000,
        window: int = 12_000,
        event_slots: int = 512,
        event_bytes: int = 8192,
    ) -> LoopShm:
        """A new zeroed block with a random name (the web side; it owns and unlinks it)."""
        name = f"pam-loop-{os.getpid()}-{secrets.token_hex(4)}"
        layout = Layout(name, int(ring_rows), int(window), int(event_slots), int(event_bytes))
        size = layout.offsets[4]
        shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        out = cls(shm, layout, owner=True)
        out.header[:] = 0
        out.samples[:, -1] = -1.0  # no row written yet
        out.ev_meta[:, 0] = -1
        out.header[H_MAGIC] = MAGIC
        return out

    @classmethod
    def attach(cls, layout: Layout) -> LoopShm:
        """Map an existing block (the loop process)."""
        shm = shared_memory.SharedMemory(name=layout.name, create=False)
        out = cls(shm, layout, owner=False)
        if int(out.header[H_MAGIC]) != MAGIC:
            out.close()
            raise RuntimeError(f"shared memory {layout.name!r} is not a pam-control loop block")
        return out

    def close(self) -> None:
        """Unmap (views first: the buffer cannot close while numpy arrays export it)."""
        if self._closed:
            return
        self._closed = True
        for attr in ("header", "samples", "timing", "ev_meta", "buf"):
            with contextlib.suppress(AttributeError):
                delattr(self, attr)
        with contextlib.suppress(BufferError, OSError):
            self.shm.close()

    def unlink(self) -> None:
        """Remove the name (the mapping of either process stays valid until it closes)."""
        with contextlib.suppress(FileNotFoundError):
            self.shm.unlink()


# -- the loop side ---------------------------------------------------------------------------------
class SampleWriter:
    """Writes :class:`~pam_control.loop.Sample` rows into the ring (one thread only)."""

    def __init__(self, mem: LoopShm) -> None:
        self.mem = mem
        self.buf = mem.buf
        self.rows = mem.layout.ring_rows
        self.base = mem.samples_offset
        self.row_bytes = ROW_COLS * 8
        self.seq = int(mem.header[H_SAMPLES])
        self.header = mem.header

    def write_one(self, s: Any) -> None:
        """Append one sample (a tuple in trace order) and publish it (about a microsecond)."""
        seq = self.seq
        off = self.base + (seq % self.rows) * self.row_bytes
        tail = off + N_COLS * 8
        _F64.pack_into(self.buf, tail, -1.0)  # being written
        _ROW_DATA.pack_into(self.buf, off, *s)
        _F64.pack_into(self.buf, tail, float(seq))
        self.seq = seq + 1
        self.header[H_SAMPLES] = seq + 1

    def write(self, samples: list[Any]) -> None:
        """Append ``samples`` (tuples in trace order); then publish the new count."""
        buf, rows, base, rb = self.buf, self.rows, self.base, self.row_bytes
        pack_data = _ROW_DATA.pack_into
        pack_seq = _F64.pack_into
        seq = self.seq
        for s in samples:
            off = base + (seq % rows) * rb
            pack_seq(buf, off + N_COLS * 8, -1.0)  # being written
            pack_data(buf, off, *s)
            pack_seq(buf, off + N_COLS * 8, float(seq))
            seq += 1
        self.seq = seq
        self.header[H_SAMPLES] = seq


class EventWriter:
    """Writes events (JSON) into the event ring, stamped with the samples written before them."""

    def __init__(self, mem: LoopShm, samples: SampleWriter) -> None:
        self.mem = mem
        self.buf = mem.buf
        self.samples = samples
        self.slots = mem.layout.event_slots
        self.slot_bytes = mem.layout.event_bytes
        self.meta_base = mem.ev_meta_offset
        self.data_base = mem.ev_data_offset
        self.index = int(mem.header[H_EVENTS])
        self.header = mem.header

    def write(self, event: Mapping[str, Any]) -> None:
        """Append one event (JSON-able: the hub has already made it so)."""
        data = dumps(event)
        if len(data) > self.slot_bytes:
            # Too large for a slot: its identity only (the loop process's recorder has it all).
            self.header[H_EVENTS_OVERSIZE] += 1
            stub: dict[str, Any] = {"truncated": True, "bytes": len(data)}
            for key in ("kind", "k", "t", "wall_time", "action", "run_id"):
                v = event.get(key)
                if v is None or isinstance(v, int | float) or (isinstance(v, str) and len(v) < 64):
                    stub[key] = v
            data = dumps(stub)
        i = self.index
        slot = i % self.slots
        meta = self.meta_base + slot * 24
        _I64.pack_into(self.buf, meta, -1)  # being written
        d0 = self.data_base + slot * self.slot_bytes
        self.buf[d0 : d0 + len(data)] = data
        _EV_META.pack_into(self.buf, meta + 8, self.samples.seq, len(data))
        _I64.pack_into(self.buf, meta, i)
        self.index = i + 1
        self.header[H_EVENTS] = i + 1


class ShmTimingStats:
    """:class:`server.port.timing.TimingStats` kept in the shared block.

    The loop process records (:meth:`record`, on the timing thread); the web process reads the
    same block (:meth:`snapshot`, :meth:`histogram` and the counters), so a status request costs
    the loop nothing. The figures are those :class:`~server.port.timing.TimingStats` gives for the
    same ticks (tests/test_loop_process_units.py checks it).

    Parameters
    ----------
    mem : LoopShm
        The block.
    period_s : float
        Tick period (s).
    """

    def __init__(self, mem: LoopShm, period_s: float) -> None:
        self.mem = mem
        self.period_s = float(period_s)
        self.window = mem.layout.window
        self._h = mem.header
        self._w = mem.timing
        self._bounds_ns = [round(b * 1e9) for b in LATENESS_BUCKETS_S]
        self._i = int(self._h[H_T_I])

    # counters (read by /metrics through the same names TimingStats has)
    @property
    def ticks(self) -> int:
        """Ticks recorded."""
        return int(self._h[H_T_TICKS])

    @property
    def overruns(self) -> int:
        """Wake-ups that found whole deadlines passed."""
        return int(self._h[H_T_OVERRUNS])

    @property
    def ticks_skipped(self) -> int:
        """Deadlines skipped after overruns."""
        return int(self._h[H_T_SKIPPED])

    @property
    def lateness_max_total_ns(self) -> int:
        """Largest lateness since start (ns)."""
        return int(self._h[H_T_LATE_MAX])

    @property
    def lateness_sum_ns(self) -> int:
        """Sum of lateness (ns)."""
        return int(self._h[H_T_LATE_SUM])

    @property
    def compute_sum_ns(self) -> int:
        """Sum of compute time (ns)."""
        return int(self._h[H_T_COMP_SUM])

    def record(self, now_ns: int, lateness_ns: int, compute_ns: int, skipped: int) -> None:
        """Record one tick (the loop's timing thread; ns)."""
        h = self._h
        i = self._i
        row = self._w[i]
        row[0] = lateness_ns
        row[1] = compute_ns
        row[2] = now_ns
        i = i + 1 if i + 1 < self.window else 0
        self._i = i
        h[H_T_I] = i
        h[H_T_TICKS] += 1
        if skipped:
            h[H_T_OVERRUNS] += 1
            h[H_T_SKIPPED] += skipped
        if lateness_ns > h[H_T_LATE_MAX]:
            h[H_T_LATE_MAX] = lateness_ns
        h[H_T_HIST + bisect.bisect_left(self._bounds_ns, lateness_ns)] += 1
        h[H_T_LATE_SUM] += lateness_ns
        h[H_T_COMP_SUM] += compute_ns

    def snapshot(self) -> TimingSnapshot:
        """Percentiles over the window (copied first: the loop keeps writing)."""
        h = self._h
        i = int(h[H_T_I])
        ticks = int(h[H_T_TICKS])
        w = np.array(self._w)  # a copy
        n = min(ticks, self.window)
        z = 0.0
        if n == 0:
            return TimingSnapshot(
                self.period_s * 1e3, 0, 0, z, z, z, z, z, z, z, self.overruns, self.ticks_skipped, z
            )
        if n < self.window:
            w = w[:n]
            first, last = int(w[0, 2]), int(w[n - 1, 2])
        else:
            first, last = int(w[i, 2]), int(w[i - 1, 2])
        return window_snapshot(
            w[:, 0].astype(np.float64),
            w[:, 1].astype(np.float64),
            first,
            last,
            period_s=self.period_s,
            ticks=ticks,
            lateness_max_total_ns=self.lateness_max_total_ns,
            overruns=self.overruns,
            ticks_skipped=self.ticks_skipped,
        )

    def histogram(self) -> list[tuple[float, int]]:
        """Cumulative ``(upper bound s, count)`` pairs, +Inf last (Prometheus ``le`` buckets)."""
        counts = [int(c) for c in self._h[H_T_HIST : H_T_HIST + len(LATENESS_BUCKETS_S) + 1]]
        out: list[tuple[float, int]] = []
        acc = 0
        for b, c in zip((*LATENESS_BUCKETS_S, float("inf")), counts, strict=True):
            acc += c
            out.append((b, acc))
        return out


# -- the web side ------------------------------------------------------------------------------
class SampleReader:
    """Reads new rows of the sample ring, oldest first; counts rows lost to overwriting."""

    def __init__(self, mem: LoopShm) -> None:
        self.mem = mem
        self.rows = mem.layout.ring_rows
        self.next = 0  # the next sequence number to read
        self.lost = 0

    def available(self) -> int:
        """Rows written so far (the writer's counter)."""
        return int(self.mem.header[H_SAMPLES])

    def read(self, upto: int | None = None) -> tuple[int, list[list[float]]]:
        """Rows ``next .. upto - 1`` (default: all written): ``(seq of the first, rows)``.

        Each row is the trace columns as floats. Rows overwritten before they could be read are
        skipped (the first seq says where the rows start) and counted in :attr:`lost`.
        """
        hdr = self.mem.header
        end = int(hdr[H_SAMPLES]) if upto is None else int(upto)
        start = self.next
        if end <= start:
            return start, []
        cap = self.rows
        if end - start > cap:
            self.lost += end - cap - start
            start = end - cap
        i0, i1 = start % cap, end % cap
        ring = self.mem.samples
        if i0 < i1:
            block = ring[i0:i1].copy()
        else:
            block = np.concatenate((ring[i0:], ring[:i1]))
        # What the writer may have overwritten while we copied: rows older than counter - cap
        # + 1 (the slot of row `counter` is being written now). Overwriting goes oldest first,
        # so bad rows are a prefix; a row not visible yet (a weakly ordered CPU) ends the read.
        after = int(hdr[H_SAMPLES])
        expect = np.arange(start, end, dtype=np.float64)
        valid = (block[:, -1] == expect) & (expect >= after - cap + 1)
        if not valid.all():
            first = int(np.argmax(valid)) if valid.any() else len(valid)
            self.lost += first
            start += first
            rest = valid[first:]
            stop = first + (int(np.argmin(rest)) if not rest.all() else len(rest))
            block = block[first:stop]
            if stop < len(valid):
                end = start + (stop - first)  # read the rest next time
        self.next = end
        out: list[list[float]] = block[:, :N_COLS].tolist()
        return start, out


class EventReader:
    """Reads new events of the event ring with their stamps."""

    def __init__(self, mem: LoopShm) -> None:
        self.mem = mem
        self.slots = mem.layout.event_slots
        self.slot_bytes = mem.layout.event_bytes
        self.next = 0
        self.lost = 0

    def read(self, max_stamp: int) -> list[tuple[int, dict[str, Any]]]:
        """Events not read yet whose stamp is at most ``max_stamp``, as ``(stamp, event)``.

        An event stamped later is left for the next call (its samples are not read yet).
        """
        mem = self.mem
        hdr = mem.header
        end = int(hdr[H_EVENTS])
        out: list[tuple[int, dict[str, Any]]] = []
        if end - self.next > self.slots:
            self.lost += end - self.slots - self.next
            self.next = end - self.slots
        buf = mem.buf
        meta = mem.ev_meta
        while self.next < end:
            i = self.next
            slot = i % self.slots
            idx = int(meta[slot, 0])
            if idx < i:
                break  # not visible yet (being written)
            if idx > i:  # overwritten by a newer event before we read it
                self.lost += 1
                self.next += 1
                continue
            stamp, length = int(meta[slot, 1]), int(meta[slot, 2])
            if stamp > max_stamp:
                break
            d0 = mem.ev_data_offset + slot * self.slot_bytes
            data = bytes(buf[d0 : d0 + max(0, min(length, self.slot_bytes))])
            if int(meta[slot, 0]) != i:  # overwritten while we copied
                self.lost += 1
                self.next += 1
                continue
            try:
                ev = orjson.loads(data)
            except orjson.JSONDecodeError:  # pragma: no cover - defensive
                self.lost += 1
                self.next += 1
                continue
            out.append((stamp, ev))
            self.next += 1
        return out
