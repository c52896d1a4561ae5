"""``pam_control.client``: a short run driven from a script against a real server on 127.0.0.1.

Set a preset, start, stream samples into numpy, a load step, stop, then fetch the run and its
samples; what was streamed must be what was recorded, bit for bit. Errors come back as
``ClientError`` with the server's message.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pandas as pd
import pytest

from pam_control.client import Client, ClientError
from pam_control.loop import TRACE_COLUMNS


def _wait_recorded(c: Client, run_id: int, ticks: int) -> dict[str, Any]:
    deadline = time.monotonic() + 30.0  # the writer commits within 100 ms; a bound, not a timing
    while True:
        run = c.run(run_id)
        if (run["ended"] == "stopped" and run["ticks"] == ticks) or time.monotonic() > deadline:
            return run
        time.sleep(0.05)


def test_a_scripted_run(live_server_factory: Any) -> None:
    srv = live_server_factory("--plant", "twin", "--token", "s3cret-token")
    with Client(srv.base_url, token="s3cret-token") as c:
        assert c.set_controller(preset="hardware")["preset"] == "hardware"
        c.set_reference(kind="pure_sine", amplitude_deg=10.0, freq_hz=0.5)
        k0 = c.start()["k"]
        events: list[dict[str, Any]] = []
        first = c.stream(1.0, events=events)
        kl = c.load(2.0)["k"]
        second = c.stream(1.0, events=events)
        k1 = c.stop()["k"]
        assert c.status()["state"] == "stopped"

        for part in (first, second):
            assert list(part) == list(TRACE_COLUMNS)
            assert len(part["k"]) == 200  # 1 s of ticks at Ts = 5 ms, counted in ticks
            assert np.all(np.diff(part["k"]) == 1)
            assert part["k"].dtype == np.int64 and part["theta"].dtype == np.float64
        assert any(e.get("kind") == "load" and e.get("k") == kl for e in events)

        run_id = c.runs()[0]["id"]
        run = _wait_recorded(c, run_id, k1 - k0)
        assert (run["k_first"], run["ticks"], run["ended"]) == (k0, k1 - k0, "stopped")
        assert run["controller"]["type"] == "asmc_hw"
        assert [(e["kind"], e["k"]) for e in run["events"] if e["kind"] == "load"] == [("load", kl)]

        s = c.samples(run_id)
        assert s.Ts == 0.005
        np.testing.assert_array_equal(s["k"], np.arange(k0, k1))
        assert np.flatnonzero(np.diff(s["load_kg"])).tolist() == [kl - k0 - 1]
        # what the stream delivered during the run is what the database holds, bit for bit
        for part in (first, second):
            inside = (part["k"] >= k0) & (part["k"] < k1)
            idx = part["k"][inside] - k0
            for col in TRACE_COLUMNS:
                np.testing.assert_array_equal(part[col][inside], s[col][idx], err_msg=col)
        df = s.to_pandas()
        assert isinstance(df, pd.DataFrame)
        assert len(df) == k1 - k0 and df.index[0] == k0
        assert list(df.columns) == list(TRACE_COLUMNS[1:])

        part = c.samples(run_id, columns=("theta",), step=10)
        assert list(part) == ["k", "theta"]
        np.testing.assert_array_equal(part["theta"], s["theta"][::10])

        with pytest.raises(ClientError, match="mass_kg") as exc:
            c.load(-1.0)
        assert exc.value.status == 422
        with pytest.raises(ClientError, match="run 999999 not found") as exc:
            c.run(999_999)
        assert exc.value.status == 404
        bad = {"controller": {"preset": "hardware"}, "duration_s": 1.0, "events": [{"t": 3.0}]}
        with pytest.raises(ClientError, match=r"events\[0\]") as exc:
            c.experiment({**bad, "reference": {"kind": "pure_sine"}})
        assert exc.value.status == 422
        with pytest.raises(ValueError, match="either preset or a controller body"):
            c.set_controller({"type": "smc"}, preset="hardware")

    with Client(srv.base_url) as anon, pytest.raises(ClientError) as exc:
        anon.status()
    assert exc.value.status == 401


def test_the_client_drives_a_10_s_experiment(live_server_factory: Any) -> None:
    """Acceptance 3 of issue 14: a 10 s experiment from a script -- a 5 kg load at t = 5 s and a
    gain change at t = 8 s -- lands at run ticks 1000 and 1600 and is recorded whole."""
    srv = live_server_factory("--plant", "twin")
    body = {
        "name": "client-10s",
        "controller": {"preset": "hardware"},
        "reference": {"kind": "pure_sine", "amplitude_deg": 15.0, "freq_hz": 0.2},
        "duration_s": 10.0,
        "events": [{"t": 5.0, "load": {"mass_kg": 5.0}}, {"t": 8.0, "controller": {"lam": 10.0}}],
    }
    with Client(srv.base_url) as c:
        rep = c.experiment(body)
        k0 = rep["k_start"]
        assert [e["k"] for e in rep["events"]] == [1000, 1600]
        events: list[dict[str, Any]] = []
        part = c.stream(10.2, events=events)  # the whole run, tick by tick, into numpy
        deadline = time.monotonic() + 60.0  # a bound on waiting for the end, not a timing
        while c.request("GET", "/api/experiments/current")["experiment"]["state"] == "running":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        got = [(e["kind"], e["k"] - k0) for e in events if e.get("kind") in ("load", "controller")]
        # the preset at run tick 0, then the schedule at exactly its ticks; then, at the run's
        # end (tick 2000), the experiment puts back the controller and the load it changed
        assert got[:3] == [("controller", 0), ("load", 1000), ("controller", 1600)]
        assert set(got[3:]) <= {("controller", 2000), ("load", 2000)}, got
        run_id = c.runs()[0]["id"]
        run = _wait_recorded_end(c, run_id)
        assert run["ticks"] == 2000 and run["k_first"] == k0
        s = c.samples(run_id)
        np.testing.assert_array_equal(s["k"], np.arange(k0, k0 + 2000))
        assert np.flatnonzero(np.diff(s["load_kg"])).tolist() == [999]  # 5 kg from run tick 1000
        inside = (part["k"] >= k0) & (part["k"] < k0 + 2000)
        np.testing.assert_array_equal(part["theta"][inside], s["theta"][part["k"][inside] - k0])


def _wait_recorded_end(c: Client, run_id: int) -> dict[str, Any]:
    deadline = time.monotonic() + 30.0  # a bound, not a timing
    while True:
        run = c.run(run_id)
        if run["ended"] not in (None, "recording") or time.monotonic() > deadline:
            return run
        time.sleep(0.05)
