"""Units of the live server with fake clocks and sockets: scheduler, timing stats, hub queues."""

from __future__ import annotations

import asyncio
import json
import random

import numpy as np
import pytest

from pam_control.controllers import SlidingModeController
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from server.loop.core import LoopService
from server.loop.hub import ClientQueue, Hub, samples_columns
from server.port.timing import DeadlineScheduler, TimingStats

P = 5_000_000  # 5 ms in ns


class FakeClock:
    """A monotonic clock in ns; ``sleep`` advances it (plus an optional oversleep)."""

    def __init__(self, t0: int = 1_000_000_000) -> None:
        self.t = t0
        self.oversleep_ns = 0

    def __call__(self) -> int:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += round(s * 1e9) + self.oversleep_ns


def test_deadlines_are_absolute_no_drift_under_jitter() -> None:
    clk = FakeClock()
    sched = DeadlineScheduler(P, clock=clk, sleep=clk.sleep)
    t0 = clk.t
    rng = random.Random(1)
    for n in range(1, 20_001):
        clk.oversleep_ns = rng.randrange(0, 400_000)  # wakes up to 0.4 ms late
        w = sched.wait()
        assert w.deadline_ns == t0 + n * P  # the n-th deadline, whatever the lateness so far
        assert w.skipped == 0 and 0 <= w.lateness_ns < 400_000
        clk.t += rng.randrange(0, 200_000)  # the tick's compute time
    # 20,000 ticks end within one period's jitter of 100 s: no accumulated drift
    assert clk.t - t0 == pytest.approx(20_000 * P, abs=600_000)


def test_overrun_skips_missed_deadlines_never_bursts() -> None:
    clk = FakeClock()
    sched = DeadlineScheduler(P, clock=clk, sleep=clk.sleep)
    t0 = clk.t
    wakes = [sched.wait() for _ in range(3)]
    assert [w.deadline_ns - t0 for w in wakes] == [P, 2 * P, 3 * P]
    clk.t += 12_300_000  # one tick takes 12.3 ms: deadlines 4 P and 5 P pass
    w = sched.wait()
    # 4 P is skipped; this tick serves 5 P, the latest due
    assert w.skipped == 1 and w.deadline_ns == t0 + 5 * P
    assert w.lateness_ns == 3 * P + 12_300_000 - 4 * P  # late against the first deadline due
    following = [sched.wait() for _ in range(5)]
    # back on the same grid, one tick per period: no burst to catch up
    assert [x.deadline_ns - t0 for x in following] == [n * P for n in range(6, 11)]
    assert all(x.skipped == 0 for x in following)
    assert following[0].now_ns == t0 + 6 * P


def test_ticks_plus_skipped_equal_elapsed_deadlines() -> None:
    clk = FakeClock()
    sched = DeadlineScheduler(P, clock=clk, sleep=clk.sleep)
    t0 = clk.t
    rng = random.Random(2)
    ran = skipped = 0
    for _ in range(5000):
        w = sched.wait()
        ran += 1
        skipped += w.skipped
        clk.t += rng.choice([100_000] * 50 + [7_000_000, 16_000_000])  # rare long ticks
    assert skipped > 0
    assert ran + skipped == (w.deadline_ns - t0) // P


def test_timing_stats_match_numpy_and_histogram_is_cumulative() -> None:
    rng = np.random.default_rng(3)
    late = rng.integers(0, 3_000_000, size=1500)
    comp = rng.integers(10_000, 90_000, size=1500)
    st = TimingStats(0.005, window=1000)
    for i, (la, co) in enumerate(zip(late, comp, strict=True)):
        st.record(i * P, int(la), int(co), 1 if i == 700 else 0)
    snap = st.snapshot()
    win = late[-1000:] / 1e6
    assert snap.lateness_p50_ms == pytest.approx(np.percentile(win, 50))
    assert snap.lateness_p99_ms == pytest.approx(np.percentile(win, 99))
    assert snap.lateness_max_ms == pytest.approx(win.max())
    assert snap.lateness_max_total_ms == pytest.approx(late.max() / 1e6)
    assert snap.compute_p99_ms == pytest.approx(np.percentile(comp[-1000:] / 1e6, 99))
    assert snap.rate_hz == pytest.approx(200.0)
    assert (snap.ticks, snap.overruns, snap.ticks_skipped) == (1500, 1, 1)
    hist = st.histogram()
    assert hist[-1][1] == 1500
    for le, count in hist:
        assert count == int(np.sum(late <= le * 1e9 + 0.5))


# -- the hub's queues ------------------------------------------------------------------------------


def frame(k0: int, n: int) -> tuple[int, int, int, str]:
    return (n, k0, k0 + n - 1, json.dumps({"type": "samples", "k": list(range(k0, k0 + n))}))


def test_slow_client_loses_oldest_frames_and_is_told() -> None:
    q = ClientQueue(max_samples=20)
    for i in range(10):  # 10 frames of 5 ticks: 50 ticks, 20 fit
        q.push_frame(*frame(5 * i, 5))
        if i == 3:
            q.push_other('{"type":"event","k":17}')
    msgs = []
    while (m := q.pop()) is not None:
        msgs.append(json.loads(m))
    assert msgs[0] == {"type": "gap", "from_k": 0, "to_k": 29, "dropped": 30}
    assert msgs[1] == {"type": "event", "k": 17}  # events are kept
    ks = [k for m in msgs[2:] for k in m["k"]]
    assert ks == list(range(30, 50))  # the newest ticks, in order, none missing after the gap
    assert q.n_samples == 0 and q.dropped_samples == 30 and q.gaps == 1


def test_samples_columns_turn_nan_and_inf_into_null() -> None:
    plant = ArxPlant()
    from pam_control.loop import hold_tick

    s = hold_tick(0, plant, Reference("constant", amplitude_deg=1.0))
    cols = samples_columns([s, s._replace(k=1, theta=float("inf"))])
    assert cols["k"] == [0, 1] and cols["s"] == [None, None] and cols["theta"] == [0.0, None]
    json.dumps(cols, allow_nan=False)


class StalledSocket:
    """A client whose socket never drains after the first message."""

    def __init__(self) -> None:
        self.sent: list[str] = []
        self.block = asyncio.Event()

    async def send_text(self, data: str) -> None:
        self.sent.append(data)
        if len(self.sent) > 1:
            await self.block.wait()


class FastSocket:
    def __init__(self) -> None:
        self.sent: list[str] = []

    async def send_text(self, data: str) -> None:
        self.sent.append(data)


def test_a_stalled_client_does_not_hold_back_the_others() -> None:
    async def main() -> tuple[list[int], ClientQueue, list[str]]:
        plant = ArxPlant()
        svc = LoopService(
            plant, SlidingModeController(), Reference("pure_sine", 10.0), timing="manual"
        )
        hub = Hub(svc, frame_hz=40.0, queue_s=0.1)  # 20 ticks of backlog
        fast_ws, slow_ws = FastSocket(), StalledSocket()
        qf, qs = hub.connect({"k": 0}), hub.connect({"k": 0})
        tasks = [
            asyncio.create_task(hub.sender(fast_ws, qf)),
            asyncio.create_task(hub.sender(slow_ws, qs)),
        ]
        for _ in range(40):
            svc.step(5)
            hub.pump()
            await asyncio.sleep(0)
            await asyncio.sleep(0)
        for t in tasks:
            t.cancel()
        ks = [k for m in map(json.loads, fast_ws.sent) if m["type"] == "samples" for k in m["k"]]
        return ks, qs, slow_ws.sent

    ks, qs, slow_sent = asyncio.run(main())
    assert ks == list(range(200))  # the fast client got every tick
    assert qs.n_samples <= 20 and qs.dropped_samples >= 150  # the stalled one is bounded
    assert len(slow_sent) == 2
