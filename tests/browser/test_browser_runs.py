"""Browser tests of the dashboard's runs drawer (web/js/runs.js) against a real recording server.

One ``pam-control serve`` (the twin at 200 Hz, recording to a temp database) for the module; a
few short runs are made over REST, then Debian's Chromium, driven by Playwright, checks that the
drawer lists them with the server's metrics, that its link downloads the run's trace CSV, that a
past run's θ and e are drawn on the charts aligned by run-relative tick (read from the charts'
own data, not from pixels), that two recorded runs can be compared, and that an identification
started from the page shows the fit with its ± and switches the controller's model -- or shows
the server's refusal. The browser, the page helper and the REST helpers are those of
``test_browser.py``.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import re
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import WAIT_MS, Page, browser, call, chart_series, dash, get, recording_twin

from pam_control.loop import TRACE_COLUMNS

__all__ = ["browser", "dash"]  # the fixtures, imported for pytest

TS = 0.005


# ------------------------------------------------------------------------------ the server
def wait_ticks(srv: LiveServer, n: int) -> int:
    """Block until the loop has run n more ticks (polls /api/status; a condition, not a delay)."""
    k0 = get(srv.base_url + "/api/status")["k"]
    deadline = time.monotonic() + WAIT_MS / 1000
    while time.monotonic() < deadline:
        k = get(srv.base_url + "/api/status")["k"]
        if k >= k0 + n:
            return int(k)
        time.sleep(0.02)
    raise AssertionError(f"the loop did not run {n} ticks")


def post(srv: LiveServer, path: str, body: Any = None) -> Any:
    status, data = call("POST", srv.base_url + path, body)
    assert status == 200, (path, status, data)
    return data


def record_run(srv: LiveServer, ticks: int, mid: tuple[str, str, Any] | None = None) -> int:
    """Start, run about `ticks` ticks (with one change half-way), stop; the run's database id."""
    post(srv, "/api/start")
    wait_ticks(srv, ticks // 2)
    if mid is not None:
        method, path, body = mid
        status, data = call(method, srv.base_url + path, body)
        assert status == 200, data
    wait_ticks(srv, ticks - ticks // 2)
    post(srv, "/api/stop")
    return int(newest_run(srv, lambda r: r["ended"] == "stopped")["id"])


def newest_run(srv: LiveServer, ok: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    """The newest recorded run once it satisfies ``ok`` (the recorder follows within a frame)."""
    deadline = time.monotonic() + WAIT_MS / 1000
    while time.monotonic() < deadline:
        runs = get(srv.base_url + "/api/runs?limit=1")["runs"]
        if runs and ok(runs[0]):
            return dict(runs[0])
        time.sleep(0.02)
    raise AssertionError("the newest run never got into the expected state")


def run_csv(srv: LiveServer, run_id: int) -> list[list[str]]:
    """The run's trace CSV as the server exports it."""
    url = srv.base_url + f"/api/runs/{run_id}/samples.csv"
    with urllib.request.urlopen(url, timeout=10) as resp:
        return list(csv.reader(io.StringIO(resp.read().decode())))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "runs-ui")


@pytest.fixture(scope="module")
def runs(server: LiveServer) -> dict[str, int]:
    """Two finished runs: A with a load step half-way, B with a controller change half-way."""
    a = record_run(server, 600, ("POST", "/api/load", {"mass_kg": 2.0}))
    post(server, "/api/load", {"mass_kg": 0.0})
    b = record_run(server, 500, ("PATCH", "/api/controller", {"lam": 15.0}))
    status, body = call("PUT", server.base_url + "/api/controller", {"preset": "hardware"})
    assert status == 200, body
    return {"a": a, "b": b}


def open_drawer(dash: Page, newest: int) -> None:
    dash.page.get_by_role("button", name="Open runs", exact=True).click()
    dash.wait("(id) => document.querySelector(`.run-row[data-run='${id}']`) !== null", newest)


def samples(srv: LiveServer, run_id: int) -> dict[str, list[Any]]:
    return get(srv.base_url + f"/api/runs/{run_id}/samples?limit=100000&columns=theta,e")


def chart_overlay(dash: Page, chart: int) -> dict[str, Any]:
    """x (s), and the overlay series, as the chart holds them now."""
    return dash.js(
        "(i) => { const u = __pam.charts.charts[i], last = u.data[u.data.length - 1];"
        " return {labels: u.series.map(s => s.label), x: Array.from(u.data[0]),"
        " ov: Array.from(last, v => v === v ? v : null)}; }",
        chart,
    )


def expected_overlay(
    ks: list[int], anchor: int, rec: dict[str, list[Any]], col: str
) -> list[float | None]:
    """The recorded value at the same number of ticks into the recorded run, else None."""
    k0 = rec["k"][0]
    by_rel = {k - k0: v for k, v in zip(rec["k"], rec[col], strict=True)}
    return [by_rel.get(k - anchor) if k >= anchor else None for k in ks]


# ------------------------------------------------------------------------------ tests
def test_drawer_lists_runs_with_their_metrics_and_fits_1280x800(
    dash: Page, server: LiveServer, runs: dict[str, int]
) -> None:
    page = dash.page
    open_drawer(dash, runs["b"])
    listed = get(server.base_url + "/api/runs?limit=30")["runs"]
    ids = dash.js("() => Array.from(document.querySelectorAll('.run-row'), r => +r.dataset.run)")
    assert ids == [r["id"] for r in listed] and ids == sorted(ids, reverse=True)  # newest first
    for r in listed:
        row = page.locator(f".run-row[data-run='{r['id']}']")
        text = row.inner_text()
        assert f"#{r['id']}" in text and r["ended"] in text
        if r["kind"] == "control":  # the server's whole-run metrics, to the digits shown
            assert f"RMSE {r['rmse_deg']:.3f}°" in text, text
            assert f"max|e| {r['max_abs_e_deg']:.3f}°" in text, text
    # Details: the server's per-segment metrics between events (A has its load step).
    detail = get(server.base_url + f"/api/runs/{runs['a']}")
    page.get_by_role("button", name=f"Show details of run {runs['a']}", exact=True).click()
    dash.wait("() => !document.getElementById('run-detail').hidden")
    rows = dash.js(
        "() => Array.from(document.querySelectorAll('.seg-table tbody tr'),"
        " tr => Array.from(tr.cells, c => c.textContent))"
    )
    segs = detail["segments"]
    assert len(rows) == len(segs) >= 2
    for row, s in zip(rows, segs, strict=True):
        assert row[1] == ", ".join(s["opened_by"])
        assert row[2] == f"{s['rmse_deg']:.3f}" and row[3] == f"{s['max_abs_e_deg']:.3f}"
    assert "load" in rows[1][1]
    # and the step metrics stored with the run: A's load step, its recovery as the server has it
    steps = dash.js(
        "() => Array.from(document.querySelectorAll('.steps-table tbody tr'),"
        " tr => [tr.dataset.kind, Number(tr.dataset.k), Array.from(tr.cells, c => c.textContent)])"
    )
    stored = [s for s in detail["step_metrics"] if s["kind"] == "load"]
    assert stored and [s[:2] for s in steps if s[0] == "load"] == [["load", stored[0]["k"]]]
    cells = next(s[2] for s in steps if s[0] == "load")
    rec = stored[0]["recovery_time_s"]
    assert cells[5].startswith("never" if rec is None else f"{rec:.3f}"), cells
    assert cells[6] == f"{stored[0]['peak_dev_deg']:.2f}" and cells[1] == "load 0.0→2.0 kg"
    # At 1280 x 800 the page does not scroll: the charts are on screen and not covered by the
    # drawer, the drawer's head is on screen, and the drawer is the one area that scrolls (issue
    # 23: it nested three), so what is below its fold is reached by scrolling it; every control
    # is labelled.
    size = dash.js(
        "() => { const d = document.documentElement, r = document.getElementById('runs-drawer');"
        " return [d.scrollWidth, d.scrollHeight, r.scrollHeight, r.clientHeight,"
        " r.getBoundingClientRect().left]; }"
    )
    assert size[0] <= 1280 and size[1] <= 800, size
    scrollers = dash.js(
        "() => [document.getElementById('runs-drawer'),"
        " ...document.querySelectorAll('#runs-drawer *')]"
        ".filter(e => ['auto', 'scroll'].includes(getComputedStyle(e).overflowY)).map(e => e.id)"
    )
    assert scrollers == ["runs-drawer"], scrollers
    for i in range(5):
        box = page.locator(".chart").nth(i).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 801, (i, box)
        assert box["x"] + box["width"] <= size[4] + 1, (i, box)
    for name in ("Refresh runs", "Close runs", "E-STOP"):
        box = page.get_by_role("button", name=name, exact=True).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, (name, box)
    ident = page.get_by_role("button", name="Run identification", exact=True)
    ident.scroll_into_view_if_needed()
    box = ident.bounding_box()
    assert box is not None and 0 <= box["y"] and box["y"] + box["height"] <= 800, box
    for label in ("Excitation", "Duration (s)", "Amplitude (V)"):
        assert page.get_by_label(label, exact=True).count() == 1, label
    # The control panel under the drawer is out of the keyboard's reach while covered.
    assert dash.js("() => document.querySelector('.panel').inert") is True
    page.keyboard.press("Escape")
    dash.wait("() => document.getElementById('runs-drawer').hidden")
    assert dash.js("() => document.querySelector('.panel').inert") is False
    assert dash.problems == []


def test_download_link_returns_the_runs_trace_csv(
    dash: Page, server: LiveServer, runs: dict[str, int]
) -> None:
    page = dash.page
    open_drawer(dash, runs["b"])
    with page.expect_download() as info:
        page.get_by_role("link", name=f"Download CSV of run {runs['a']}", exact=True).click()
    assert info.value.suggested_filename == f"run-{runs['a']}.csv"
    text = Path(info.value.path()).read_text()
    rows = list(csv.reader(io.StringIO(text)))
    assert rows == run_csv(server, runs["a"])  # the server's export, byte for byte as parsed
    assert rows[0] == list(TRACE_COLUMNS)
    run = get(server.base_url + f"/api/runs/{runs['a']}")
    ks = [int(r[0]) for r in rows[1:]]
    assert len(ks) == run["ticks"] and ks[0] == run["k_first"] and ks[-1] == run["k_last"]
    assert all(b - a == 1 for a, b in itertools.pairwise(ks))
    for r in rows[1:]:
        # t is run time: 0 at the run's first tick
        assert float(r[1]) == pytest.approx((int(r[0]) - run["k_first"]) * TS)
        assert float(r[4]) == pytest.approx(float(r[2]) - float(r[3]), abs=1e-9)  # e = r - θ
    assert dash.problems == []


def test_overlay_of_a_past_run_on_the_live_view(
    dash: Page, server: LiveServer, runs: dict[str, int]
) -> None:
    page = dash.page
    rec = samples(server, runs["a"])
    post(server, "/api/start")
    try:
        live_run = newest_run(
            server, lambda r: r["recording"] and r["k_first"] is not None and r["id"] > runs["b"]
        )
        anchor = live_run["k_first"]
        open_drawer(dash, live_run["id"])
        page.get_by_role(
            "button", name=f"Overlay run {runs['a']} on the charts", exact=True
        ).click()
        dash.wait("(id) => __pam.runs.overlay && __pam.runs.overlay.id === id", runs["a"])
        # The page aligns at the live run's first tick (from its start event or the list).
        assert dash.js("() => __pam.runs.liveAnchorK") == anchor
        # Wait until the live run has run past the whole recorded run, and it is in view.
        dash.wait("(k) => __pam.ring.lastK > k", anchor + len(rec["k"]) + 100)
        for chart, col, name in ((0, "theta", "θ"), (1, "e", "e")):
            got = chart_overlay(dash, chart)
            assert got["labels"][-1] == f"{name} run {runs['a']} (deg)"
            ks = [round(x / TS) for x in got["x"]]
            want = expected_overlay(ks, anchor, rec, col)
            assert got["ov"] == want
            assert sum(v is not None for v in want) == len(rec["k"])  # the whole run, once
        dash.shot("dashboard-runs-overlay.png")
        page.get_by_role("button", name="Remove overlay", exact=True).click()
        dash.wait("() => __pam.charts.charts[0].series.length === 3")
        # Without an overlay the charts are as they were: no extra series to draw.
        assert dash.js("() => __pam.charts.charts.map(u => u.series.length)") == [3, 2, 2, 3, 4]
    finally:
        post(server, "/api/stop")
    assert dash.problems == []


def test_two_recorded_runs_compared_on_the_charts(
    dash: Page, server: LiveServer, runs: dict[str, int]
) -> None:
    page = dash.page
    a, b = runs["a"], runs["b"]
    rec_a = samples(server, a)
    rec_b = samples(server, b)
    open_drawer(dash, b)
    page.get_by_role("button", name=f"View run {a} on the charts", exact=True).click()
    dash.wait(
        "(id) => __pam.state.frozen && __pam.state.frozen.run && __pam.state.frozen.run.id === id",
        a,
    )
    assert page.locator("#view-state").inner_text() == f"RUN {a}"
    page.get_by_role("button", name=f"Overlay run {b} on the charts", exact=True).click()
    dash.wait("() => __pam.charts.charts[0].data.length === 4")
    dash.wait("() => !__pam.state.viewDirty")
    # The charts hold run A's samples, and run B's θ and e tick for tick from A's start; the x
    # axis is run A's own time, (k - k_first)·Ts (issue 23).
    got = chart_overlay(dash, 0)
    k_first = get(server.base_url + f"/api/runs/{a}")["k_first"]
    ks = [k_first + round(x / TS) for x in got["x"]]
    assert ks == rec_a["k"]
    assert dash.js("() => Array.from(__pam.charts.charts[0].data[2])") == rec_a["theta"]
    assert got["ov"] == expected_overlay(ks, rec_a["k"][0], rec_b, "theta")
    assert chart_overlay(dash, 1)["ov"] == expected_overlay(ks, rec_a["k"][0], rec_b, "e")
    # The whole of run A is in view, with its own event markers (its load step).
    lo, hi = dash.js("() => __pam.charts.xRange()")
    assert lo == pytest.approx((rec_a["k"][0] - k_first) * TS)
    assert hi == pytest.approx((rec_a["k"][-1] - k_first) * TS)
    kinds = dash.js("() => __pam.state.frozen.events.map(e => e.kind)")
    assert "load" in kinds
    # In-view metrics are run A's own.
    e = rec_a["e"]
    rmse = math.sqrt(sum(v * v for v in e) / len(e))
    dash.wait("(t) => document.getElementById('m-view-rmse').textContent === t", f"{rmse:.3f}")
    page.get_by_role("button", name=f"Show details of run {a}", exact=True).click()
    dash.wait("() => !document.getElementById('run-detail').hidden")
    dash.shot("dashboard-runs.png")
    page.get_by_role("button", name="Resume live", exact=True).click()
    assert page.locator("#view-state").inner_text() == "LIVE"
    assert dash.js("() => __pam.state.frozen") is None
    assert dash.problems == []


def test_identify_from_the_page_and_switch_the_model(
    dash: Page, server: LiveServer, runs: dict[str, int]
) -> None:
    page = dash.page
    open_drawer(dash, runs["b"])
    # With a run in progress the server refuses, and the page shows its words.
    post(server, "/api/start")
    try:
        page.get_by_label("Duration (s)", exact=True).fill("2")
        page.get_by_role("button", name="Run identification", exact=True).click()
        dash.wait("() => document.getElementById('ident-msg').classList.contains('bad')")
        status, body = call("POST", server.base_url + "/api/identify", {"duration_s": 2})
        assert status == 409
        assert page.locator("#ident-msg").inner_text() == body["message"]
    finally:
        post(server, "/api/stop")
    # Stopped: the experiment runs, is recorded, and its fit is shown with its ±.
    page.get_by_role("button", name="Run identification", exact=True).click()
    dash.wait("() => document.getElementById('ident-msg').textContent.startsWith('done:')")
    job = get(server.base_url + "/api/identify")
    assert job["state"] == "done"
    result = job["result"]
    dash.wait(
        "(id) => document.querySelector(`.run-row[data-run='${id}']`) !== null", result["run_id"]
    )
    assert "identify" in page.locator(f".run-row[data-run='{result['run_id']}']").inner_text()
    box = page.locator("#ident-result")
    fit_line = box.locator(".fit-line").inner_text()
    assert f"fit {result['fit']['fit_percent']:.1f} %" in fit_line
    check_plus_minus(fit_line, "K", result["fit"]["K"], result["fit"]["K_std"])
    cands = {c["name"]: c for c in result["models"]}
    assert box.locator(".cand").count() == len(cands)
    for name, c in cands.items():
        text = box.locator(f".cand[data-model='{name}']").inner_text()
        m = c["model"]
        for i, coef in enumerate(("a1", "a2")):
            check_plus_minus(text, coef, m["a"][i], (m.get("a_std") or [None, None])[i])
        for i, coef in enumerate(("b1", "b2")):
            check_plus_minus(text, coef, m["b"][i], (m.get("b_std") or [None, None])[i])
    assert result["recommended"] is not None  # the second-order model passes on the twin
    # Refused candidates first (the server's message, word for word; nothing changes), then
    # the recommended one is switched in: an event like any other.
    for name, c in sorted(cands.items(), key=lambda kv: kv[1]["valid"]):
        cand = box.locator(f".cand[data-model='{name}']")
        before = get(server.base_url + "/api/model")
        cand.get_by_role("button").click()
        dash.wait("(el) => el.textContent !== ''", cand.locator(".model-msg").element_handle())
        shown = cand.locator(".model-msg").inner_text()
        if not c["valid"]:
            body = {k: v for k, v in c["model"].items() if k in MODEL_FIELDS and v is not None}
            status, refusal = call("PUT", server.base_url + "/api/model", body)
            assert status == 422 and shown == refusal["message"]
            assert get(server.base_url + "/api/model") == before
            continue
        k = int(re.search(r"from k=(\d+)", shown).group(1))  # type: ignore[union-attr]
        now = get(server.base_url + "/api/model")
        assert now["a"] == c["model"]["a"] and now["b"] == c["model"]["b"]
        dash.wait("(k) => __pam.state.events.some(e => e.kind === 'model' && e.k === k)", k)
        assert c["model"]["source"] in page.locator("#model-now").inner_text()
    dash.shot("dashboard-identify.png")
    # Whether the twin's raw fit passes the checks depends on a 2 s experiment's noise, so for a
    # refusal every time the page is handed the recorded fit with b1 = 0 (the run's details,
    # rewritten in flight): the real server refuses that model and its words appear.
    rid = result["run_id"]

    def zero_b1(route: Any) -> None:
        resp = route.fetch()
        body = resp.json()
        for c in body["summary"]["models"]:
            c["model"]["b"][0] = 0.0
        route.fulfill(response=resp, json=body)

    page.route(f"**/api/runs/{rid}", zero_b1)
    page.get_by_role("button", name=f"Show details of run {rid}", exact=True).click()
    cand = page.locator("#run-detail .cand[data-model='fit']")
    cand.wait_for()
    before = get(server.base_url + "/api/model")
    cand.get_by_role("button", name="Use fit model", exact=True).click()
    dash.wait("(el) => el.textContent !== ''", cand.locator(".model-msg").element_handle())
    fit = next(c for c in result["models"] if c["name"] == "fit")["model"]
    body = {k: v for k, v in fit.items() if k in MODEL_FIELDS and v is not None}
    body["b"] = [0.0, body["b"][1]]
    status, refusal = call("PUT", server.base_url + "/api/model", body)
    assert status == 422 and "b1 must be away from zero" in refusal["message"]
    assert cand.locator(".model-msg").inner_text() == refusal["message"]
    assert "bad" in (cand.locator(".model-msg").get_attribute("class") or "")
    assert get(server.base_url + "/api/model") == before
    assert [p for p in dash.problems if " 409 " not in p and " 422 " not in p] == []


MODEL_FIELDS = ("a", "b", "Ts", "source", "a_std", "b_std", "run_id")


def check_plus_minus(text: str, name: str, value: float, sd: float | None) -> None:
    """`name v ± s` in the text: v is the value to the digits shown, s its standard error."""
    m = re.search(re.escape(name) + r" (-?[\d.]+)(?: ± ([\d.]+))?", text)
    assert m is not None, (name, text)
    shown = float(m.group(1))
    digits = len(m.group(1).split(".")[1]) if "." in m.group(1) else 0
    assert abs(shown - value) <= 0.5 * 10**-digits + 1e-12, (name, shown, value)
    if sd is not None and sd > 0:
        assert m.group(2) is not None and abs(float(m.group(2)) - sd) <= 0.5 * 10**-digits + 1e-12


def test_download_link_carries_the_token(browser: Any, tmp_path: Path) -> None:
    # A link cannot send the bearer header: with a token it goes in the link's query.
    token = "runs-drawer-token-0123"
    env = {"PAM_DB": str(tmp_path / "runs.db")}
    srv = LiveServer(args=["--plant", "arx", "--token", token], env=env).start()
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    try:
        auth = {"Authorization": f"Bearer {token}"}
        for path in ("/api/start", "/api/stop"):
            req = urllib.request.Request(srv.base_url + path, method="POST", headers=auth)
            urllib.request.urlopen(req, timeout=10).close()
        dash = Page(ctx.new_page(), srv.base_url)
        dash.page.goto(f"{srv.base_url}/?token={token}")
        dash.wait("() => window.__pam && __pam.state.connected && __pam.stats.draws > 2")
        dash.page.get_by_role("button", name="Open runs", exact=True).click()
        link = dash.page.get_by_role("link", name="Download CSV of run 1", exact=True)
        link.wait_for()
        assert link.get_attribute("href") == f"/api/runs/1/samples.csv?token={token}"
        with dash.page.expect_download() as info:
            link.click()
        rows = list(csv.reader(io.StringIO(Path(info.value.path()).read_text())))
        assert rows[0] == list(TRACE_COLUMNS) and len(rows) >= 2
        assert dash.problems == []
    finally:
        ctx.close()
        srv.stop()


def test_align_overlay_against_a_plain_lookup(dash: Page) -> None:
    # The module's alignment, on ticks with a gap and a start before the anchor, against a
    # dictionary lookup here; with decimation (step 3) each tick takes the next kept sample.
    ks = list(range(90, 130)) + list(range(140, 160))
    rel = [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 40, 41]
    theta = [float(i) * 1.5 for i in range(len(rel))]
    got = dash.js(
        "async ([ks, rel, theta, step]) => { const m = await import('/js/runs.js');"
        " const n = ks.length, a = new Float64Array(n), b = new Float64Array(n);"
        " m.alignOverlay(ks, 100, {rel, step, theta, e: theta.map(v => -v)}, a, b);"
        " const nan = (v) => (v === v ? v : null);"
        " return [Array.from(a, nan), Array.from(b, nan)]; }",
        [ks, rel, theta, 1],
    )
    by_rel = dict(zip(rel, theta, strict=True))
    want = [by_rel.get(k - 100) if k >= 100 else None for k in ks]
    assert got[0] == want and got[1] == [None if v is None else -v for v in want]
    rel3 = list(range(0, 60, 3))
    th3 = [float(r) for r in rel3]
    got3 = dash.js(
        "async ([ks, rel, theta]) => { const m = await import('/js/runs.js');"
        " const a = new Float64Array(ks.length), b = new Float64Array(ks.length);"
        " m.alignOverlay(ks, 100, {rel, step: 3, theta, e: theta}, a, b);"
        " return Array.from(a, v => v === v ? v : null); }",
        [ks, rel3, th3],
    )
    want3 = []
    for k in ks:
        r = k - 100
        nxt = next((x for x in rel3 if x >= r), None)
        want3.append(float(nxt) if r >= 0 and nxt is not None and nxt - r < 3 else None)
    assert got3 == want3
    assert dash.js(
        "async () => { const m = await import('/js/runs.js');"
        " return [m.decimationStep(1000, 120000), m.decimationStep(120001, 120000),"
        " m.plusMinus(-1.957445963, 0.000254), m.plusMinus(0.0100834, 0.0015266)]; }"
    ) == [1, 2, "-1.95745 ± 0.00025", "0.0101 ± 0.0015"]


def test_compare_two_runs_side_by_side_and_on_the_charts(
    dash: Page, server: LiveServer, runs: dict[str, int]
) -> None:
    page = dash.page
    a, b = runs["a"], runs["b"]
    open_drawer(dash, b)
    page.get_by_label(f"Compare run {a}", exact=True).check()
    page.get_by_label(f"Compare run {b}", exact=True).check()
    dash.wait("() => document.querySelectorAll('#compare-table thead th').length === 3")
    assert dash.js("() => __pam.runs.compare") == [a, b]
    # The table: one column per run, in the order chosen, the server's figures as shown.
    table = dash.js(
        "() => Array.from(document.querySelectorAll('#compare-table tr'),"
        " tr => Array.from(tr.cells, c => c.textContent))"
    )
    assert table[0] == ["", f"#{a}", f"#{b}"]
    rows = {r[0]: r[1:] for r in table[1:]}
    for i, rid in enumerate((a, b)):
        d = get(server.base_url + f"/api/runs/{rid}")
        assert rows["RMSE (°)"][i] == f"{d['rmse_deg']:.3f}"
        assert rows["max |e| (°)"][i] == f"{d['max_abs_e_deg']:.3f}"
        assert rows["saturated (%)"][i] == f"{100 * d['saturated_fraction']:.1f}"
        assert rows["mean |Δu| (V/tick)"][i] == f"{d['chattering_v']:.4f}"
        assert rows["controller"][i].split()[0] == d["controller"]["type"]
        shown = dict(g.split("=") for g in rows["gains"][i].split())
        want = {
            k: v
            for k, v in d["controller"].items()
            if isinstance(v, int | float) and not isinstance(v, bool) and k != "k"
        }
        assert {k: float(v) for k, v in shown.items()} == want
        assert rows["plant"][i] == d["plant"] == "twin"
    # On the charts: A's own columns, B's θ, e and u aligned at the runs' starts.
    page.get_by_role("button", name="Compare on the charts", exact=True).click()
    dash.wait("() => __pam.state.frozen && __pam.state.frozen.compare")
    dash.wait("() => !__pam.state.viewDirty")
    assert page.locator("#view-state").inner_text() == f"COMPARE {a}, {b}"
    cols = "theta,e,u"
    rec = {
        rid: get(server.base_url + f"/api/runs/{rid}/samples?limit=100000&columns={cols}")
        for rid in (a, b)
    }
    n = max(len(rec[a]["k"]), len(rec[b]["k"]))
    k0 = rec[a]["k"][0]

    def padded(rid: int, col: str) -> list[Any]:
        v = rec[rid][col]
        return v + [None] * (n - len(v))

    # chart: (index, the run's own series index, the quantity, unit)
    for chart, own, col, unit, name in ((0, 1, "theta", "deg", "θ"), (1, 0, "e", "deg", "e"),
                                        (4, 0, "u", "V", "u")):  # fmt: skip
        got = chart_series(dash, chart)
        # run time, 0 at each run's start (issue 23)
        assert [round(x / TS) for x in got["x"]] == list(range(n)), k0
        assert got["data"][own] == padded(a, col), col
        assert got["labels"][-1] == f"{name} run {b} ({unit})"
        assert got["data"][-1] == padded(b, col), col
    dash.shot("dashboard-runs-compare.png")
    page.get_by_role("button", name="Resume live", exact=True).click()
    dash.wait("() => __pam.charts.charts[0].series.length === 3")
    assert dash.js("() => __pam.charts.charts.map(u => u.series.length)") == [3, 2, 2, 3, 4]
    page.get_by_role("button", name="Clear comparison", exact=True).click()
    dash.wait("() => document.getElementById('run-compare').hidden")
    assert dash.problems == []
