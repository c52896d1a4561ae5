"""Keeping time for the live loop: absolute deadlines, skipped overruns, and timing statistics.

:class:`DeadlineScheduler` says when each tick is due (``t0 + n * period``, so errors never
accumulate) and what to do when the loop is late: if one or more whole deadlines have passed, they
are *skipped* (counted, never run in a burst) and the tick runs for the latest due deadline. The
clock and the sleep are injected, so a test drives it with a fake clock.

:class:`TimingStats` records, per tick, the lateness (wake-up time minus the deadline) and the
compute time, in a window of the last ``window`` ticks (percentiles for ``/api/status``) and in a
cumulative histogram (Prometheus at ``/metrics``). ``record`` runs on the timing thread and costs
well under a microsecond; snapshots are taken from the event loop thread and copy the window.
"""

from __future__ import annotations

import bisect
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "LATENESS_BUCKETS_S",
    "DeadlineScheduler",
    "SnapshotCache",
    "TimingSnapshot",
    "TimingStats",
    "Wake",
    "window_snapshot",
]

#: Upper bounds (s) of the lateness histogram's buckets (+Inf is implied).
LATENESS_BUCKETS_S: tuple[float, ...] = (
    0.00005,
    0.0001,
    0.00025,
    0.0005,
    0.001,
    0.002,
    0.005,
    0.01,
    0.05,
)


@dataclass(frozen=True)
class Wake:
    """One wake-up of the scheduler.

    Attributes
    ----------
    now_ns : int
        Clock reading at wake-up (ns).
    deadline_ns : int
        The deadline this tick serves (ns); the latest one due.
    lateness_ns : int
        ``now_ns`` minus the first deadline that was due, i.e. how late the wake-up was (ns).
    skipped : int
        Whole deadlines passed before this one, skipped and not run (0 normally).
    """

    now_ns: int
    deadline_ns: int
    lateness_ns: int
    skipped: int


class DeadlineScheduler:
    """Absolute deadlines ``t0 + n * period_ns``; late deadlines are skipped, never burst.

    Parameters
    ----------
    period_ns : int
        Tick period (ns), > 0.
    clock : callable
        Monotonic clock in ns (``time.monotonic_ns``).
    sleep : callable
        ``sleep(seconds)``; ``time.sleep`` uses ``clock_nanosleep`` on Linux.
    """

    def __init__(
        self,
        period_ns: int,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], object] = time.sleep,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0 (got {period_ns})")
        self.period_ns = int(period_ns)
        self.clock = clock
        self.sleep = sleep
        self.next_ns = clock() + self.period_ns

    def start(self, t0_ns: int | None = None) -> None:
        """Restart the schedule: the first deadline is one period after ``t0_ns`` (default now)."""
        self.next_ns = (self.clock() if t0_ns is None else t0_ns) + self.period_ns

    def delay_s(self) -> float:
        """Seconds until the next deadline (<= 0 when it is due)."""
        return (self.next_ns - self.clock()) / 1e9

    def wake(self) -> Wake:
        """Account for a wake-up now: the deadline served, lateness and skipped deadlines."""
        now = self.clock()
        due = self.next_ns
        late = now - due
        skipped = 0
        if late >= self.period_ns:
            skipped = late // self.period_ns
            due += skipped * self.period_ns
        self.next_ns = due + self.period_ns
        return Wake(now, due, late, skipped)

    def wait(self) -> Wake:
        """Sleep until the next deadline (if it is in the future), then :meth:`wake`."""
        d = self.next_ns - self.clock()
        if d > 0:
            self.sleep(d / 1e9)
        return self.wake()


@dataclass(frozen=True)
class TimingSnapshot:
    """Timing figures over the window (ms) and cumulative counters."""

    period_ms: float
    ticks: int
    window_ticks: int
    lateness_p50_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    lateness_max_total_ms: float
    compute_p50_ms: float
    compute_p99_ms: float
    compute_max_ms: float
    overruns: int
    ticks_skipped: int
    rate_hz: float

    def to_dict(self) -> dict[str, float | int]:
        """Plain dict for JSON."""
        return dict(self.__dict__)


class TimingStats:
    """Per-tick lateness and compute time: a window for percentiles, a histogram since start.

    Parameters
    ----------
    period_s : float
        Tick period (s).
    window : int
        Ticks in the percentile window (>= 1).
    """

    def __init__(self, period_s: float, window: int) -> None:
        self.period_s = period_s
        self.window = max(1, int(window))
        self._late = [0] * self.window
        self._comp = [0] * self.window
        self._wall = [0] * self.window
        self._i = 0
        self.ticks = 0
        self.overruns = 0
        self.ticks_skipped = 0
        self.lateness_max_total_ns = 0
        self._bounds_ns = [round(b * 1e9) for b in LATENESS_BUCKETS_S]
        self.hist = [0] * (len(self._bounds_ns) + 1)
        self.lateness_sum_ns = 0
        self.compute_sum_ns = 0

    def record(self, now_ns: int, lateness_ns: int, compute_ns: int, skipped: int) -> None:
        """Record one tick (called on the timing thread; all ints, no allocation beyond them)."""
        i = self._i
        self._late[i] = lateness_ns
        self._comp[i] = compute_ns
        self._wall[i] = now_ns
        self._i = i + 1 if i + 1 < self.window else 0
        self.ticks += 1
        if skipped:
            self.overruns += 1
            self.ticks_skipped += skipped
        if lateness_ns > self.lateness_max_total_ns:
            self.lateness_max_total_ns = lateness_ns
        self.hist[bisect.bisect_left(self._bounds_ns, lateness_ns)] += 1
        self.lateness_sum_ns += lateness_ns
        self.compute_sum_ns += compute_ns

    def snapshot(self) -> TimingSnapshot:
        """Percentiles over the window (copied first; the timing thread keeps writing)."""
        n = min(self.ticks, self.window)
        i = self._i
        late = self._late[:]
        comp = self._comp[:]
        wall = self._wall[:]
        ticks = self.ticks
        if n == 0:
            z = 0.0
            return TimingSnapshot(
                self.period_s * 1e3, 0, 0, z, z, z, z, z, z, z, self.overruns, self.ticks_skipped, z
            )
        if n < self.window:
            late, comp, wall = late[:n], comp[:n], wall[:n]
            first, last = wall[0], wall[n - 1]
        else:
            first, last = wall[i], wall[i - 1]
        return window_snapshot(
            np.asarray(late, dtype=np.float64),
            np.asarray(comp, dtype=np.float64),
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
        out: list[tuple[float, int]] = []
        acc = 0
        for b, c in zip((*LATENESS_BUCKETS_S, float("inf")), self.hist, strict=True):
            acc += c
            out.append((b, acc))
        return out


def window_snapshot(
    late_ns: np.ndarray,
    comp_ns: np.ndarray,
    first_wall_ns: int,
    last_wall_ns: int,
    *,
    period_s: float,
    ticks: int,
    lateness_max_total_ns: int,
    overruns: int,
    ticks_skipped: int,
) -> TimingSnapshot:
    """The figures of a non-empty window of ticks: lateness and compute times (ns, float64) and
    the wall clock (ns) of its first and last tick (the in-process and the shared-memory stats)."""
    n = len(late_ns)
    la = late_ns / 1e6
    ca = comp_ns / 1e6
    lp = np.percentile(la, [50.0, 99.0])
    cp = np.percentile(ca, [50.0, 99.0])
    span_s = (last_wall_ns - first_wall_ns) / 1e9
    return TimingSnapshot(
        period_ms=period_s * 1e3,
        ticks=ticks,
        window_ticks=n,
        lateness_p50_ms=float(lp[0]),
        lateness_p99_ms=float(lp[1]),
        lateness_max_ms=float(la.max()),
        lateness_max_total_ms=lateness_max_total_ns / 1e6,
        compute_p50_ms=float(cp[0]),
        compute_p99_ms=float(cp[1]),
        compute_max_ms=float(ca.max()),
        overruns=overruns,
        ticks_skipped=ticks_skipped,
        rate_hz=(n - 1) / span_s if span_s > 0 else 0.0,
    )


class SnapshotCache:
    """``timing_snapshot`` of a loop port: its ``stats`` snapshot, cached for ``max_age_s``.

    Percentiles sort the whole window, so a request flood must not recompute them per request;
    with manual timing every call is fresh (a test steps, then reads). Mixed into both ports
    (the loop in this process and the loop process's proxy), so it is written once.
    """

    stats: TimingStats
    timing: str
    _snap: TimingSnapshot | None = None
    _snap_at: float = 0.0

    def timing_snapshot(self, max_age_s: float = 0.2) -> TimingSnapshot:
        """Timing figures, cached for ``max_age_s`` (s)."""
        now = time.monotonic()
        if self._snap is None or now - self._snap_at > max_age_s or self.timing == "manual":
            self._snap = self.stats.snapshot()
            self._snap_at = now
        return self._snap
