"""An experiment file run live on a real server (uvicorn on 127.0.0.1, the twin, the loop in its
own process) three times in a row, and offline through the same tick function.

The point is the live path, so this waits for real runs (3 x 8.5 s); every assertion is on
ticks and angles, none on a time. The events are at 5.000 s and 8.000 s as in
examples/load-and-gain.toml; the duration is cut from 10 s to 8.5 s (the last event plus 0.5 s)
to keep the test short.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pam_control.cli import main as cli_main
from pam_control.experiments import make_plant
from pam_control.scenario import Experiment, run_offline

if TYPE_CHECKING:
    from conftest import LiveServer

FILE = """\
name = "load-and-gain-short"
duration_s = 8.5
plant = "twin"
start_ramp_s = 1.0

[controller]
preset = "hardware"

[reference]
kind = "pure_sine"
amplitude_deg = 20.0
freq_hz = 0.1

[[events]]
t = 5.0
load = { mass_kg = 5.0 }

[[events]]
t = 8.0
controller = { lam = 10.0 }
"""

#: The twin's potentiometer noise (deg, TwinParams.noise_std_deg).
NOISE_DEG = 0.05


def _ok(r: Any) -> Any:
    assert r.status_code == 200, r.text
    return r.json()


def test_an_experiment_file_live_three_times_lands_on_the_same_ticks_as_offline(
    live_server_factory: Callable[..., LiveServer], tmp_path: Path
) -> None:
    path = tmp_path / "exp.toml"
    path.write_text(FILE)
    srv = live_server_factory("--plant", "twin")
    runs = []
    with srv.client() as c:
        for i in range(3):
            _ok(c.post("/api/reset"))  # the twin back at rest (and its noise reseeded)
            out = tmp_path / f"live-{i}.json"
            code = cli_main(["experiment", str(path), "--server", srv.base_url, "--json", str(out)])
            assert code == 0, srv.log()[-2000:]
            live = json.loads(out.read_text())["live"]
            assert live["ended"] == "done" and live["n_ticks"] == 1700
            run = _ok(c.get(f"/api/runs/{live['db_run_id']}"))
            k0 = run["k_first"]
            assert k0 == live["k_start"] and run["ticks"] == 1700
            ticks = [
                (e["kind"], e["k"] - k0, e["t"])
                for e in run["events"]
                if e["kind"] in ("load", "controller")
            ]
            assert ticks == [("load", 1000, 5.0), ("controller", 1600, 8.0)], ticks
            assert run["settings"]["experiment"]["name"] == "load-and-gain-short"
            cols = _ok(
                c.get(
                    f"/api/runs/{run['id']}/samples",
                    params={"limit": 2000, "columns": "k,t,theta,load_kg"},
                )
            )
            assert cols["t"][0] == 0.0 and cols["k"][0] == k0
            runs.append((ticks, np.array(cols["theta"], float), np.array(cols["load_kg"], float)))

    exp = Experiment.from_toml(path)
    tr, applied = run_offline(exp, make_plant("twin", seed=0))
    assert [(a["kind"], a["k"]) for a in applied] == [("load", 1000), ("controller", 1600)]
    for ticks, theta, load in runs:
        assert [(kind, k) for kind, k, _t in ticks] == [(a["kind"], a["k"]) for a in applied]
        assert np.array_equal(load, tr.load_kg)
        diff = theta - tr.theta
        # Live and offline differ only by the noise the loop read: the idle ticks between the
        # reset (which reseeds the twin's noise) and the start draw from the noise stream, so
        # the live run reads it shifted by that many ticks, and the law answers to it. With no
        # idle tick the two are equal bit for bit (tests/test_run_time.py). Bound: 6 sigma of
        # the difference of two readings (sqrt(2) * 0.05 deg) on any tick, 2 sigma rms.
        # Measured: max 0.337 deg (4 steps of the 12-bit potentiometer), rms 0.080-0.083 deg.
        assert np.max(np.abs(diff)) < 6 * np.sqrt(2) * NOISE_DEG, np.max(np.abs(diff))
        assert np.sqrt(np.mean(diff**2)) < 2 * np.sqrt(2) * NOISE_DEG
        print(
            f"live vs offline theta: max |d| {np.max(np.abs(diff)):.4f} deg, "
            f"rms {np.sqrt(np.mean(diff**2)):.4f} deg"
        )
