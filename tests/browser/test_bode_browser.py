"""Browser test of the chirp fields and the Bode view (issue 15) on a live, recording twin.

In the page: the reference panel shows a chirp's end frequency and sweep time only for a chirp
(a step's time only for a step), checks them against the server's bounds like the other fields,
and sends them; Start and Stop run the chirp; the run's details offer Bode, and the two charts
must hold exactly the REST reply (``/api/runs/{id}/frequency-response``) and, independently,
:func:`pam_control.freqresp.run_response` on the run's trace CSV. Screenshot:
artifacts/dashboard-bode.png.
"""

from __future__ import annotations

import io
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest
from conftest import LiveServer
from test_browser import ARTIFACTS, Page, browser, dash, get, recording_twin

from pam_control import freqresp
from pam_control.model import ArxModel
from pam_control.references import Reference
from pam_control.simulate import Trace

__all__ = ["browser", "dash"]  # the fixtures, imported for pytest

TS = 0.005


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "bode-ui")


def visible(dash: Page, sel: str) -> bool:
    return bool(dash.page.is_visible(sel))


CHARTS_JS = """() => {
  const b = __pam.bode;
  const col = (c) => Array.from(c, (v) => (v === null || !Number.isFinite(v) ? null : v));
  return {runId: b.runId, reply: b.reply,
          charts: b.charts.map((u) => ({labels: u.series.map((s) => s.label),
                                        log: u.scales.x.distr, data: u.data.map(col)}))};
}"""


def test_chirp_fields_then_a_bode_plot_of_the_run(dash: Page, server: LiveServer) -> None:
    page = dash.page
    base = server.base_url
    # The kind's own fields: none for a sine, the step's time for a step, two for a chirp.
    dash.wait("() => document.getElementById('ref-kind').value === 'pure_sine'")
    assert not visible(dash, "#ref-step_time_s") and not visible(dash, "#ref-freq_end_hz")
    page.select_option("#ref-kind", "step")
    assert visible(dash, "#ref-step_time_s") and not visible(dash, "#ref-chirp_duration_s")
    page.select_option("#ref-kind", "chirp")
    assert not visible(dash, "#ref-step_time_s")
    assert visible(dash, "#ref-freq_end_hz") and visible(dash, "#ref-chirp_duration_s")

    # Checked in the page against the bounds from the server's schema, like the other fields.
    page.fill("#ref-amplitude_deg", "10")
    page.fill("#ref-freq_hz", "0.2")
    page.fill("#ref-offset_deg", "0")
    page.fill("#ref-freq_end_hz", "9")
    page.fill("#ref-chirp_duration_s", "0")
    assert "End frequency must be" in page.text_content("#err-freq_end_hz")
    assert "5" in page.text_content("#err-freq_end_hz")
    assert "Sweep time must be" in page.text_content("#err-chirp_duration_s")
    page.click("#btn-ref-apply")
    dash.wait("() => document.getElementById('ref-msg').textContent.startsWith('not sent')")
    assert get(base + "/api/reference")["kind"] == "pure_sine"  # nothing went out
    page.fill("#ref-freq_end_hz", "2")
    page.fill("#ref-chirp_duration_s", "12")
    assert page.text_content("#err-freq_end_hz") == ""
    page.click("#btn-ref-apply")
    dash.wait("() => document.getElementById('ref-msg').textContent.startsWith('applied')")
    ref = get(base + "/api/reference")
    want_ref = {"kind": "chirp", "amplitude_deg": 10.0, "freq_hz": 0.2, "offset_deg": 0.0}
    assert {k: ref[k] for k in want_ref} == want_ref
    assert (ref["freq_end_hz"], ref["chirp_duration_s"], ref["step_time_s"]) == (2.0, 12.0, 1.0)

    # Run it from the page: the sweep and 4 s at its end frequency, then stop.
    page.click("#btn-start")
    msg = dash.wait(
        "() => (document.getElementById('run-msg').textContent.match(/^start at k=(\\d+)/)"
        " || [])[1]"
    ).json_value()
    k0 = int(msg)
    dash.wait("(k) => __pam.ring && __pam.ring.lastK >= k", k0 + round(16.0 / TS))
    page.click("#btn-stop")
    dash.wait("() => document.getElementById('run-msg').textContent.startsWith('stop')")

    # the recorder writes the run's end within a frame or so
    dash.wait(
        "async (u) => (await (await fetch(u)).json()).runs[0].ended !== null",
        base + "/api/runs?limit=1",
    )
    run = dict(get(base + "/api/runs?limit=1")["runs"][0])
    rid = run["id"]
    assert run["k_first"] == k0 and run["reference"]["kind"] == "chirp"

    # The run's details offer Bode; pressing it draws magnitude and phase.
    page.get_by_role("button", name="Open runs", exact=True).click()
    dash.wait("(id) => document.querySelector(`.run-row[data-run='${id}']`) !== null", rid)
    page.get_by_role("button", name=f"Show details of run {rid}", exact=True).click()
    dash.wait("() => document.getElementById('btn-bode') !== null")
    page.click("#btn-bode")
    dash.wait("(id) => __pam.bode && __pam.bode.runId === id", rid)
    shown = dash.js(CHARTS_JS)

    rest = get(base + f"/api/runs/{rid}/frequency-response")
    assert shown["reply"] == rest
    mag, phase = shown["charts"]
    assert mag["log"] == 3 and phase["log"] == 3  # uPlot's log distribution on x
    assert mag["labels"][1:] == ["closed loop r→θ", "plant u→θ", "model plant"]
    for chart, key in ((mag, "magnitude_db"), (phase, "phase_deg")):
        x, cl, pl, mo = chart["data"]
        assert x == rest["plant"]["freq_hz"] == rest["closed_loop"]["freq_hz"]
        assert cl == rest["closed_loop"][key]
        assert pl == rest["plant"][key]
        assert mo == rest["model"][key]

    # Independently: the estimate on the run's CSV, and the recorded model's curve.
    with urllib.request.urlopen(f"{base}/api/runs/{rid}/samples.csv", timeout=30) as resp:
        tr = Trace.from_csv(io.StringIO(resp.read().decode()))
    want = freqresp.run_response(tr.columns, TS, Reference(**run["reference"]))
    m = run["model"]
    model = freqresp.model_response(
        ArxModel(a=tuple(m["a"]), b=tuple(m["b"]), Ts=m["Ts"]), want.plant.freq_hz
    )
    for chart, attr in ((mag, "magnitude_db"), (phase, "phase_deg")):
        x, cl, pl, mo = chart["data"]
        np.testing.assert_allclose(x, want.plant.freq_hz, rtol=0, atol=1e-12)
        np.testing.assert_allclose(cl, getattr(want.closed_loop, attr), rtol=0, atol=1e-9)
        np.testing.assert_allclose(pl, getattr(want.plant, attr), rtol=0, atol=1e-9)
        np.testing.assert_allclose(mo, getattr(model, attr), rtol=0, atol=1e-9)
    assert want.band_hz == pytest.approx((0.2, 2.0))
    assert want.n == run["ticks"]
    for where in ("#bode-msg", "#bode-info"):
        text = page.text_content(where)
        assert f"{len(want.plant.freq_hz)} frequencies, 0.20–2.00 Hz" in text
        assert f"{want.n} ticks" in text
    assert page.text_content("#h-bode") == f"Frequency response · run {rid} (chirp)"

    ARTIFACTS.mkdir(exist_ok=True)
    for sel in ("#bode-mag", "#bode-phase"):
        box = page.locator(sel).bounding_box()
        assert box and box["width"] > 600 and box["height"] > 200
    page.screenshot(path=str(ARTIFACTS / "dashboard-bode.png"))
    # Bode again closes the panel; the Close button too.
    page.click("#btn-bode")
    dash.wait("() => document.getElementById('bode').hidden")
    page.click("#btn-bode")
    dash.wait("() => !document.getElementById('bode').hidden")
    page.click("#btn-bode-close")
    dash.wait("() => document.getElementById('bode').hidden")
    assert dash.problems == []


def test_a_table_reference_shows_in_the_panel_and_is_kept_on_apply(
    dash: Page, server: LiveServer
) -> None:
    from test_browser import call

    page = dash.page
    pts = [[0.0, 0.0], [1.0, 8.0], [2.0, -4.0]]
    status, body = call("PUT", server.base_url + "/api/reference", {"kind": "table", "table": pts})
    assert status == 200, body
    dash.wait("() => document.getElementById('ref-kind').value === 'table'")
    page.get_by_role("button", name="Apply reference", exact=True).click()
    dash.wait("() => document.getElementById('ref-msg').textContent !== ''")
    assert page.inner_text("#ref-msg").startswith("applied"), page.inner_text("#ref-msg")
    errs = dash.js(
        "() => Array.from(document.querySelectorAll('#form-reference .err'), e => e.textContent)"
    )
    assert not any(errs), errs
    assert get(server.base_url + "/api/reference")["table"] == pts
    status, body = call("PUT", server.base_url + "/api/reference", {"kind": "pure_sine"})
    assert status == 200, body
