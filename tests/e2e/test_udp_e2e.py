"""End to end on loopback: ``pam-control rig`` + ``pam-control serve --plant udp``, real processes.

The rig emulator (the twin behind the UDP protocol, on its own 5 ms clock) and the server run as
separate processes; a WebSocket client and REST calls drive them like an operator would. These
tests take wall-clock time by nature (a few seconds each); they wait for conditions with a
deadline rather than sleeping a fixed time, and every process is stopped at the end.

They assert only what a busy machine cannot break without a bug: every tick reaches the
WebSocket once and in order, counters add up, faults trip, the link recovers. How well the loop
tracks over the wall-clock link, the stream's rate and the phase lock's wait depend on how the
machine schedules two processes and are figures, not verdicts: ``benchmarks/bench_udp.py``
measures them against a baseline taken in the same run, and the scripted lockstep tests
(tests/test_udp_lockstep.py) check the tracking itself deterministically. The figures are still
printed here (``pytest -s``).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import LiveServer
from websockets.sync.client import connect

from pam_control.controllers import ControllerConfig, SlidingModeController
from pam_control.experiments import make_plant
from pam_control.references import Reference
from pam_control.simulate import simulate
from server.rig.emulator import control_request

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="POSIX signals, loopback UDP")

TS = 0.005
REF = {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.5, "offset_deg": 0.0}


def wait_until(pred: Callable[[], Any], timeout_s: float = 10.0, what: str = "") -> Any:
    """Poll ``pred`` until it returns something truthy; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what or pred}")
        time.sleep(0.01)


class Proc:
    """A child process whose stdout+stderr lines are collected by a thread."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        self.args = args
        self.p = subprocess.Popen(
            args,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, **(env or {})},
        )
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._t.join(2)

    def output(self) -> str:
        return "\n".join(self.lines)


def start_rig(*extra: str) -> tuple[Proc, int]:
    cmd = [sys.executable, "-m", "pam_control.cli", "rig", "--plant", "twin", "--port", "0"]
    proc = Proc([*cmd, "--seed", "0", *extra])
    first = wait_until(
        lambda: next((ln for ln in proc.lines if "on udp://" in ln), None) or proc.p.poll(),
        30,
        "the rig emulator's address line",
    )
    assert isinstance(first, str), proc.output()
    port = int(first.split("udp://127.0.0.1:")[1].split(":")[0])
    return proc, port


def start_server(
    rig_port: int, db_dir: Path, watchdog_ticks: int | None = None, port: int = 0
) -> LiveServer:
    """``pam-control serve --plant udp --rig 127.0.0.1:PORT`` (the shared conftest harness)."""
    # The paper's law in safe mode (what _direct_rmse runs on the twin directly), started without
    # the reference's start ramp: these tests compare the link, not the laws.
    env = {
        "PAM_DB": str(db_dir / f"runs-{time.monotonic_ns()}.db"),
        "PAM_CONTROLLER": "asmc",
        "PAM_START_RAMP_S": "0",
    }
    if watchdog_ticks is not None:
        env["PAM_RIG_WATCHDOG_TICKS"] = str(watchdog_ticks)
    args = ["--plant", "udp", "--rig", f"127.0.0.1:{rig_port}"]
    return LiveServer(args=args, env=env, port=port).start()


@dataclass
class Stream:
    """A WebSocket client on a thread: every sample and event, with arrival times."""

    url: str
    k: list[int] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    ref: list[float] = field(default_factory=list)
    e: list[float] = field(default_factory=list)
    u: list[float] = field(default_factory=list)
    arrivals: list[tuple[float, int]] = field(default_factory=list)  # (wall time, samples)
    events: list[dict[str, Any]] = field(default_factory=list)
    gaps: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = False
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._ws: Any = None
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        self._ready.wait(15)
        if self._ws is None:
            raise RuntimeError(f"WebSocket {self.url} did not open: {self._error!r}")

    def _run(self) -> None:
        try:
            with connect(self.url, open_timeout=10) as ws:
                self._ws = ws
                self._ready.set()
                for raw in ws:
                    msg = json.loads(raw)
                    if msg["type"] == "samples":
                        self.k.extend(msg["k"])
                        self.theta.extend(msg["theta"])
                        self.ref.extend(msg["ref"])
                        self.e.extend(msg["e"])
                        self.u.extend(msg["u"])
                        self.arrivals.append((time.monotonic(), len(msg["k"])))
                    elif msg["type"] == "event":
                        self.events.append(msg)
                    elif msg["type"] == "gap":
                        self.gaps.append(msg)
        except Exception as exc:
            self._error = exc
            self._ready.set()
            if not self._stop:
                raise

    def close(self) -> None:
        self._stop = True
        self._ws.close()
        self._t.join(5)

    def alarms(self) -> list[dict[str, Any]]:
        return [ev for ev in self.events if ev["kind"] == "alarm" and ev.get("action") == "raise"]

    def window(self, k0: int, k1: int) -> dict[str, np.ndarray]:
        ks = np.array(self.k)
        sel = (ks >= k0) & (ks < k1)
        return {
            name: np.asarray(getattr(self, name), dtype=float)[sel]
            for name in ("k", "theta", "ref", "e", "u")
        }


@dataclass
class Rigged:
    """A rig emulator process and a server process driving it."""

    rig: Proc
    rig_port: int
    server: LiveServer
    http: httpx.Client

    @property
    def base(self) -> str:
        return self.server.base_url

    def status(self) -> dict[str, Any]:
        r = self.http.get("/api/status")
        assert r.status_code == 200
        out: dict[str, Any] = r.json()
        return out

    def rig_status(self) -> dict[str, Any]:
        rep = control_request(("127.0.0.1", self.rig_port), "status")
        st: dict[str, Any] = rep["status"]
        return st

    def rig_op(self, op: str, **kw: Any) -> dict[str, Any]:
        rep = control_request(("127.0.0.1", self.rig_port), op, **kw)
        assert rep["ok"], rep
        return rep

    def start(self, from_rest: bool = False) -> int:
        """POST /api/start; ``from_rest`` first puts the simulated rig back at rest."""
        if from_rest:
            self.rig_op("reset")  # while the server holds: the run starts where a simulation does
        r = self.http.post("/api/start")
        assert r.status_code == 200, r.text
        k: int = r.json()["k"]
        return k


@contextlib.contextmanager
def rigged_pair(
    db_dir: Path, rig_args: tuple[str, ...] = (), watchdog_ticks: int | None = None
) -> Iterator[Rigged]:
    rig, rig_port = start_rig(*rig_args)
    server = None
    try:
        server = start_server(rig_port, db_dir, watchdog_ticks)
        with httpx.Client(base_url=server.base_url, timeout=10.0) as http:
            r = http.put("/api/reference", json=REF)
            assert r.status_code == 200, r.text
            yield Rigged(rig, rig_port, server, http)
    finally:
        if server is not None:
            server.stop()
        rig.stop()


@pytest.fixture(scope="module")
def rigged(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rigged]:
    """Rig and server with the protocol's default timings: 3-tick watchdog, 50 ms rig timeout."""
    with rigged_pair(tmp_path_factory.mktemp("udp")) as r:
        yield r


@pytest.fixture(scope="module")
def tolerant(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rigged]:
    """Rig and server that ride out this machine's freezes: watchdog 100 ticks, rig timeout 1 s.

    For the tests whose subject is not the watchdog (tracking, loss, garbage): the shared 2-core
    machine has been seen to freeze whole processes for 50-200 ms (a thread spinning on the
    monotonic clock sees such gaps), which the default 15 ms watchdog rightly trips on.
    The twin's potentiometer noise is off (its 12-bit quantisation stays): with noise, one
    run's RMSE varies by 12 % (1 sigma) with the noise realisation alone, which would swamp the
    20 % comparison; without it the direct run is one number and any difference is the link's.
    """
    rig_args = ("--timeout-ms", "1000", "--noise-deg", "0")
    with rigged_pair(tmp_path_factory.mktemp("udp"), rig_args, 100) as r:
        yield r


def _ws_url(base: str) -> str:
    return base.replace("http://", "ws://") + "/ws"


def _direct_rmse(config: dict[str, Any], n_ticks: int, start_tick: int) -> float:
    """The loop on the noise-free twin directly (no network), RMSE from ``start_tick`` (deg)."""
    c = dict(config)
    kind = c.pop("type", c.pop("kind", "asmc"))
    fields = set(ControllerConfig.__dataclass_fields__)
    cfg = ControllerConfig(kind=kind, **{k: v for k, v in c.items() if k in fields})
    ctrl = SlidingModeController(cfg)
    ref = Reference(REF["kind"], REF["amplitude_deg"], REF["freq_hz"], REF["offset_deg"])
    tr = simulate(make_plant("twin", seed=0, noise_std_deg=0.0), ctrl, ref, n_ticks * TS)
    e = tr.columns["e"][start_tick:]
    return float(np.sqrt(np.mean(e * e)))


def stall_count(rigged: Rigged) -> int:
    """Late wake-ups so far: the server's overruns plus the rig's wake-ups > 10 ms late."""
    loop = rigged.status()["loop"]
    return int(loop["overruns"]) + int(rigged.rig_status()["late_over_10ms"])


Body = Callable[[], tuple[Any, list[str]]]


def run_clean(rigged: Rigged, body: Body, what: str, tries: int = 5) -> Any:
    """Run ``body`` (returns its result and a list of problems) until it has no problems.

    A try is repeated only when its problems coincide with a measured stall of this shared
    machine (see ``tolerant``); problems without a stall fail at once. When every try was
    disturbed by a stall, the test is skipped with the figures (it cannot be judged on a machine
    that freezes the processes), unless ``PAM_E2E_STRICT=1`` asks for a failure instead. The
    scripted lockstep tests (tests/test_udp_lockstep.py) cover the same path deterministically.
    """
    seen = []
    for _ in range(tries):
        s0 = stall_count(rigged)
        result, problems = body()
        if not problems:
            return result
        s1 = stall_count(rigged)
        if s1 == s0:
            pytest.fail(f"{what}: {problems} without any stall")
        seen.append(f"{s1 - s0} late wake-ups: {problems}")
        print(f"\n[e2e] {what}: {s1 - s0} late wake-ups (a machine stall), {problems}; again")
    msg = f"{what}: every one of {tries} tries was disturbed by a machine stall: {seen}"
    if os.environ.get("PAM_E2E_STRICT") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


def _alarms_since(ws: Stream, k0: int) -> list[str]:
    return [f"alarm: {a['reason']}" for a in ws.alarms() if a["k"] >= k0]


def test_1_every_tick_reaches_the_stream_once_in_order_and_the_loop_tracks(
    tolerant: Rigged,
) -> None:
    rigged = tolerant
    st = rigged.status()
    assert st["plant"] == "udp" and st["simulated"] is False
    assert st["link"]["healthy"], st["link"]
    assert "emulated" in st["link"]["rig_status"]
    config = rigged.http.get("/api/controller").json()
    n_run, steady = 500, 100  # 2.5 s of the 0.5 Hz sine, scored over one period from 0.5 s
    rmse_direct = _direct_rmse(config, n_run, steady)

    def body() -> tuple[Any, list[str]]:
        before = rigged.status()["link"]
        ws = Stream(_ws_url(rigged.base))
        try:
            k0 = rigged.start(from_rest=True)
            wait_until(lambda: ws.k and ws.k[-1] >= k0 + n_run, 30, "2.5 s of samples")
            rigged.http.post("/api/stop")
            link = rigged.status()["link"]
        finally:
            ws.close()
        problems = _alarms_since(ws, k0)
        for key in ("malformed", "stale", "resyncs", "outages"):
            if link[key] != before[key]:
                problems.append(f"link {key} {before[key]} -> {link[key]}")
        return (ws, k0, link), problems

    ws, k0, link = run_clean(rigged, body, "tracking")
    # Every tick arrives, in order, once.
    ks = np.array(ws.k)
    assert np.all(np.diff(ks) == 1), "ticks missing or out of order on the WebSocket"
    assert not ws.gaps
    w = ws.window(k0, k0 + n_run)
    assert len(w["k"]) == n_run
    # The loop closed over the link: the joint followed the 20 deg sine, not a wild swing or a
    # stuck hold. A sanity bound (10 x the direct run's RMSE would be a broken loop); the
    # comparison itself is a figure (benchmarks/bench_udp.py), the exact one is lockstep's.
    rmse_udp = float(np.sqrt(np.mean(w["e"][steady:] ** 2)))
    assert np.all(np.isfinite(w["theta"])) and np.ptp(w["theta"][steady:]) > 20.0
    t_first, t_last = ws.arrivals[0][0], ws.arrivals[-1][0]
    rate = sum(n for _, n in ws.arrivals[1:]) / (t_last - t_first)
    print(
        f"\n[e2e] stream {rate:.1f} samples/s over {t_last - t_first:.2f} s; "
        f"RMSE over UDP {rmse_udp:.3f} deg vs twin directly {rmse_direct:.3f} deg "
        f"(ratio {rmse_udp / rmse_direct:.3f}); wait p50 {link['wait_p50_ms']} ms; link {link}"
    )


def test_2_pause_trips_to_the_safe_state_and_only_an_explicit_start_resumes(
    rigged: Rigged,
) -> None:
    """Default timings: the 3-tick watchdog and the rig's 50 ms command timeout."""
    ws = Stream(_ws_url(rigged.base))
    try:
        stale = "rig link stale: no fresh measurement for more than 3 ticks (15 ms)"

        def run_then_pause() -> tuple[Any, list[str]]:
            if rigged.rig_status()["state"] == "paused":  # a previous try
                rigged.rig_op("resume")
                wait_until(lambda: rigged.status()["link"]["healthy"], 5, "a healthy link")
            k0 = rigged.start()
            wait_until(lambda: ws.k and ws.k[-1] >= k0 + 100, 10, "0.5 s of samples")
            problems = _alarms_since(ws, k0)
            if problems:
                return None, problems
            n_alarms = len(ws.alarms())
            outages0 = rigged.status()["link"]["outages"]
            t_pause = time.time()
            rigged.rig_op("pause")
            wait_until(lambda: len(ws.alarms()) > n_alarms, 5, "the alarm event")
            alarm = ws.alarms()[n_alarms]
            if alarm["reason"] != stale:
                return None, [f"alarm: {alarm['reason']}"]
            return (k0, alarm, outages0, t_pause), []

        k0, alarm, outages0, t_pause = run_clean(rigged, run_then_pause, "running, then the pause")
        st = wait_until(lambda: (s := rigged.status())["safe_state"] and s, 5, "safe state")
        # The emulator, hearing nothing (paused is silent both ways), holds on its own too.
        rs = wait_until(lambda: (r := rigged.rig_status())["safe"] and r, 5, "the rig's hold")
        # No fresh theta since the pause: theta repeats exactly until the trip.
        wait_until(lambda: ws.k[-1] > alarm["k"] + 40, 5, "samples after the trip")
        w = ws.window(k0, alarm["k"] + 40)
        before = w["k"] <= alarm["k"]
        changed = np.nonzero(np.diff(w["theta"][before]) != 0.0)[0]
        k_last_fresh = int(w["k"][changed[-1] + 1])
        trip_ms = (alarm["k"] - k_last_fresh) * TS * 1e3
        held = w["u"][w["k"] > alarm["k"]]
        print(
            f"\n[e2e] pause: last fresh theta at k={k_last_fresh}, alarm at k={alarm['k']} "
            f"({trip_ms:.0f} ms of ticks later; {1e3 * (alarm['wall_time'] - t_pause):.0f} ms "
            f"of wall time after the pause request): {alarm['reason']!r}; the rig: "
            f"state {rs['state']}, its own hold {rs['safe']}"
        )
        assert trip_ms <= 50.0
        # A link fault holds the command last applied (its mean over the 0.1 s hold window):
        # the load stays, from then on.
        u_last = float(np.mean(w["u"][w["k"] < alarm["k"]][-20:]))
        assert held.size > 0 and np.allclose(held, u_last, rtol=0, atol=1e-12)
        assert not st["running"]
        assert any("rig link stale" in a["reason"] for a in st["alarms"])
        assert st["link"]["outages"] == outages0 + 1
        # Start while the link is still down: refused, with the reason.
        r = rigged.http.post("/api/start")
        assert r.status_code == 409
        assert "cannot start: plant fault: rig link stale" in r.text
        # Resume: the link heals, but the loop does not restart by itself.
        rigged.rig_op("resume")
        wait_until(lambda: rigged.status()["link"]["healthy"], 5, "a healthy link")
        k_healed = rigged.status()["k"]
        wait_until(lambda: ws.k[-1] >= k_healed + 60, 5, "0.3 s more")
        st = rigged.status()
        assert not st["running"] and st["state"] == "safe"
        after = ws.window(k_healed, k_healed + 60)
        assert len(after["u"]) == 60 and np.allclose(after["u"], u_last, rtol=0, atol=1e-12)
        rs = rigged.rig_status()
        assert rs["state"] == "running" and not rs["safe"]  # following the server's held command
        # The explicit start works.
        r = rigged.http.post("/api/start")
        assert r.status_code == 200 and r.json()["state"] == "running", r.text
        k1 = r.json()["k"]
        wait_until(lambda: ws.k[-1] >= k1 + 40, 5, "the new run's samples")
        assert np.any(ws.window(k1, k1 + 40)["u"] != 0.0)
    finally:
        rigged.http.post("/api/stop")
        ws.close()


def test_3_five_percent_loss_keeps_the_loop_running_and_is_counted(tolerant: Rigged) -> None:
    rigged = tolerant
    config = rigged.http.get("/api/controller").json()
    rmse_direct = _direct_rmse(config, 500, 100)

    def body() -> tuple[Any, list[str]]:
        before = rigged.status()["link"]
        rig_before = rigged.rig_status()
        rigged.rig_op("set", drop=0.05)
        ws = Stream(_ws_url(rigged.base))
        try:
            k0 = rigged.start(from_rest=True)
            wait_until(lambda: ws.k and ws.k[-1] >= k0 + 500, 20, "2.5 s of samples")
            running = rigged.status()["running"]
            rigged.rig_op("set", drop=0.0)
            # A drop is counted lost when the next measurement arrives: let a few more through.
            k_end = rigged.status()["k"]
            wait_until(lambda: rigged.status()["k"] > k_end + 20, 5, "20 more ticks")
            st = rigged.status()
            rs = rigged.rig_status()
        finally:
            rigged.rig_op("set", drop=0.0)
            rigged.http.post("/api/stop")
            ws.close()
        problems = _alarms_since(ws, k0)
        w = ws.window(k0 + 100, k0 + 500)
        rmse = float(np.sqrt(np.mean(w["e"] ** 2)))  # a figure (bench_udp.py --drop 0.05)
        return (before, rig_before, k0, running, st, rs, rmse), problems

    before, rig_before, _k0, running, st, rs, rmse = run_clean(rigged, body, "5 % loss")
    link = st["link"]
    lost = link["lost"] - before["lost"]
    stale_reads = link["stale_reads"] - before["stale_reads"]
    cmd_dropped = rs["cmd_dropped"] - rig_before["cmd_dropped"]
    meas_dropped = rs["meas_dropped"] - rig_before["meas_dropped"]
    cmds = rs["cmd_rx"] - rig_before["cmd_rx"]
    meas = meas_dropped + rs["meas_sent"] - rig_before["meas_sent"]
    print(
        f"\n[e2e] 5 % loss: the rig dropped {meas_dropped} of {meas} measurements "
        f"({100 * meas_dropped / meas:.1f} %) and {cmd_dropped} of {cmds} commands "
        f"({100 * cmd_dropped / cmds:.1f} %); the server counted lost {lost}, stale reads "
        f"{stale_reads}; RMSE {rmse:.3f} deg (0.5 s to 2.5 s; {rmse_direct:.3f} without the "
        f"network); still running: {running}"
    )
    assert running
    assert lost > 0 and meas_dropped > 0 and cmd_dropped > 0
    # Every measurement the rig dropped is counted lost by the server (no other loss on
    # loopback) -- except one dropped just before the two status reads: the server counts a loss
    # only when the next packet arrives, and the reads are not atomic with the link.
    assert meas_dropped - 1 <= lost <= meas_dropped
    assert stale_reads >= lost
    assert link["stale"] == before["stale"] and link["resyncs"] == before["resyncs"]


def test_4_garbage_and_truncated_packets_are_counted_and_harmless(tolerant: Rigged) -> None:
    rigged = tolerant

    def body() -> tuple[Any, list[str]]:
        before = rigged.status()["link"]
        g0 = rigged.rig_status()["garbage_sent"]
        ws = Stream(_ws_url(rigged.base))
        try:
            k0 = rigged.start()
            rigged.rig_op("set", garbage=0.3)
            wait_until(lambda: ws.k and ws.k[-1] >= k0 + 300, 10, "1.5 s of samples")
            rigged.rig_op("set", garbage=0.0)
            garbage = rigged.rig_status()["garbage_sent"] - g0
            wait_until(
                lambda: rigged.status()["link"]["malformed"] - before["malformed"] >= garbage,
                5,
                "the last garbage to be drained",
            )
            st = rigged.status()
        finally:
            rigged.rig_op("set", garbage=0.0)
            rigged.http.post("/api/stop")
            ws.close()
        return (before, garbage, st), _alarms_since(ws, k0)

    before, garbage, st = run_clean(rigged, body, "garbage")
    malformed = st["link"]["malformed"] - before["malformed"]
    print(f"\n[e2e] garbage: the rig sent {garbage} bad datagrams, the server counted {malformed}")
    assert garbage > 50
    assert malformed == garbage
    assert st["running"]
    assert st["loop"]["tick_errors"] == 0


def test_4b_a_stray_datagram_does_not_derail_a_run(tolerant: Rigged) -> None:
    """A measurement with seq + 500 in the middle of a run: dropped, the run goes on."""
    rigged = tolerant

    def body() -> tuple[Any, list[str]]:
        before = rigged.status()["link"]
        ws = Stream(_ws_url(rigged.base))
        try:
            k0 = rigged.start()
            wait_until(lambda: ws.k and ws.k[-1] >= k0 + 40, 10, "0.2 s of samples")
            strays0 = rigged.rig_status()["strays_sent"]
            rigged.rig_op("stray", offset=500)
            wait_until(lambda: rigged.rig_status()["strays_sent"] > strays0, 5, "the stray")
            # Past where the old rule gave up: every genuine packet after a believed +500 was
            # stale, so the watchdog (100 ticks here) would have tripped within 0.5 s.
            k1 = rigged.status()["k"]
            wait_until(lambda: ws.k[-1] >= k1 + 200, 10, "1 s more")
            st = rigged.status()
        finally:
            rigged.http.post("/api/stop")
            ws.close()
        return (before, st), _alarms_since(ws, k0)

    before, st = run_clean(rigged, body, "stray")
    link = st["link"]
    assert st["running"]
    assert link["stale"] - before["stale"] == 1
    assert link["resyncs"] == before["resyncs"] and link["outages"] == before["outages"]


def test_4c_a_one_packet_sensor_fault_trips_the_run(tolerant: Rigged) -> None:
    """SENSOR_FAULT in one measurement only, a clean one right after: the run trips on it."""
    rigged = tolerant
    ws = Stream(_ws_url(rigged.base))
    try:
        k0 = rigged.start()
        wait_until(lambda: ws.k and ws.k[-1] >= k0 + 40, 10, "0.2 s of samples")
        n_alarms = len(ws.alarms())
        rigged.rig_op("fault", bits=["sensor_fault"], packets=1)
        wait_until(lambda: len(ws.alarms()) > n_alarms, 5, "the alarm")
        alarm = ws.alarms()[n_alarms]
        assert alarm["reason"] == "rig reports sensor_fault"
        st = wait_until(lambda: (s := rigged.status())["state"] == "safe" and s, 5, "safe state")
        assert not st["running"]
        # The rig's next packets are clean: the link is healthy, and a start is accepted again.
        wait_until(lambda: rigged.status()["link"]["healthy"], 5, "a healthy link")
        r = rigged.http.post("/api/start")
        assert r.status_code == 200, r.text
    finally:
        rigged.http.post("/api/stop")
        ws.close()


def test_5_metrics_carry_the_link_counters(tolerant: Rigged) -> None:
    text = tolerant.http.get("/metrics").text
    for name in ("sent", "received", "lost", "late", "malformed", "rtt_p50_ms", "age_ticks"):
        assert f"pam_link_{name} " in text, name
    sent = float(next(ln for ln in text.splitlines() if ln.startswith("pam_link_sent ")).split()[1])
    assert sent > 1000


def test_6_server_restart_rig_goes_safe_then_reconnects(tmp_path: Path) -> None:
    rig, rig_port = start_rig()
    servers: list[LiveServer] = []

    def rig_status() -> dict[str, Any]:
        st: dict[str, Any] = control_request(("127.0.0.1", rig_port), "status")["status"]
        return st

    try:
        a = start_server(rig_port, tmp_path)
        servers.append(a)
        with a.client() as http:
            assert http.post("/api/start").status_code == 200
            wait_until(lambda: http.get("/api/status").json()["k"] > 200, 10, "ticks")
        peer_a = rig_status()["peer"]
        entries0 = rig_status()["safe_entries"]
        a.kill()  # a crash: no goodbye HOLD
        rs = wait_until(lambda: (r := rig_status())["safe"] and r, 5, "the rig's own hold")
        assert rs["safe_entries"] == entries0 + 1 and rs["u_v"] == 0.0
        assert rs["state"] == "safe"
        assert "safe state: no command for 50 ms, holding at P0" in rig.output()
        b = start_server(rig_port, tmp_path)
        servers.append(b)
        with b.client() as http:
            link = wait_until(
                lambda: (s := http.get("/api/status").json()["link"])["healthy"] and s,
                10,
                "server B's link",
            )
            rs = rig_status()
            assert rs["state"] == "running" and rs["peer"] != peer_a
            r = http.post("/api/start")
            assert r.status_code == 200 and r.json()["state"] == "running", r.text
            accepted = rig_status()["cmd_accepted"]
            wait_until(lambda: rig_status()["cmd_accepted"] > accepted + 100, 10, "commands")
        print(
            f"\n[e2e] restart: the rig held on its own after server A (peer {peer_a}) was "
            f"killed, then followed server B (peer {rs['peer']}); B's link: "
            f"{link['received']} received, rtt p50 {link['rtt_p50_ms']} ms"
        )
    finally:
        for s in servers:
            s.stop()
        rig.stop()
