"""``GET /api/runs/{id}/frequency-response`` on a real ``pam-control serve`` (the twin, recording).

A chirp is followed for some seconds in real time, then the reference changes and the run
stops; the reply must equal :func:`pam_control.freqresp.run_response` computed here on the run's
trace CSV (``/api/runs/{id}/samples.csv``, the other path out of the database) cut at the
reference change, and the model's curve :func:`~pam_control.freqresp.model_response` of the
run's recorded model. A non-chirp run, a too-short chirp and a missing run are refused by name.
Waiting for the loop to run is inherent in a 200 Hz loop; every wait is on a condition.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import LiveServer, wait_until

from pam_control import freqresp
from pam_control.model import ArxModel
from pam_control.references import Reference
from pam_control.simulate import Trace

TS = 0.005
CHIRP = {
    "kind": "chirp",
    "amplitude_deg": 10.0,
    "freq_hz": 0.2,
    "offset_deg": 0.0,
    "freq_end_hz": 2.0,
    "chirp_duration_s": 12.0,
}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    db: Path = tmp_path_factory.mktemp("freqresp") / "runs.db"
    srv = LiveServer(args=["--plant", "twin"], env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()
    if srv.log_path is not None:
        srv.log_path.unlink(missing_ok=True)


def call(srv: LiveServer, method: str, path: str, body: Any = None) -> httpx.Response:
    return httpx.request(method, srv.base_url + path, json=body, timeout=30.0)


def ok(srv: LiveServer, method: str, path: str, body: Any = None) -> Any:
    r = call(srv, method, path, body)
    assert r.status_code == 200, (path, r.status_code, r.text)
    return r.json()


def wait_k(srv: LiveServer, k: int) -> None:
    assert wait_until(lambda: ok(srv, "GET", "/api/status")["k"] >= k, 120.0), f"k {k} not reached"


def newest_ended(srv: LiveServer) -> dict[str, Any]:
    """The newest run once the recorder has written its end."""
    assert wait_until(lambda: ok(srv, "GET", "/api/runs?limit=1")["runs"][0]["ended"] is not None)
    return dict(ok(srv, "GET", "/api/runs?limit=1")["runs"][0])


def record(srv: LiveServer, reference: dict[str, Any], ticks: int) -> dict[str, Any]:
    """Set the reference, start, run ``ticks`` ticks, stop; the recorded run once it has ended."""
    ok(srv, "PUT", "/api/reference", reference)
    k0 = ok(srv, "POST", "/api/start")["k"]
    wait_k(srv, k0 + ticks)
    ok(srv, "POST", "/api/stop")
    run = newest_ended(srv)
    assert run["k_first"] == k0
    return run


def test_chirp_run_reply_equals_the_estimate_on_its_samples(server: LiveServer) -> None:
    ok(server, "PUT", "/api/reference", CHIRP)
    k0 = ok(server, "POST", "/api/start")["k"]
    wait_k(server, k0 + round(16.0 / TS))  # the sweep, then 4 s at the end frequency
    k_change = ok(server, "PUT", "/api/reference", {**CHIRP, "kind": "pure_sine"})["k"]
    wait_k(server, k_change + 100)
    ok(server, "POST", "/api/stop")
    run = newest_ended(server)
    rid = run["id"]

    got = ok(server, "GET", f"/api/runs/{rid}/frequency-response")
    csv = httpx.get(f"{server.base_url}/api/runs/{rid}/samples.csv", timeout=30).text
    tr = Trace.from_csv(io.StringIO(csv))
    assert tr.k[0] == k0 == got["k_first"]
    n = k_change - k0  # the chirp ends at the reference change
    ref = Reference(**run["reference"])
    want = freqresp.run_response(tr.columns, TS, ref, n=n)
    assert got["kind"] == "chirp" and got["method"] == "etfe"
    assert got["n"] == n and got["k_last"] == k_change - 1
    assert got["reference"] == ref.to_dict() == {**CHIRP, "step_time_s": 1.0}
    assert got["band_hz"] == pytest.approx(want.band_hz, abs=1e-12)
    assert got["taper_s"] == pytest.approx(want.taper_s, abs=1e-12)
    # the fade is the last 3.2 s of 16: the band reaches the end frequency before it
    assert got["band_hz"] == pytest.approx([0.2, 2.0])
    for name, fr in (("closed_loop", want.closed_loop), ("plant", want.plant)):
        d = fr.to_dict()
        for key in ("freq_hz", "magnitude_db", "phase_deg", "coherence"):
            np.testing.assert_allclose(got[name][key], d[key], rtol=1e-12, atol=1e-12)
    df = 1.0 / (n * TS)  # every DFT bin in 0.2-2 Hz, about 0.06 Hz apart
    assert len(got["plant"]["freq_hz"]) == math.floor(2.0 / df) - math.ceil(0.2 / df) + 1

    m = run["model"]
    model = ArxModel(a=tuple(m["a"]), b=tuple(m["b"]), Ts=m["Ts"])
    mr = freqresp.model_response(model, want.plant.freq_hz).to_dict()
    assert got["model"]["from"] == "run" and got["model"]["source"] == m["source"]
    np.testing.assert_allclose(got["model"]["magnitude_db"], mr["magnitude_db"], atol=1e-12)
    np.testing.assert_allclose(got["model"]["phase_deg"], mr["phase_deg"], atol=1e-12)

    # What the twin's loop did: it follows the slow end of the sweep, closely and coherently.
    cl = got["closed_loop"]
    f = np.asarray(cl["freq_hz"])
    low = f < 0.5
    print(
        f"\nrun {rid}: {n} ticks, {len(f)} frequencies {f[0]:.3f}-{f[-1]:.3f} Hz; closed loop "
        f"below 0.5 Hz {np.min(cl['magnitude_db'], where=low, initial=99):.2f}.."
        f"{np.max(cl['magnitude_db'], where=low, initial=-99):.2f} dB, coherence min "
        f"{np.min(np.asarray(cl['coherence'])[low]):.4f}; plant vs model at 1 Hz "
        f"{np.interp(1.0, f, got['plant']['magnitude_db']):.2f} / "
        f"{np.interp(1.0, f, got['model']['magnitude_db']):.2f} dB"
    )
    assert np.all(np.abs(np.asarray(cl["magnitude_db"])[low]) < 1.0)
    assert np.all(np.asarray(cl["coherence"])[low] > 0.9)


def test_refusals_name_the_run_and_the_reason(server: LiveServer) -> None:
    r = call(server, "GET", "/api/runs/999999/frequency-response")
    assert r.status_code == 404 and "run 999999 not found" in r.json()["detail"]

    sine = record(server, {**CHIRP, "kind": "pure_sine"}, 200)
    r = call(server, "GET", f"/api/runs/{sine['id']}/frequency-response")
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["detail"][0]["field"] == "run_id"
    assert f"run {sine['id']} followed a pure_sine reference" in body["message"]
    assert "needs a chirp" in body["message"]

    short = record(server, CHIRP, 60)  # 0.3 s: 3.3 Hz between frequencies
    r = call(server, "GET", f"/api/runs/{short['id']}/frequency-response")
    assert r.status_code == 422, r.text
    msg = r.json()["message"]
    assert f"run {short['id']} cannot give a frequency response" in msg
    assert "at least 8 are needed: record longer" in msg

    r = call(server, "GET", "/api/runs/0/frequency-response")
    assert r.status_code == 422  # the path's own bound: run id >= 1


def test_identification_run_gives_the_plant_at_the_multisine_bins(server: LiveServer) -> None:
    body = {"excitation": "multisine", "duration_s": 8.0, "amplitude_v": 0.3, "seed": 2}
    res = ok(server, "POST", "/api/identify", body)
    assert res["state"] == "done", res
    run = newest_ended(server)
    assert run["kind"] == "identify"
    got = ok(server, "GET", f"/api/runs/{run['id']}/frequency-response")
    assert got["kind"] == "open_loop" and got["closed_loop"] is None and got["reference"] is None

    detail = ok(server, "GET", f"/api/runs/{run['id']}")
    ol = {e.get("action"): e["k"] for e in detail["events"] if e["kind"] == "open_loop"}
    csv = httpx.get(f"{server.base_url}/api/runs/{run['id']}/samples.csv", timeout=30).text
    tr = Trace.from_csv(io.StringIO(csv))
    i0, i1 = (int(np.searchsorted(tr.k, ol[a])) for a in ("start", "end"))
    n = i1 - i0
    assert (got["n"], got["k_first"], got["k_last"]) == (n, ol["start"], ol["end"] - 1)
    taper = round(freqresp.TAPER_FRACTION * n) * TS
    want = freqresp.estimate(tr.u[i0:i1], tr.theta[i0:i1], TS, None, taper)
    keep = want.freq_hz <= 5.0
    # The multisine's own lines: the harmonics of 1/(8 s) in its 0.05-4 Hz band.
    f0 = 1.0 / (n * TS)
    harmonics = np.arange(math.ceil(0.05 / f0), math.floor(4.0 / f0) + 1) * f0
    np.testing.assert_allclose(got["plant"]["freq_hz"], harmonics, atol=1e-9)
    d = want.to_dict()
    for key in ("freq_hz", "magnitude_db", "phase_deg", "coherence"):
        np.testing.assert_allclose(got["plant"][key], np.asarray(d[key])[keep], atol=1e-12)
    assert got["model"] is not None and len(got["model"]["magnitude_db"]) == len(harmonics)
