"""The recorder can fail without touching control, and every hole in a run is flagged (issue 19).

Each test starts a real ``pam-control serve`` (uvicorn on 127.0.0.1, the loop in its own
process, the twin) and breaks the loop process from outside, as an operator's machine would:

- a file-size limit of 0 bytes on the loop process (``prlimit``, RLIMIT_FSIZE; root ignores
  file permissions, the limit it does not): every ``write()`` to the run database fails with
  EFBIG, the full-disk path, deterministically, while the web process and the pipes are
  untouched;
- SIGSTOP / SIGCONT of the loop process: the deadline scheduler skips the deadlines it missed.

Commands must still be answered (asserted as success, not as a time), the alarm must follow
the losses, and the run must say what it lost. Waits are on conditions with generous bounds.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import resource
import signal
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from conftest import LiveServer, wait_until

Ts = 0.005
#: One hub frame of ticks and a commit interval: how far a lost count may be from the truth.
FRAME_TICKS = 10

pytestmark = pytest.mark.skipif(
    not hasattr(resource, "prlimit") or os.geteuid() != 0,
    reason="needs prlimit on another process (Linux, root)",
)


def _status(srv: LiveServer) -> dict[str, Any]:
    r = httpx.get(srv.base_url + "/api/status", timeout=10.0)
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def _post(srv: LiveServer, path: str, body: Any = None) -> dict[str, Any]:
    # 10 s is a bound on a loaded machine, not the figure: the assertion is the 200.
    r = httpx.post(srv.base_url + path, json=body, timeout=10.0)
    assert r.status_code == 200, (path, r.status_code, r.text)
    out: dict[str, Any] = r.json()
    return out


def _loop_pid(srv: LiveServer) -> int:
    return int(_status(srv)["loop"]["process"]["pid"])


def _recording_alarm(st: dict[str, Any]) -> dict[str, Any] | None:
    for a in st.get("alarms") or []:
        if a.get("source") == "recording":
            return dict(a)
    return None


def _lost_in(alarm: dict[str, Any] | None) -> int:
    """The count of lost samples the recording alarm's text gives (-1 without one)."""
    if alarm is None:
        return -1
    m = re.search(r"(\d+) samples lost", str(alarm.get("reason")))
    return int(m.group(1)) if m else -1


def _fsize(pid: int, soft: int) -> None:
    """Set the loop process's file-size limit (bytes; RLIM_INFINITY lifts it)."""
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (soft, resource.RLIM_INFINITY))


@pytest.fixture
def twin(live_server_factory: Callable[..., LiveServer]) -> Iterator[LiveServer]:
    srv = live_server_factory()
    assert wait_until(lambda: _status(srv)["k"] > 50, 60.0), "the loop does not tick"
    yield srv
    if srv.proc is not None:  # whatever a test did: let the loop process write again
        with contextlib.suppress(OSError, AssertionError, httpx.HTTPError, KeyError):
            _fsize(_loop_pid(srv), resource.RLIM_INFINITY)


def _run_db_view(srv: LiveServer, db_id: int) -> dict[str, Any]:
    r = httpx.get(f"{srv.base_url}/api/runs/{db_id}", timeout=30.0)
    assert r.status_code == 200, r.text
    out: dict[str, Any] = r.json()
    return out


def test_an_unwritable_database_at_start_never_holds_a_command(twin: LiveServer) -> None:
    pid = _loop_pid(twin)
    _fsize(pid, 0)  # from now on every write of the loop process to a file fails (EFBIG)

    started = _post(twin, "/api/start", {"label": "on a full disk"})
    assert started["state"] == "running"
    assert started.get("db_run_id") is None  # the database refused it; the run goes on
    k_start = int(started["k"])
    assert wait_until(lambda: _recording_alarm(_status(twin)) is not None, 20.0), _status(twin)
    alarm = _recording_alarm(_status(twin))
    assert alarm is not None and "EFBIG" in alarm["reason"]  # the cause, named
    assert wait_until(lambda: _status(twin)["k"] > k_start + 200, 20.0)

    stopped = _post(twin, "/api/stop")
    assert stopped["state"] == "stopped"
    k_stop = int(stopped["k"])
    st = _post(twin, "/api/estop")  # the main port's e-stop, after a stop: applied, answered
    assert st["state"] == "safe"

    # The database never took the run: its count is in the status, and it is the truth.
    def last_run() -> dict[str, Any] | None:
        rec = _status(twin).get("recorder") or {}
        lr = rec.get("last_run")
        return lr if isinstance(lr, dict) else None

    assert wait_until(lambda: last_run() is not None, 20.0), _status(twin).get("recorder")
    lr = last_run()
    assert lr is not None and lr["stored"] is False and lr["db_run_id"] is None
    assert lr["samples_lost"] == k_stop - k_start, (lr, k_start, k_stop)
    assert _status(twin)["loop"]["process"]["restarts"] == 0

    # The disk comes back after the run: the run is stored then, with its count.
    _fsize(pid, resource.RLIM_INFINITY)
    assert wait_until(lambda: (last_run() or {}).get("stored") is True, 20.0), last_run()
    lr = last_run()
    assert lr is not None and lr["db_run_id"] is not None
    run = _run_db_view(twin, int(lr["db_run_id"]))
    assert run["ended"] == "stopped" and run["incomplete"] is True
    assert "EFBIG" in run["incomplete_reason"]
    assert run["ticks"] == 0 and run["samples_dropped"] == k_stop - k_start
    assert run["label"] == "on a full disk"

    # A second run on the unwritable file, and the file comes back mid-run: the run's row is
    # created then, with the ticks lost before, and the rest of the run is recorded.
    _post(twin, "/api/reset")
    _fsize(pid, 0)
    started = _post(twin, "/api/start", {"label": "the disk comes back"})
    assert started.get("db_run_id") is None
    k_start = int(started["k"])
    assert wait_until(lambda: _status(twin)["k"] > k_start + 200, 20.0)
    _fsize(pid, resource.RLIM_INFINITY)

    def db_id() -> int | None:
        run = (_status(twin).get("recorder") or {}).get("run") or {}
        rid = run.get("db_run_id")
        return None if rid is None else int(rid)

    assert wait_until(lambda: db_id() is not None, 20.0), _status(twin).get("recorder")
    rid = db_id()
    assert rid is not None
    assert wait_until(lambda: _status(twin)["k"] > k_start + 400, 20.0)
    k_stop = int(_post(twin, "/api/stop")["k"])
    assert wait_until(lambda: _run_db_view(twin, rid)["ended"] == "stopped", 20.0)
    run = _run_db_view(twin, rid)
    # The reason is the first cause: the write error, or on a loaded machine a deadline the
    # loop skipped before it (that run is incomplete for both; the losses are counted below).
    reason = run["incomplete_reason"]
    assert run["incomplete"] is True
    assert "write error" in reason or (run["ticks_skipped"] > 0 and "skipped deadlines" in reason)
    assert run["label"] == "the disk comes back"  # given at start, written with the late row
    assert 0 < run["samples_dropped"] and 0 < run["ticks"]
    assert run["ticks"] + run["samples_dropped"] == k_stop - k_start, run
    assert run["k_last"] == k_stop - 1


def test_write_errors_mid_run_are_counted_as_they_grow(twin: LiveServer) -> None:
    pid = _loop_pid(twin)
    k_start = int(_post(twin, "/api/start")["k"])

    def run_status() -> dict[str, Any]:
        return dict((_status(twin).get("recorder") or {}).get("run") or {})

    def recorded() -> dict[str, Any]:
        runs = httpx.get(twin.base_url + "/api/runs", timeout=10.0).json()["runs"]
        return dict(runs[0]) if runs else {}

    assert wait_until(lambda: recorded().get("ticks", 0) > 100, 20.0)
    rid = int(recorded()["id"])
    _fsize(pid, 0)
    assert wait_until(lambda: _lost_in(_recording_alarm(_status(twin))) > 0, 20.0)
    first = _lost_in(_recording_alarm(_status(twin)))
    # The alarm follows the losses (it froze at its first count before): 200 ticks later it
    # says at least 150 more.
    assert wait_until(lambda: _lost_in(_recording_alarm(_status(twin))) > first + 150, 20.0), (
        _recording_alarm(_status(twin))
    )
    assert run_status()["samples_lost"] >= first + 150
    alarms = [a for a in _status(twin)["alarms"] if a["source"] == "recording"]
    assert len(alarms) == 1  # one alarm, updated in place
    # Commands meanwhile: answered (a gain change goes through the same channel as stop).
    assert _post(twin, "/api/load", {"mass_kg": 1.0})["k"] > k_start

    _fsize(pid, resource.RLIM_INFINITY)
    assert wait_until(lambda: run_status().get("stored") is True, 20.0), run_status()
    assert wait_until(lambda: "recording again" in str(_recording_alarm(_status(twin))), 20.0)
    k_stop = int(_post(twin, "/api/stop")["k"])
    assert wait_until(lambda: _run_db_view(twin, rid)["ended"] == "stopped", 20.0)
    run = _run_db_view(twin, rid)
    # The reason is the first cause: the write error, or on a loaded machine a deadline the
    # loop skipped before it (that run is incomplete for both; the losses are counted below).
    reason = run["incomplete_reason"]
    assert run["incomplete"] is True
    assert "write error" in reason or (run["ticks_skipped"] > 0 and "skipped deadlines" in reason)
    truth = (k_stop - k_start) - run["ticks"]  # the ticks of the run the file does not hold
    assert abs(run["samples_dropped"] - truth) <= FRAME_TICKS, (run["samples_dropped"], truth)
    assert run["samples_dropped"] > first + 150


def test_a_stopped_loop_process_leaves_a_flagged_hole(twin: LiveServer) -> None:
    pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    pid = _loop_pid(twin)
    k_start = int(_post(twin, "/api/start")["k"])
    assert wait_until(lambda: _status(twin)["k"] > k_start + 200, 20.0)
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(2.0)  # the fault itself (the loop process stopped for 2 s), not a wait
    finally:
        os.kill(pid, signal.SIGCONT)
    k_cont = _status(twin)["k"]
    assert wait_until(lambda: _status(twin)["k"] > k_cont + 200, 20.0)
    stopped = _post(twin, "/api/stop")
    k_stop = int(stopped["k"])
    assert wait_until(lambda: httpx.get(twin.base_url + "/api/runs").json()["runs"], 20.0)
    rid = int(httpx.get(twin.base_url + "/api/runs").json()["runs"][0]["id"])
    assert wait_until(lambda: _run_db_view(twin, rid)["ended"] == "stopped", 20.0)
    run = _run_db_view(twin, rid)

    assert run["ticks"] == k_stop - k_start and run["samples_dropped"] == 0  # nothing lost...
    assert run["incomplete"] is True  # ... but the run's time has a hole, and says so
    assert "skipped" in run["incomplete_reason"]
    assert run["ticks_skipped"] >= 300  # 2 s stopped: ~400 deadlines
    wall_ticks = _wall_s(run) / Ts
    # Within a few ticks of wall time / Ts - recorded (the start and stop stamps are the
    # recorder's, a hub frame after the loop's).
    assert abs(run["ticks_skipped"] - (wall_ticks - run["ticks"])) <= FRAME_TICKS, (
        run["ticks_skipped"],
        wall_ticks - run["ticks"],
    )
    listed = httpx.get(twin.base_url + "/api/runs").json()["runs"][0]
    assert listed["ticks_skipped"] == run["ticks_skipped"]

    # The exports' metadata carry it.
    r = httpx.get(f"{twin.base_url}/api/runs/{rid}/export?format=parquet", timeout=60.0)
    assert r.status_code == 200, r.text
    meta = json.loads(pq.read_schema(io.BytesIO(r.content)).metadata[b"pam_control.run"])
    assert meta["ticks_skipped"] == run["ticks_skipped"]
    assert meta["incomplete"] is True and meta["samples_dropped"] == 0


def _wall_s(run: dict[str, Any]) -> float:
    from datetime import datetime

    def parse(s: str) -> float:
        return datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()

    return parse(run["stopped_at"]) - parse(run["started_at"])
