"""The loop in its own process: shared memory, the wire, the proxy, e-stop, faults, recovery.

- Units (no processes): the shared rings and timing block, the wire format, and the loop-side
  service driven tick by tick (the e-stop counter, a lost parent).
- The proxy against a real loop process with manual timing (``PAM_LOOP_PROCESS=1``,
  ``timing="manual"``): the in-process REST contract of tests/test_server_api.py, run again
  unchanged, and the e-stop path checked on the k's.
- A real ``pam-control serve`` (the loop process with its own deadline thread): e-stop through
  the dedicated path during a request flood, ``kill -9`` of the loop (503 with the reason, the
  stream says so, a restart recovers in the safe state). ``kill -9`` of the web process is in
  tests/test_runs_e2e.py (the run must be recorded to its end).

Only loopback; only processes these tests start are ended; no assertion is on a time.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
import test_server_api as api_tests
from conftest import pid_alive, wait_until
from websockets.sync.client import connect

from pam_control.controllers import ControllerConfig
from pam_control.controllers.base import GainError
from pam_control.loop import TRACE_COLUMNS, SafeState, Sample, Trip
from pam_control.model import PAPER_MODEL
from pam_control.references import Reference, ReferenceError
from server.loop.core import CommandError, OpenLoopAbortedError, ServiceStoppedError
from server.loop.shm import (
    H_ESTOP_DONE,
    H_ESTOP_DONE_K,
    H_ESTOP_REQ,
    H_WEB_BEAT_NS,
    EventReader,
    EventWriter,
    LoopShm,
    SampleReader,
    SampleWriter,
    ShmTimingStats,
)
from server.loop.wire import (
    LoopUnavailableError,
    decode,
    decode_command,
    decode_error,
    encode,
    encode_command,
    encode_error,
)
from server.port.commands import Emit, EStop, PatchController, Stop
from server.port.timing import TimingStats

if TYPE_CHECKING:
    from conftest import AppClient, LiveServer


def _sample(k: int) -> Sample:
    return Sample(k, k * 0.005, 1.0, 2.0, -1.0, math.nan, 0.5, 3.0, 1.5, 3.5, 0.5, 0.0, math.inf)


@pytest.fixture
def mem() -> Iterator[LoopShm]:
    m = LoopShm.create(ring_rows=16, window=8, event_slots=4, event_bytes=256)
    try:
        yield m
    finally:
        m.close()
        m.unlink()


# -- shared memory -----------------------------------------------------------------------------


def test_sample_ring_round_trip_bit_for_bit(mem: LoopShm) -> None:
    w, r = SampleWriter(mem), SampleReader(mem)
    w.write([_sample(k) for k in range(10)])
    first, rows = r.read()
    assert first == 0 and len(rows) == 10
    for k, row in enumerate(rows):
        got = Sample(int(row[0]), *row[1:])
        want = _sample(k)
        assert got.k == k and math.isnan(got.s) and got.p_true == math.inf
        assert all(a == b for a, b in zip(got, want, strict=True) if a == a)
    assert r.read() == (10, [])  # nothing new


def test_a_reader_that_falls_behind_loses_the_oldest_rows_and_counts_them(mem: LoopShm) -> None:
    w, r = SampleWriter(mem), SampleReader(mem)
    w.write([_sample(k) for k in range(40)])  # 40 rows through a ring of 16
    first, rows = r.read()
    assert r.lost == 40 - 16 + 1 or r.lost == 40 - 16  # the slot being written may be dropped
    assert first == r.lost and [int(x[0]) for x in rows] == list(range(first, 40))
    w.write([_sample(40)])
    assert r.read()[1][0][0] == 40.0


def test_a_row_half_written_is_not_read_until_it_is_complete(mem: LoopShm) -> None:
    w, r = SampleWriter(mem), SampleReader(mem)
    w.write([_sample(0), _sample(1)])
    mem.samples[1, -1] = -1.0  # as the writer leaves a slot while filling it
    first, rows = r.read()
    assert first == 0 and len(rows) == 1 and r.next == 1
    mem.samples[1, -1] = 1.0
    first, rows = r.read()
    assert first == 1 and [int(x[0]) for x in rows] == [1]


def test_events_are_stamped_and_held_back_until_their_samples_are_read(mem: LoopShm) -> None:
    sw = SampleWriter(mem)
    ew = EventWriter(mem, sw)
    er = EventReader(mem)
    sw.write([_sample(0), _sample(1)])
    ew.write({"kind": "load", "k": 2, "mass_kg": 2.0})
    sw.write([_sample(2)])
    ew.write({"kind": "alarm", "k": 3, "reason": "x" * 1000})  # larger than a slot: a stub
    assert er.read(max_stamp=1) == []  # stamped 2: not before samples 0..1 are all read
    got = er.read(max_stamp=3)
    assert [(s, e["kind"]) for s, e in got] == [(2, "load"), (3, "alarm")]
    assert got[1][1]["truncated"] is True and "reason" not in got[1][1]
    for i in range(6):  # 4 slots: a reader 6 behind has lost 2
        ew.write({"kind": "n", "k": 10 + i})
    got = er.read(max_stamp=10)
    assert er.lost == 2 and [e["k"] for _, e in got] == [12, 13, 14, 15]


def test_shared_timing_figures_equal_the_in_process_ones() -> None:
    m = LoopShm.create(ring_rows=4, window=50)
    try:
        a, b = TimingStats(0.005, 50), ShmTimingStats(m, 0.005)
        rng = np.random.default_rng(3)
        t = 10_000_000_000
        for _ in range(137):
            t += 5_000_000
            late = int(rng.integers(0, 3_000_000))
            comp = int(rng.integers(10_000, 200_000))
            skip = int(rng.random() < 0.05)
            a.record(t, late, comp, skip)
            b.record(t, late, comp, skip)
        reader = ShmTimingStats(m, 0.005)  # the web side's view of the same block
        assert reader.snapshot() == a.snapshot()
        assert reader.histogram() == a.histogram()
        assert (reader.ticks, reader.overruns, reader.ticks_skipped) == (
            a.ticks,
            a.overruns,
            a.ticks_skipped,
        )
        assert (reader.lateness_sum_ns, reader.compute_sum_ns) == (
            a.lateness_sum_ns,
            a.compute_sum_ns,
        )
        del a, b, reader
    finally:
        m.close()
        m.unlink()


# -- the wire ----------------------------------------------------------------------------------


def test_contract_objects_and_errors_cross_as_plain_data() -> None:
    cfg = ControllerConfig(kind="smc", k_sw=0.75, alpha=0.2, phi=0.04, mode="paper")
    ref = Reference("mixed_sine", 10.0, 0.25)
    wire = encode({"c": cfg, "r": ref, "m": PAPER_MODEL, "x": (1, 2.5, None), "a": np.arange(3)})
    assert json.loads(json.dumps(wire)) == wire  # JSON-able: plain data only
    back = decode(wire)
    assert back == {"c": cfg, "r": ref, "m": PAPER_MODEL, "x": [1, 2.5, None], "a": [0, 1, 2]}
    with pytest.raises(TypeError, match="plain data"):
        encode(object())
    # a trip reason is a str carrying its safe state: the text crosses, not the class
    trip = encode({"reason": Trip("theta beyond the limit", "theta_limit", SafeState())})
    assert type(trip["reason"]) is str and pickle.loads(pickle.dumps(trip)) == trip
    assert type(encode(np.float64(0.5))) is float and type(encode(np.int64(3))) is int
    for exc in (
        GainError("k_sw", 1e6, "in (0, 90] deg"),
        ReferenceError("freq_hz", 9, "in [0.01, 5] Hz"),
        CommandError("cannot start: plant fault"),
        ServiceStoppedError("shutting down"),
        OpenLoopAbortedError("e-stop"),
        ValueError("u_sequence[1] must be finite"),
    ):
        got = decode_error(json.loads(json.dumps(encode_error(exc))))
        assert type(got) is type(exc) and str(got) == str(exc)
        assert getattr(got, "status_code", None) == getattr(exc, "status_code", None)
    odd = CommandError("teapot")
    odd.status_code = 418
    assert decode_error(encode_error(odd)).status_code == 418  # type: ignore[attr-defined]
    assert isinstance(decode_error({"type": "ZeroDivisionError", "message": "x"}), RuntimeError)


def test_a_command_crosses_as_its_name_and_fields_and_is_checked_again() -> None:
    cmd = Emit("note", {"text": "hello"})
    again = decode_command(json.loads(json.dumps(encode_command(cmd))))
    assert again == cmd and type(again) is Emit
    with pytest.raises(ValueError, match="not a loop command"):
        decode_command({"cmd": "_do_reset", "f": {}})
    with pytest.raises(ValueError, match="kind must be a non-empty string"):
        decode_command({"cmd": "Emit", "f": {"kind": ""}})  # rebuilt, so checked again
    assert LoopUnavailableError("gone").status_code == 503


# -- the loop side, tick by tick (in this process) ---------------------------------------------


@pytest.fixture
def loop_side() -> Iterator[tuple[Any, LoopShm]]:
    from server.api.app import build_service
    from server.loop.process import ProcessLoopService
    from server.rig.plants import make_live_plant
    from server.settings import Settings

    settings = Settings(plant="arx", timing="manual", record=False)
    m = LoopShm.create(ring_rows=64, window=64)
    svc = build_service(settings, make_live_plant(settings), service_cls=ProcessLoopService)
    assert isinstance(svc, ProcessLoopService)
    svc.bind(m, os.getppid())
    try:
        yield svc, m
    finally:
        svc.stats = TimingStats(0.005, 1)  # drop the views before closing the block
        m.close()
        m.unlink()


def test_the_estop_counter_is_applied_at_the_next_boundary_ahead_of_everything(
    loop_side: tuple[Any, LoopShm],
) -> None:
    svc, m = loop_side
    svc._do_start()
    svc.step(30)
    k = svc.k
    m.header[H_ESTOP_REQ] = 1  # what the web side writes on POST /api/estop
    svc.step(1)
    assert int(m.header[H_ESTOP_DONE]) == 1 and int(m.header[H_ESTOP_DONE_K]) == k
    assert svc.state == "safe" and svc.alarms[0]["source"] == "estop"
    out = svc.drain()
    held = [s for s in out if isinstance(s, Sample)]
    assert held[-1].k == k and held[-1].u == svc._safe.command(k)  # tick k was held already
    assert svc._safe.cause == "estop"
    assert [e["action"] for e in out if isinstance(e, dict) and e["kind"] == "run"] == [
        "start",
        "estop",
    ]
    # the acknowledgement: no second e-stop, the k the counter applied it at
    assert svc.execute(EStop(request=1)) == {"changed": True, "state": "safe", "run_id": None}
    assert svc.estop_k == k
    assert len(svc.alarms) == 1


def test_a_lost_parent_holds_the_last_command_and_ends_the_run(
    loop_side: tuple[Any, LoopShm],
) -> None:
    svc, _m = loop_side
    seen: list[Any] = []
    svc.on_orphan = lambda: seen.append(svc.k)
    svc._do_start()
    svc.step(40)
    k = svc.k
    svc.lost_reason = "command pipe closed"  # what the reader thread sets at end-of-file
    svc.step(10)
    assert seen == [k] and svc.orphaned == "command pipe closed"
    assert svc.state == "safe" and svc.alarms[0]["source"] == "supervisor"
    out = svc.drain()
    ends = [e for e in out if isinstance(e, dict) and e.get("ends_run")]
    assert len(ends) == 1 and ends[0]["action"] == "trip" and ends[0]["k"] == k
    assert "web process lost" in ends[0]["reason"] and ends[0]["ticks"] == 40
    held = [s.u for s in out if isinstance(s, Sample) and s.k >= k]
    safe = svc._safe  # the safe state for a fault: hold the command applied (its recent mean)
    assert (safe.mode, safe.cause, safe.k_start) == ("hold", "fault", k)
    assert safe.u_start != 0.0 and held == [safe.u_start] * 10


def test_a_silent_web_side_while_running_holds_and_ends_the_run_once(
    loop_side: tuple[Any, LoopShm],
) -> None:
    svc, m = loop_side
    svc._do_start()
    svc.step(20)
    assert svc.state == "running"  # no heartbeat yet (0): not watched
    m.header[H_WEB_BEAT_NS] = time.monotonic_ns()  # the web side's event loop is alive
    svc.step(20)
    assert svc.state == "running" and svc.web_silent is None
    k = svc.k
    m.header[H_WEB_BEAT_NS] = time.monotonic_ns() - 3_000_000_000  # silent for 3 s (> 1 s)
    svc.step(5)
    assert svc.state == "safe" and "unresponsive" in (svc.web_silent or "")
    alarms = svc.alarms
    assert len(alarms) == 1 and alarms[0]["source"] == "supervisor" and alarms[0]["k"] == k
    out = svc.drain()
    ends = [e for e in out if isinstance(e, dict) and e.get("ends_run")]
    assert len(ends) == 1 and ends[0]["action"] == "trip" and ends[0]["k"] == k
    safe = svc._safe
    assert (safe.mode, safe.cause) == ("hold", "fault") and safe.u_start != 0.0
    assert [s.u for s in out if isinstance(s, Sample) and s.k >= k] == [safe.u_start] * 5
    m.header[H_WEB_BEAT_NS] = time.monotonic_ns()  # it answers again: still safe, one alarm
    svc.step(5)
    assert svc.state == "safe" and svc.web_silent is None and len(svc.alarms) == 1
    svc._do_start()  # only a start resumes
    svc.step(5)
    assert svc.state == "running"


def test_a_silent_web_side_while_stopped_changes_nothing(loop_side: tuple[Any, LoopShm]) -> None:
    svc, m = loop_side
    svc.step(5)
    m.header[H_WEB_BEAT_NS] = time.monotonic_ns() - 3_000_000_000
    svc.step(5)
    assert svc.state == "stopped" and not svc.alarms and svc.web_silent is not None


# -- the proxy against a real loop process, manual timing ----------------------------------------

#: Tests of the in-process contract that use only the public API: they must pass unchanged.
CONTRACT = [
    "test_status_names_the_plant_and_counts_ticks",
    "test_start_stop_reset_and_run_events",
    "test_estop_holds_the_last_command_and_only_start_resumes",
    "test_gain_patch_applies_exactly_at_the_replied_k",
    "test_reference_put_follows_the_run_clock_from_k",
    "test_load_post_steps_the_plant_at_k",
    "test_put_controller_replaces_the_whole_configuration",
    "test_open_loop_sequence_drives_u_then_holds",
    "test_ws_hello_then_every_tick_in_order_and_events",
]


@pytest.fixture
def remote_client(app_client_factory: Callable[..., AppClient]) -> AppClient:
    # the settings of test_server_api's own app_client (the paper's law, no start ramp)
    ac = app_client_factory(loop_process=True, **api_tests.PAPER_LAW)
    from server.loop.remote import RemoteLoopService

    assert isinstance(ac.service, RemoteLoopService)
    return ac


@pytest.mark.slow
@pytest.mark.parametrize("name", CONTRACT)
def test_the_in_process_contract_holds_with_the_loop_process(
    remote_client: AppClient, name: str
) -> None:
    getattr(api_tests, name)(remote_client)


@pytest.mark.slow
@pytest.mark.parametrize("case", [0, 3, 9, 21, 23, 31], ids=lambda i: api_tests.BAD[i][1])
def test_bad_input_is_refused_the_same_way(remote_client: AppClient, case: int) -> None:
    api_tests.test_bad_input_is_4xx_naming_the_field_and_changes_nothing(
        remote_client, *api_tests.BAD[case]
    )


@pytest.mark.slow
def test_loop_calls_closures_and_errors_through_the_proxy(remote_client: AppClient) -> None:
    ac = remote_client
    portal = ac.client.portal
    assert portal is not None
    ac.step(3)
    applied = portal.call(ac.service.send, Emit("note", {"text": "hello"}))
    assert applied.k == 3 and applied.value["kind"] == "note"
    ac.step(1)
    ev = api_tests.samples(ac, 1)["events"]
    assert ev[-1]["kind"] == "note" and ev[-1]["k"] == 3 and ev[-1]["text"] == "hello"
    with pytest.raises(TypeError, match="not a loop command"):  # a function cannot cross
        portal.call(ac.service.send, lambda s: s.k)
    with pytest.raises(GainError, match="alpha"):  # raised in the loop process, same type here
        portal.call(ac.service.send, PatchController({"alpha": 2.0}))
    r = ac.client.get("/api/loop").json()
    assert r["mode"] == "process" and r["alive"] is True and r["pid"] != os.getpid()
    assert ac.client.post("/api/loop/restart").status_code == 409  # it is running


@pytest.mark.slow
def test_estop_is_applied_within_two_ticks_of_reaching_the_loop(remote_client: AppClient) -> None:
    ac = remote_client
    ac.client.post("/api/start")
    ac.step(25)
    r = ac.client.post("/api/estop").json()
    st = ac.client.get("/api/status").json()
    es = st["loop"]["process"]["estop"]
    assert es["applied"] == es["requested"] == 1 and r["k"] == es["applied_k"]
    assert 0 <= es["applied_k"] - es["request_k"] <= 2
    assert st["state"] == "safe" and st["alarms"][0]["source"] == "estop"
    ac.step(5)
    d = api_tests.samples(ac, 5)
    assert [e["action"] for e in d["events"] if e["kind"] == "run"] == ["estop"]
    assert len({*d["u"]}) == 1  # held


@pytest.mark.slow
def test_a_status_older_than_an_applied_estop_reads_safe(remote_client: AppClient) -> None:
    # The e-stop port answers from the shared block once the loop applied the e-stop; the status
    # that shows it comes through the pipe a few ms later. A GET in between read "running" after
    # the reply said "safe" (a browser test caught it on a loaded machine).
    ac = remote_client
    svc = ac.service
    ac.client.post("/api/start")
    ac.step(5)
    pushed = (dict(svc._status), dict(svc._extra))  # what the pipe delivered before the e-stop
    assert ac.client.get("/api/status").json()["state"] == "running"
    mem = svc._mem
    assert mem is not None
    mem.header[H_ESTOP_REQ] = int(mem.header[H_ESTOP_REQ]) + 1  # the e-stop port's request
    ac.step(2)
    assert int(mem.header[H_ESTOP_DONE]) == int(mem.header[H_ESTOP_REQ])  # applied in the loop
    svc._status, svc._extra = pushed  # ... and its status still on its way
    st = ac.client.get("/api/status").json()
    assert (st["state"], st["running"], st["safe_state"]) == ("safe", False, True)
    assert st["run_id"] is None
    assert svc.status().state == "safe"  # what the routers read
    # the next status the loop pushes is its own again: a Start after the e-stop runs
    assert ac.client.post("/api/start").status_code == 200
    assert ac.client.get("/api/status").json()["state"] == "running"


# -- a real server: the loop process with its deadline thread --------------------------------


@pytest.fixture
def proc_server(live_server_factory: Callable[..., LiveServer]) -> Iterator[LiveServer]:
    srv = live_server_factory("--plant", "arx", env={"PAM_LOOP_PROCESS": "1"})
    pids: list[int] = []
    try:
        pids.append(int(httpx.get(srv.base_url + "/api/loop").json()["pid"]))
        srv.pids = pids  # type: ignore[attr-defined]
        yield srv
    finally:
        srv.stop()
        for pid in pids:  # a loop process this test started, if it outlived its server
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_estop_through_the_dedicated_path_during_a_request_flood(proc_server: LiveServer) -> None:
    srv = proc_server
    with srv.client() as c:
        assert c.post("/api/start").json()["state"] == "running"
        stop = threading.Event()

        def flood() -> None:
            with srv.client() as fc:
                while not stop.is_set():
                    fc.get("/api/samples", params={"last": 12000})

        threads = [threading.Thread(target=flood, daemon=True) for _ in range(3)]
        for t in threads:
            t.start()
        try:
            time.sleep(1.0)  # let the flood build up (no assertion on time)
            r = c.post("/api/estop")
            assert r.status_code == 200 and r.json()["state"] == "safe"
            es = c.get("/api/status").json()["loop"]["process"]["estop"]
        finally:
            stop.set()
            for t in threads:
                t.join(30)
    assert es["applied"] == es["requested"] >= 1 and r.json()["k"] == es["applied_k"]
    assert 0 <= es["applied_k"] - es["request_k"] <= 2, es


def test_kill_9_of_the_loop_is_503_with_the_reason_then_a_restart_recovers_safe(
    proc_server: LiveServer,
) -> None:
    srv = proc_server
    pids: list[int] = srv.pids  # type: ignore[attr-defined]
    with srv.client() as c, connect(srv.ws_url, open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
        k0 = c.post("/api/start").json()["k"]
        assert wait_until(lambda: c.get("/api/status").json()["k"] > k0 + 100)
        os.kill(pids[0], signal.SIGKILL)
        assert wait_until(lambda: c.get("/api/status").status_code == 503)
        r = c.get("/api/status")
        body = r.json()
        assert body["loop"]["alive"] is False and "SIGKILL" in body["loop"]["reason"]
        assert "SIGKILL" in body["message"] and r.headers["retry-after"] == "1"
        for method, path, js in (
            ("POST", "/api/start", None),
            ("POST", "/api/estop", None),
            ("PATCH", "/api/controller", {"u_max": 1.5}),
            ("POST", "/api/load", {"mass_kg": 1.0}),
        ):
            rr = c.request(method, path, json=js)
            assert rr.status_code == 503 and "SIGKILL" in rr.json()["message"], (path, rr.text)
        down: dict[str, Any] | None = None
        last_k = -1
        while down is None:  # the stream ends with the last ticks, then says why
            m = json.loads(ws.recv(timeout=10))
            if m["type"] == "samples":
                assert m["k"][0] == last_k + 1 or last_k == -1
                last_k = m["k"][-1]
            elif m["type"] == "event" and m["kind"] == "loop":
                down = m
        assert down["alive"] is False and "SIGKILL" in down["reason"] and down["k"] == last_k + 1
        with connect(srv.ws_url, open_timeout=10) as ws2:  # a new client learns it at once
            hello = json.loads(ws2.recv(timeout=10))
            assert hello["status"]["loop"]["alive"] is False
        metrics = c.get("/metrics")  # readable while the loop is down: the loop's gauges
        assert metrics.status_code == 200 and "pam_loop_up 0" in metrics.text
        assert "pam_loop_restarts_total 0" in metrics.text
        info = c.post("/api/loop/restart").json()
        pids.append(int(info["pid"]))
        assert info["alive"] is True and info["restarts"] == 1 and info["pid"] != pids[0]
        metrics = c.get("/metrics").text
        assert "pam_loop_up 1" in metrics and "pam_loop_restarts_total 1" in metrics
        st = c.get("/api/status").json()
        assert st["state"] == "safe" and st["loop"]["alive"] is True
        assert st["alarms"][0]["source"] == "loop" and "SIGKILL" in st["alarms"][0]["reason"]
        assert st["k"] >= last_k + 1  # the numbering continues
        assert c.post("/api/start").json()["state"] == "running"
        restart: dict[str, Any] | None = None
        while restart is None:
            m = json.loads(ws.recv(timeout=10))
            if m["type"] == "event" and m["kind"] == "loop":
                restart = m
        assert restart["action"] == "restart" and restart["alive"] is True
        got: list[int] = []
        while len(got) < 50:
            m = json.loads(ws.recv(timeout=10))
            if m["type"] == "samples":
                got.extend(m["k"])
        assert got[0] >= last_k + 1 and got == list(range(got[0], got[0] + len(got)))
    assert not wait_until(lambda: not pid_alive(pids[1]), 0.5)  # the new loop process runs on


def test_trace_columns_cross_unchanged(proc_server: LiveServer) -> None:
    with proc_server.client() as c:
        c.post("/api/start")
        assert wait_until(lambda: c.get("/api/samples", params={"last": 50}).json()["n"] == 50)
        d = c.get("/api/samples", params={"last": 50}).json()
    assert set(TRACE_COLUMNS) <= set(d) and d["k"] == list(range(d["k"][0], d["k"][0] + 50))


def test_the_command_channel_is_bounded_but_an_estop_always_goes_through() -> None:
    import concurrent.futures
    import queue

    from server.loop.remote import MAX_IN_FLIGHT, LoopBusyError, RemoteLoopService
    from server.settings import Settings

    svc = RemoteLoopService(Settings(plant="arx", record=False))
    svc.alive = True  # no process: only the channel's bookkeeping is exercised
    svc._outq = queue.SimpleQueue()
    stop = {"op": "cmd", "cmd": encode_command(Stop())}
    futs = [svc._send(stop) for _ in range(MAX_IN_FLIGHT)]
    with pytest.raises(LoopBusyError, match="full") as exc:
        svc._send(stop)
    assert exc.value.status_code == 503
    urgent = svc._send({"op": "cmd", "cmd": encode_command(EStop(request=1))}, urgent=True)
    assert svc._outq.qsize() == MAX_IN_FLIGHT + 1 and not urgent.done()
    svc._on_down(svc._gen, "loop process killed by SIGKILL", -9)  # every waiter learns why
    for f in (*futs, urgent):
        with pytest.raises(LoopUnavailableError, match="SIGKILL"):
            f.result(0)
    assert isinstance(svc._send(stop), concurrent.futures.Future)
    with pytest.raises(LoopUnavailableError) as down:
        svc.status_body()
    assert down.value.body["loop"]["alive"] is False and down.value.body["state"] == "down"


def test_sigterm_stops_the_loop_process_in_order_and_leaves_nothing(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory("--plant", "arx", "--autostart", env={"PAM_LOOP_PROCESS": "1"})
    assert srv.proc is not None
    web_pid = srv.proc.pid
    loop_pid = int(httpx.get(srv.base_url + "/api/loop").json()["pid"])
    assert srv.stop() in (0, -15)
    log = srv.log()
    for bad in ("Traceback", "did not stop", "leaked", "Exception ignored"):
        assert bad not in log, log
    assert wait_until(lambda: not pid_alive(loop_pid), 10.0)
    assert not list(Path("/dev/shm").glob(f"pam-loop-{web_pid}-*"))
