"""Min/max decimation: a long trace cut into equal buckets of ticks, each kept as its min and max.

An hour at 200 Hz is 720,000 ticks per signal; a chart is about a thousand pixels wide. Drawing
every tick costs the browser far more than the eye gains, and keeping every n-th tick loses the
peaks (a spike between two kept ticks vanishes). Keeping each bucket's minimum and maximum draws
the same envelope the full trace would at that width, peaks included.

:class:`MinMaxBuckets` takes the trace chunk by chunk (a run's stored sample chunks, in k order),
so a long run is never held in memory at once; :func:`minmax_buckets` is the one-shot form.
Pure numpy: no I/O, no clock.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MinMaxBuckets", "bucket_of", "minmax_buckets"]


def bucket_of(k: np.ndarray, k_from: int, k_to: int, buckets: int) -> np.ndarray:
    """The bucket index of each tick ``k`` (``k_from <= k < k_to``), ``buckets`` equal buckets.

    Bucket ``b`` holds the ticks ``k_from + ceil(b * span / buckets) .. `` up to the next one's
    first tick, ``span = k_to - k_from``: integer arithmetic, so every tick lands in one bucket
    and the buckets differ in length by at most one tick.
    """
    span = int(k_to) - int(k_from)
    return ((np.asarray(k, dtype=np.int64) - int(k_from)) * int(buckets)) // span


class MinMaxBuckets:
    """Accumulate the min and max of each bucket of ticks, per signal, ignoring NaN.

    Parameters
    ----------
    k_from, k_to : int
        The ticks covered, ``k_from <= k < k_to`` (``k_to > k_from``).
    buckets : int
        How many equal buckets (>= 1); more than ``k_to - k_from`` is cut to that.
    n_signals : int
        Signals per tick (the columns of the values passed to :meth:`add`).
    """

    def __init__(self, k_from: int, k_to: int, buckets: int, n_signals: int) -> None:
        if not k_to > k_from:
            raise ValueError(f"k_to ({k_to}) must exceed k_from ({k_from})")
        if buckets < 1:
            raise ValueError(f"buckets must be >= 1 (got {buckets})")
        self.k_from = int(k_from)
        self.k_to = int(k_to)
        self.buckets = min(int(buckets), self.k_to - self.k_from)
        self.lo = np.full((self.buckets, n_signals), np.nan)
        self.hi = np.full((self.buckets, n_signals), np.nan)
        #: The first tick seen in each bucket (-1: none yet).
        self.first_k = np.full(self.buckets, -1, dtype=np.int64)

    def add(self, k: np.ndarray, values: np.ndarray) -> None:
        """Take ticks ``k`` (increasing) with ``values`` (``len(k)`` x ``n_signals``, any unit).

        Ticks outside ``[k_from, k_to)`` are skipped; NaN values do not count (a bucket where a
        signal is all NaN keeps NaN for it).
        """
        k = np.asarray(k, dtype=np.int64)
        v = np.asarray(values, dtype=np.float64)
        keep = (k >= self.k_from) & (k < self.k_to)
        if not keep.any():
            return
        k, v = k[keep], v[keep]
        b = bucket_of(k, self.k_from, self.k_to, self.buckets)
        # k increases, so b does: each bucket is one contiguous stretch of this chunk.
        starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
        ub = b[starts]
        with np.errstate(invalid="ignore"):
            lo = np.fmin.reduceat(v, starts, axis=0)
            hi = np.fmax.reduceat(v, starts, axis=0)
        self.lo[ub] = np.fmin(self.lo[ub], lo)
        self.hi[ub] = np.fmax(self.hi[ub], hi)
        fresh = self.first_k[ub] < 0
        self.first_k[ub[fresh]] = k[starts][fresh]

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(k, lo, hi)`` of the buckets that saw a tick: the bucket's first tick, its min, max.

        ``lo`` and ``hi`` are ``m`` x ``n_signals`` (NaN where a signal had no finite value).
        """
        seen = self.first_k >= 0
        return self.first_k[seen], self.lo[seen], self.hi[seen]


def minmax_buckets(
    k: np.ndarray, values: np.ndarray, k_from: int, k_to: int, buckets: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Min and max of each of ``buckets`` equal buckets of ticks, all at once.

    Parameters
    ----------
    k : ndarray of int
        Increasing ticks.
    values : ndarray
        ``len(k)`` values, or ``len(k)`` x n signals (any unit; NaN ignored).
    k_from, k_to : int
        The ticks covered, ``k_from <= k < k_to``.
    buckets : int
        How many equal buckets.

    Returns
    -------
    tuple of ndarray
        ``(first_k, lo, hi)`` of the non-empty buckets (see :meth:`MinMaxBuckets.result`).
    """
    v = np.asarray(values, dtype=np.float64)
    two_d = v.reshape(len(v), -1)
    acc = MinMaxBuckets(k_from, k_to, buckets, two_d.shape[1])
    acc.add(np.asarray(k), two_d)
    first, lo, hi = acc.result()
    if v.ndim == 1:
        return first, lo[:, 0], hi[:, 0]
    return first, lo, hi
