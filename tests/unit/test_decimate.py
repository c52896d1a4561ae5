"""Min/max decimation (pam_control.decimate) against a plain loop over the buckets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pam_control.decimate import MinMaxBuckets, bucket_of, minmax_buckets


def _by_hand(k: list[int], v: list[float], k_from: int, k_to: int, n: int) -> list[tuple]:
    """(first k, min, max) of each non-empty bucket, bucket b = [k_from + ceil(b*span/n), ...)."""
    span = k_to - k_from
    edges = [k_from + math.ceil(b * span / n) for b in range(n)] + [k_to]
    out = []
    for b in range(n):
        inside = [(kk, x) for kk, x in zip(k, v, strict=True) if edges[b] <= kk < edges[b + 1]]
        if not inside:
            continue
        finite = [x for _, x in inside if not math.isnan(x)]
        lo = min(finite) if finite else math.nan
        hi = max(finite) if finite else math.nan
        out.append((inside[0][0], lo, hi))
    return out


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


@pytest.mark.parametrize(("n_ticks", "buckets"), [(1000, 7), (720, 720), (5, 10), (12_345, 999)])
def test_buckets_hold_each_buckets_min_and_max(n_ticks: int, buckets: int) -> None:
    rng = np.random.default_rng(n_ticks)
    k0 = 5000
    k = np.arange(k0, k0 + n_ticks)
    v = rng.normal(size=n_ticks)
    v[rng.integers(0, n_ticks, size=n_ticks // 20)] = np.nan
    v[n_ticks // 3] = 40.0  # a one-tick spike survives (every n-th tick would lose it)
    first, lo, hi = minmax_buckets(k, v, k0, k0 + n_ticks, buckets)
    want = _by_hand(k.tolist(), v.tolist(), k0, k0 + n_ticks, min(buckets, n_ticks))
    assert len(first) == len(want)
    for (wk, wlo, whi), gk, glo, ghi in zip(want, first, lo, hi, strict=True):
        assert gk == wk and _same(glo, wlo) and _same(ghi, whi)
    assert np.nanmax(hi) == 40.0


def test_chunks_give_what_one_pass_gives_and_gaps_leave_buckets_out() -> None:
    rng = np.random.default_rng(3)
    k = np.r_[np.arange(0, 400), np.arange(700, 1000)]  # ticks 400..699 missing
    v = rng.normal(size=(len(k), 3))
    acc = MinMaxBuckets(0, 1000, 10, 3)
    for a in range(0, len(k), 37):  # chunks that cut buckets anywhere
        acc.add(k[a : a + 37], v[a : a + 37])
    first, lo, hi = acc.result()
    one = minmax_buckets(k, v, 0, 1000, 10)
    assert first.tolist() == one[0].tolist() == [0, 100, 200, 300, 700, 800, 900]
    assert np.array_equal(lo, one[1]) and np.array_equal(hi, one[2])
    for j in range(3):
        want = _by_hand(k.tolist(), v[:, j].tolist(), 0, 1000, 10)
        assert [w[1] for w in want] == lo[:, j].tolist()
        assert [w[2] for w in want] == hi[:, j].tolist()


def test_bucket_of_spreads_ticks_evenly_and_bad_bounds_raise() -> None:
    b = bucket_of(np.arange(100, 110), 100, 110, 3)
    assert np.bincount(b).tolist() == [4, 3, 3]
    assert minmax_buckets(np.arange(5), np.arange(5.0), 10, 20, 4)[0].size == 0  # outside
    with pytest.raises(ValueError, match="k_to"):
        MinMaxBuckets(10, 10, 3, 1)
    with pytest.raises(ValueError, match="buckets"):
        MinMaxBuckets(0, 10, 0, 1)
