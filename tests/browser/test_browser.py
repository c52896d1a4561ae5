"""Browser tests of the dashboard: Debian's Chromium, driven by Playwright, against a real server.

Each test talks to a real ``pam-control serve`` process (uvicorn on 127.0.0.1, the simulated twin
ticking at 200 Hz) and checks what the page does against what the server reports over REST.
Waits are conditions (``wait_for_function``), never fixed sleeps. Screenshots go to
``artifacts/`` (gitignored).

Chromium is ``/usr/bin/chromium`` (installed by ``.ci/run``); Playwright's own browser download
is never used. Where it is absent the tests are skipped with the reason -- except in CI
(``CI`` set), where its absence is a failure.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import CHROMIUM, CHROMIUM_ARGS, LiveServer

from pam_control.loop import TRACE_COLUMNS

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "artifacts"
WAIT_MS = 45_000  # upper bound of a condition wait; a pass normally takes a fraction of it

if not CHROMIUM.exists() and not os.environ.get("CI"):
    pytest.skip(
        f"browser tests need Debian's Chromium at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (dev group) missing")


# ------------------------------------------------------------------------------ the server
def serve(**env: str) -> LiveServer:
    """A started ``pam-control serve --autostart`` (the twin) from the shared harness."""
    return LiveServer(args=["--autostart", "--no-record"], env=dict(env)).start()


def recording_twin(tmp_path_factory: pytest.TempPathFactory, name: str) -> Iterator[LiveServer]:
    """A module's ``pam-control serve --plant twin`` recording to its own temporary database
    (the body of a module-scoped ``server`` fixture: ``yield from recording_twin(...)``)."""
    db = tmp_path_factory.mktemp(name) / "runs.db"
    srv = LiveServer(args=["--plant", "twin"], env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()
    if srv.log_path is not None:
        srv.log_path.unlink(missing_ok=True)


def chart_series(dash: Page, chart: int) -> dict[str, Any]:
    """x (s), every series' label and values (NaN as None), as the chart holds them now."""
    return dash.js(
        "(i) => { const u = __pam.charts.charts[i], nan = (v) => (v === v ? v : null);"
        " return {labels: u.series.map(s => s.label), x: Array.from(u.data[0]),"
        " data: u.data.slice(1).map(d => Array.from(d, nan))}; }",
        chart,
    )


def call(method: str, url: str, body: Any = None) -> tuple[int, Any]:
    """One REST call from the test (stdlib only): (status, parsed JSON)."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    if data is not None:
        req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"null")


def get(url: str) -> Any:
    status, body = call("GET", url)
    assert status == 200, (url, status, body)
    return body


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    srv = serve()
    yield srv
    srv.stop()


# ------------------------------------------------------------------------------ the browser
@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():  # only reached in CI (see the module-level skip)
        pytest.fail(f"CI is set but Debian's Chromium is missing at {CHROMIUM}")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Page:
    """A dashboard page with its console errors and failed requests collected."""

    def __init__(self, page: Any, base: str) -> None:
        self.page = page
        self.base = base
        self.problems: list[str] = []
        page.on("console", self._console)
        page.on("pageerror", lambda exc: self.problems.append(f"page error: {exc}"))
        page.on(
            "response",
            lambda r: self.problems.append(f"HTTP {r.status} {r.url}") if r.status >= 400 else None,
        )

    def _console(self, msg: Any) -> None:
        if msg.type in ("error", "warning"):
            self.problems.append(f"console {msg.type}: {msg.text}")

    def open(self) -> None:
        self.page.goto(self.base + "/")
        self.wait("() => window.__pam && __pam.state.connected && __pam.stats.draws > 2")

    def wait(self, js: str, arg: Any = None) -> Any:
        return self.page.wait_for_function(js, arg=arg, timeout=WAIT_MS)

    def js(self, expr: str, arg: Any = None) -> Any:
        return self.page.evaluate(expr, arg)

    def shot(self, name: str) -> Path:
        ARTIFACTS.mkdir(exist_ok=True)
        path = ARTIFACTS / name
        self.page.screenshot(path=str(path))
        return path


@pytest.fixture
def dash(browser: Any, server: LiveServer) -> Iterator[Page]:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    p = Page(ctx.new_page(), server.base_url)
    p.open()
    yield p
    ctx.close()


def status(server: LiveServer) -> dict[str, Any]:
    body = get(server.base_url + "/api/status")
    assert isinstance(body, dict)
    return body


def ensure_running(server: LiveServer) -> None:
    st, body = call("POST", server.base_url + "/api/start")
    assert st == 200, body


def kinds_of(server: LiveServer) -> dict[str, dict[str, Any]]:
    """``GET /api/controller/kinds`` by type."""
    return {k["type"]: k for k in get(server.base_url + "/api/controller/kinds")["kinds"]}


def presets_of(server: LiveServer) -> dict[str, dict[str, Any]]:
    """``GET /api/controller/presets`` by name."""
    return {p["name"]: p for p in get(server.base_url + "/api/controller/presets")["presets"]}


def controller(server: LiveServer) -> dict[str, Any]:
    """The controller in force: ``type`` and its fields, without ``k`` and ``preset``."""
    body = get(server.base_url + "/api/controller")
    return {k: v for k, v in body.items() if k not in ("k", "preset")}


def put_preset(server: LiveServer, name: str, confirm: bool = False) -> dict[str, Any]:
    url = server.base_url + "/api/controller" + ("?confirm=paper" if confirm else "")
    st, body = call("PUT", url, {"preset": name})
    assert st == 200, body
    return dict(body)


def field_label(f: dict[str, Any]) -> str:
    """A generated input's accessible name: the field's name and unit."""
    return f"{f['name']} ({f['unit']})" if f["unit"] else str(f["name"])


def short_bound(f: dict[str, Any]) -> str:
    """The bound the page shows under a field, computed here from the kinds' description."""
    if f["type"] == "choice":
        return ""
    lo, hi = f.get("min"), f.get("max")
    if lo is not None and hi is not None:
        left, right = "(["[not f["min_exclusive"]], ")]"[not f["max_exclusive"]]
        text = f"{left}{lo:g}, {hi:g}{right}"
    elif lo is not None:
        text = f"{'>' if f['min_exclusive'] else '>='} {lo:g}"
    elif hi is not None:
        text = f"{'<' if f['max_exclusive'] else '<='} {hi:g}"
    else:
        text = "any number"
    if f["type"] == "int":
        text = "integer " + text
    return text + " or empty" if f["nullable"] else text


def controller_requests(page: Any) -> list[Any]:
    """Every PUT/PATCH of /api/controller the page sends from now on."""
    sent: list[Any] = []

    def on(req: Any) -> None:
        if "/api/controller" in req.url and req.method in ("PUT", "PATCH"):
            sent.append(req)

    page.on("request", on)
    return sent


@pytest.fixture
def hardware(server: LiveServer) -> Iterator[None]:
    """The module's server on the default "hardware" preset before and after the test."""
    put_preset(server, "hardware")
    yield
    put_preset(server, "hardware")


# ------------------------------------------------------------------------------ tests
def test_page_loads_without_console_errors_and_fits_1280x800(
    hardware: None, dash: Page, server: LiveServer
) -> None:
    dash.wait("() => __pam.ring.length > 400")
    page = dash.page
    # All five charts exist, each with a canvas.
    assert dash.js("() => document.querySelectorAll('.chart canvas').length") == 5
    # Nothing scrolls at 1280 x 800: the charts and main controls are all on screen.
    size = dash.js(
        "() => { const d = document.documentElement, p = document.querySelector('.panel');"
        " return [d.scrollWidth, d.scrollHeight, p.scrollHeight, p.clientHeight]; }"
    )
    assert size[0] <= 1280 and size[1] <= 800, size
    assert size[2] <= size[3], f"control panel needs scrolling: {size}"
    for name in (
        "E-STOP",
        "Start",
        "Stop",
        "Reset",
        "Apply",
        "Revert",
        "Apply reference",
        "Apply preset",
    ):
        box = page.get_by_role("button", name=name, exact=True).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, (name, box)
    for name in ("Add load", "Remove load", "Pause", "Download CSV"):
        box = page.get_by_role("button", name=name, exact=True).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, (name, box)
    for i in range(5):
        box = page.locator(".chart").nth(i).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 801, (i, box)
    # The header keeps every group on screen at 1280 px, and the alarms readable.
    boxes = dash.js(
        "() => [...document.querySelector('.topbar').children]"
        ".filter(e => e.getClientRects().length > 0).map(e => {"  # shown (the lock's: a token)
        " const r = e.getBoundingClientRect(); return [e.id || e.className, r.left, r.right]; })"
    )
    assert all(0 <= left and right <= 1280 for _, left, right in boxes), boxes
    assert all(a[2] <= b[1] + 0.5 for a, b in itertools.pairwise(boxes)), boxes  # no overlap
    alarms = page.locator(".alarms-box").bounding_box()
    assert alarms is not None and alarms["width"] >= 60, alarms
    # Every control is labelled with its quantity (reachable by label, as a screen reader does):
    # the controller's fields are those of the kind in force, as the server describes it.
    kind = kinds_of(server)[controller(server)["type"]]
    for f in kind["fields"]:
        assert page.get_by_label(field_label(f), exact=True).count() == 1, f
    for label in (
        "Preset",
        "Controller kind",
        "E-STOP:",
        "Reference kind",
        "Amplitude (deg)",
        "Frequency (Hz)",
        "Offset (deg)",
        "Load mass (kg)",
        "Window",
    ):
        assert page.get_by_label(label, exact=True).count() == 1, label
    assert "SIMULATED" in page.locator("#plant-badge").inner_text()
    dash.shot("dashboard.png")
    assert dash.problems == []


def test_charts_update_live_with_every_tick(dash: Page, server: LiveServer) -> None:
    before = dash.js("() => [__pam.ring.lastK, __pam.stats.draws, __pam.charts.xRange()[1]]")
    dash.wait("(k) => __pam.ring.lastK > k + 200 && __pam.stats.draws > 5", before[0])
    after = dash.js("() => [__pam.ring.lastK, __pam.stats.draws, __pam.charts.xRange()[1]]")
    assert after[1] > before[1] and after[2] > before[2]
    # The page holds every tick in order, and the same values as the server's history.
    got = dash.js(
        "() => { const v = __pam.ring.views(400);"
        " return {k: Array.from(v.k), theta: Array.from(v.theta), u: Array.from(v.u)}; }"
    )
    assert all(b - a == 1 for a, b in zip(got["k"], got["k"][1:], strict=False))
    hist = get(server.base_url + "/api/samples?last=6000")
    by_k = dict(zip(hist["k"], zip(hist["theta"], hist["u"], strict=True), strict=True))
    common = [i for i, k in enumerate(got["k"]) if k in by_k]
    assert len(common) > 300
    for i in common:
        assert by_k[got["k"][i]] == (got["theta"][i], got["u"][i])
    # The x axis is in seconds: t = k Ts over the chosen 10 s window.
    lo, hi = dash.js("() => __pam.charts.xRange()")
    assert hi - lo == pytest.approx(10.0)
    assert hi == pytest.approx(dash.js("() => __pam.ring.lastT"), abs=1.0)


def test_apply_patches_the_changed_fields(hardware: None, dash: Page, server: LiveServer) -> None:
    page = dash.page
    old = controller(server)
    assert old["type"] == "asmc_hw"  # the default live controller: the "hardware" preset
    lam = page.get_by_label("lam (rad/s)", exact=True)
    new_lam = 15.0 if old["lam"] != 15.0 else 16.0
    sent = controller_requests(page)
    lam.fill(str(new_lam))
    page.get_by_role("button", name="Apply", exact=True).click()
    dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('applied at k=')")
    # Same kind: a PATCH with the one field that changed.
    assert [(r.method, r.post_data_json) for r in sent] == [("PATCH", {"lam": new_lam})]
    ctl = controller(server)
    assert ctl == {**old, "lam": new_lam}
    applied_k = int(page.locator("#ctl-msg").inner_text().split("k=")[1])
    # The change is an event: a marker at the tick it applied at.
    dash.wait(
        "(k) => __pam.state.events.some(e => e.kind === 'controller' && e.k === k)", applied_k
    )
    # The heading names the preset the server reports (none: the settings are custom now).
    preset = get(server.base_url + "/api/controller")["preset"]
    now = page.locator("#ctl-now").inner_text()
    assert now == (f"preset {preset}" if preset else "custom")
    # Revert puts unapplied edits back to the applied set; the server is not touched.
    lam.fill("3.5")
    page.get_by_label("Controller kind", exact=True).select_option("pid2dof")
    assert page.get_by_label("kp (V/deg)", exact=True).count() == 1
    page.get_by_role("button", name="Revert", exact=True).click()
    assert page.get_by_label("Controller kind", exact=True).input_value() == "asmc_hw"
    assert float(page.get_by_label("lam (rad/s)", exact=True).input_value()) == new_lam
    assert controller(server)["lam"] == new_lam
    assert len(sent) == 1
    assert dash.problems == []


def test_controller_form_is_generated_from_the_kinds(
    hardware: None, dash: Page, server: LiveServer
) -> None:
    page = dash.page
    kinds = kinds_of(server)
    applied = controller(server)
    options = page.locator("#ctl-type option").evaluate_all("os => os.map(o => o.value)")
    assert options == list(kinds)
    select = page.get_by_label("Controller kind", exact=True)
    for t, kind in kinds.items():
        select.select_option(t)
        names = page.locator("#ctl-fields > .field").evaluate_all(
            "els => els.map(e => e.dataset.field)"
        )
        assert names == [f["name"] for f in kind["fields"]], t
        # Another kind's fields start from its defaults; the kind in force shows its settings.
        values = applied if t == applied["type"] else kind["defaults"]
        for f in kind["fields"]:
            inp = page.get_by_label(field_label(f), exact=True)
            assert inp.count() == 1, (t, f["name"])
            shown, want = inp.input_value(), values[f["name"]]
            if f["type"] == "choice":
                assert shown == (want or ""), (t, f["name"])
                options = inp.locator("option").evaluate_all("os => os.map(o => o.value)")
                assert [o for o in options if o] == f["choices"]
                continue
            assert (shown == "") if want is None else (float(shown) == want), (t, f["name"])
            # The bounds are the server's: min/max on the input, the bound under it, the
            # meaning and the server's bound text in its title.
            for attr in ("min", "max"):
                got = inp.get_attribute(attr)
                assert (got is None) if f.get(attr) is None else (float(got) == f[attr])
            assert page.locator(f"#err-ctl-{f['name']}").inner_text() == short_bound(f)
            title = inp.get_attribute("title") or ""
            assert f["doc"] in title and f["bound"] in title
    # Applying another kind is a PUT of its whole body; the charts name its signals.
    select.select_option("pid2dof")
    sent = controller_requests(page)
    page.get_by_role("button", name="Apply", exact=True).click()
    dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('applied at k=')")
    assert [(r.method, r.post_data_json) for r in sent] == [("PUT", kinds["pid2dof"]["defaults"])]
    assert controller(server) == kinds["pid2dof"]["defaults"]
    signals = status(server)["controller_signals"]
    assert signals == kinds["pid2dof"]["signals"]
    want = [f"s: {signals['s']}", f"p̂: {signals['p_hat']}"]
    dash.wait(
        "(w) => { const l = __pam.charts.legendLabels();"
        " return l[2][0] === w[0] && l[3][0] === w[1]; }",
        want,
    )
    legend = page.locator("#chart-s .u-legend").inner_text()
    assert signals["s"] in legend
    assert page.locator("#chart-s").get_attribute("aria-label") == f"Chart: {want[0]}"
    assert dash.problems == []


def test_signal_labels_follow_the_controller_in_force(
    hardware: None, dash: Page, server: LiveServer
) -> None:
    signals = status(server)["controller_signals"]
    want = [f"s: {signals['s']}", f"p̂: {signals['p_hat']}"]
    dash.wait(
        "(w) => { const l = __pam.charts.legendLabels();"
        " return l[2][0] === w[0] && l[3][0] === w[1]; }",
        want,
    )
    # A change made elsewhere (REST) renames them too.
    put_preset(server, "paper_smc")
    smc = status(server)["controller_signals"]
    assert smc != signals
    dash.wait("(s) => __pam.charts.legendLabels()[2][0] === 's: ' + s", smc["s"])
    # s_k is in degrees for the paper's law, deg/s for the hardware law's sigma.
    assert dash.js("() => __pam.charts.charts[2]._yLabel") == "deg"
    put_preset(server, "hardware")
    dash.wait("(s) => __pam.charts.legendLabels()[2][0] === 's: ' + s", signals["s"])
    assert dash.js("() => __pam.charts.charts[2]._yLabel") == "deg/s"


def test_hardware_preset_applies_its_body(hardware: None, dash: Page, server: LiveServer) -> None:
    page = dash.page
    presets = presets_of(server)
    listing = get(server.base_url + "/api/controller/presets")
    assert listing["default"] == "hardware"
    # Another preset put from outside: the page follows (the controller event).
    put_preset(server, "baseline")
    dash.wait("() => document.getElementById('ctl-now').textContent === 'preset baseline'")
    assert page.get_by_label("Controller kind", exact=True).input_value() == "pid2dof"
    options = page.locator("#ctl-preset option:not([disabled])").evaluate_all(
        "os => os.map(o => [o.value, o.textContent, o.title])"
    )
    assert [o[0] for o in options] == list(presets)
    assert ["hardware", "hardware (default)", presets["hardware"]["description"]] in options
    sel = page.get_by_label("Preset", exact=True)
    sel.select_option("hardware")
    assert page.locator("#ctl-preset-desc").inner_text() == presets["hardware"]["description"]
    sent = controller_requests(page)
    page.get_by_role("button", name="Apply preset", exact=True).click()
    dash.wait(
        "() => document.getElementById('ctl-msg').textContent"
        ".startsWith('preset hardware applied at k=')"
    )
    assert [(r.method, r.post_data_json) for r in sent] == [("PUT", {"preset": "hardware"})]
    body = presets["hardware"]["body"]
    assert controller(server) == body
    assert get(server.base_url + "/api/controller")["preset"] == "hardware"
    # The form shows the applied body.
    kind = kinds_of(server)[body["type"]]
    assert page.get_by_label("Controller kind", exact=True).input_value() == body["type"]
    for f in kind["fields"]:
        shown = page.get_by_label(field_label(f), exact=True).input_value()
        want = body[f["name"]]
        assert (shown == "") if want is None else (float(shown) == want), f["name"]
    assert page.locator("#ctl-now").inner_text() == "preset hardware"
    assert page.locator("#paper-warning").is_hidden()
    dash.shot("dashboard-controller.png")
    assert dash.problems == []


def test_paper_mode_is_flagged(hardware: None, dash: Page, server: LiveServer) -> None:
    page = dash.page
    assert page.locator("#paper-warning").is_hidden()
    assert page.locator("#paper-flag").is_hidden()
    page.get_by_label("Preset", exact=True).select_option("paper")
    page.get_by_role("button", name="Apply preset", exact=True).click()
    # A simulation needs no confirmation.
    dash.wait(
        "() => document.getElementById('ctl-msg').textContent.startsWith('preset paper applied')"
    )
    assert not dash.js("() => document.getElementById('dlg-paper').open")
    assert controller(server)["mode"] == "paper"
    assert page.locator("#paper-warning").is_visible()
    assert "PAPER MODE" in page.locator("#paper-warning").inner_text()
    assert page.locator("#paper-flag").is_visible()
    dash.shot("dashboard-paper-mode.png")
    # Safe mode is not the paper's law: the warning goes.
    page.get_by_label("mode", exact=True).select_option("safe")
    page.get_by_role("button", name="Apply", exact=True).click()
    dash.wait("() => document.getElementById('paper-warning').hidden")
    assert controller(server)["mode"] == "safe"
    assert page.locator("#paper-flag").is_hidden()
    assert dash.problems == []


def test_add_load_changes_status(dash: Page, server: LiveServer) -> None:
    page = dash.page
    page.get_by_label("Load mass (kg)", exact=True).fill("3.5")
    page.get_by_role("button", name="Add load", exact=True).click()
    dash.wait("() => document.getElementById('load-msg').textContent.includes('at k=')")
    assert status(server)["load_kg"] == 3.5
    dash.wait("() => document.getElementById('load-now').textContent === '3.50 kg'")
    dash.wait("() => __pam.state.events.some(e => e.kind === 'load')")
    page.get_by_role("button", name="Remove load", exact=True).click()
    dash.wait("() => document.getElementById('load-now').textContent === '0.00 kg'")
    assert status(server)["load_kg"] == 0.0
    assert dash.problems == []


def test_estop_falls_back_to_the_main_port_when_its_own_port_fails(
    dash: Page, server: LiveServer
) -> None:
    ensure_running(server)
    page = dash.page
    port = get(server.base_url + "/api/loop")["estop_port"]["port"]
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.route(f"http://127.0.0.1:{port}/**", lambda route: route.abort("connectionrefused"))
    try:
        page.get_by_role("button", name="E-STOP", exact=True).click()
        dash.wait("() => document.getElementById('run-state').textContent === 'SAFE STATE'")
    finally:
        page.unroute(f"http://127.0.0.1:{port}/**")
    assert posts == [f"http://127.0.0.1:{port}/api/estop", server.base_url + "/api/estop"]
    assert status(server)["safe_state"] is True
    dash.problems.clear()  # the refused request is logged by the browser: expected here
    page.get_by_role("button", name="Start", exact=True).click()
    dash.wait("() => document.getElementById('run-state').textContent === 'RUNNING'")


def test_estop_puts_server_in_safe_state(dash: Page, server: LiveServer) -> None:
    ensure_running(server)
    page = dash.page
    assert status(server)["running"] is True
    port = get(server.base_url + "/api/loop")["estop_port"]["port"]
    direct = status(server)["loop"]["process"]["estop"]["direct"]
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.get_by_role("button", name="E-STOP", exact=True).click()
    dash.wait("() => document.getElementById('run-state').textContent === 'SAFE STATE'")
    st = status(server)
    assert st["safe_state"] is True and st["running"] is False
    # the button went to the e-stop port (outside the web event loop), not the main port
    assert posts == [f"http://127.0.0.1:{port}/api/estop"]
    assert st["loop"]["process"]["estop"]["direct"] == direct + 1
    assert any(a.get("source") == "estop" for a in st["alarms"])
    dash.wait("() => document.getElementById('alarms').classList.contains('active')")
    # The default e-stop safe state holds the last command: u constant, u1 = 2 + u, u2 = 2 - u.
    dash.wait("() => { const v = __pam.ring.views(5); return v.u.every(x => x === v.u[0]); }")
    u, u1, u2 = dash.js(
        "() => { const v = __pam.ring.views(5);"
        " return [Array.from(v.u), Array.from(v.u1), Array.from(v.u2)]; }"
    )
    assert all(a + b == pytest.approx(4.0) for a, b in zip(u1, u2, strict=True))
    assert all(a - b == pytest.approx(2.0 * x) for a, b, x in zip(u1, u2, u, strict=True))
    dash.shot("dashboard-estop.png")
    page.get_by_role("button", name="Start", exact=True).click()
    dash.wait("() => document.getElementById('run-state').textContent === 'RUNNING'")
    assert status(server)["running"] is True
    assert dash.problems == []


def test_bad_gain_is_refused_in_the_page(hardware: None, dash: Page, server: LiveServer) -> None:
    page = dash.page
    before = controller(server)
    fields = {f["name"]: f for f in kinds_of(server)[before["type"]]["fields"]}
    sent = controller_requests(page)
    lam = page.get_by_label("lam (rad/s)", exact=True)
    lam.fill(f"{fields['lam']['max'] + 50:g}")
    # Refused while typing, and again on Apply: the field's name and the server's bound.
    assert page.locator("#err-ctl-lam").inner_text() == f"lam must be {fields['lam']['bound']}"
    page.get_by_label("delay_ticks (ticks)", exact=True).fill("2.5")
    page.get_by_role("button", name="Apply", exact=True).click()
    assert page.locator("#err-ctl-lam").inner_text() == "lam must be in (0, 200] rad/s"
    assert lam.get_attribute("aria-invalid") == "true"
    assert (
        page.locator("#err-ctl-delay_ticks").inner_text()
        == f"delay_ticks must be {fields['delay_ticks']['bound']}"
        == "delay_ticks must be an integer in [0, 40] ticks"
    )
    assert page.locator("#ctl-msg").inner_text() == "not sent: fix the marked fields"
    # An empty field that may not be empty.
    page.get_by_label("k_s (rad/s)", exact=True).fill("")
    page.get_by_role("button", name="Apply", exact=True).click()
    assert (
        page.locator("#err-ctl-k_s").inner_text() == f"k_s is required ({fields['k_s']['bound']})"
    )
    assert sent == []
    assert controller(server) == before  # nothing was sent
    dash.shot("dashboard-bad-gain-page.png")
    # Revert clears the marks.
    page.get_by_role("button", name="Revert", exact=True).click()
    assert lam.get_attribute("aria-invalid") is None
    assert page.locator("#err-ctl-lam").inner_text() == short_bound(fields["lam"])


def test_bad_gain_shows_the_server_message(
    hardware: None, browser: Any, server: LiveServer
) -> None:
    # The page takes its bounds from /api/controller/kinds; with them stripped, only the server
    # can object, so what appears beside the field is the server's own message.
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()

    def strip_bounds(route: Any) -> None:
        resp = route.fetch()
        body = resp.json()
        for kind in body["kinds"]:
            for f in kind["fields"]:
                for key in ("min", "max", "min_exclusive", "max_exclusive"):
                    f.pop(key, None)
        route.fulfill(response=resp, json=body)

    page.route("**/api/controller/kinds", strip_bounds)
    dash = Page(page, server.base_url)
    dash.open()
    before = controller(server)
    page.get_by_label("lam (rad/s)", exact=True).fill("-1")
    page.get_by_role("button", name="Apply", exact=True).click()
    dash.wait("() => document.getElementById('err-ctl-lam').classList.contains('bad')")
    shown = page.locator("#err-ctl-lam").inner_text()
    code, body = call("PATCH", server.base_url + "/api/controller", {"lam": -1.0})
    assert code == 422
    entry = next(d for d in body["detail"] if d.get("field") == "lam" or "lam" in d["loc"])
    assert entry["msg"] in shown
    if entry.get("allowed"):
        assert entry["allowed"] in shown
    assert controller(server) == before
    dash.shot("dashboard-bad-gain.png")
    # The only failed request is the rejected PATCH itself, answered 422.
    assert [p for p in dash.problems if "422" not in p] == []
    ctx.close()


def test_command_health_gauges_follow_the_status(dash: Page, server: LiveServer) -> None:
    page = dash.page
    # The status the page polls (~2 Hz) is answered with one real /api/status body, so what the
    # gauges show can be compared with it exactly; then only its level is changed.
    body = status(server)
    health = body["command_health"]
    assert set(health) >= {"window_s", "saturated_fraction", "mean_abs_du_v", "du_flips_per_s"}
    served = {"body": body}
    page.route("**/api/status", lambda route: route.fulfill(json=served["body"]))
    want = [
        f"{100 * health['saturated_fraction']:.1f}",
        f"{health['mean_abs_du_v']:.3f}",
        f"{health['du_flips_per_s']:.1f}",
    ]
    texts = "() => ['h-sat', 'h-du', 'h-flips'].map(i => document.getElementById(i).textContent)"
    dash.wait(f"(w) => JSON.stringify(({texts})()) === JSON.stringify(w)", want)
    box = page.locator("#cmd-health")
    for level in ("red", "amber", "ok", health["level"]):
        served["body"] = {**body, "command_health": {**health, "level": level}}
        dash.wait(
            "(l) => document.getElementById('cmd-health').classList.contains('health-' + l)",
            level,
        )
        classes = (box.get_attribute("class") or "").split()
        assert [c for c in classes if c.startswith("health-")] == [f"health-{level}"]
        assert page.locator("#h-level").text_content() == level
        if level == "red":
            dash.shot("dashboard-health-red.png")
    assert dash.js(f"({texts})") == want
    page.unroute("**/api/status")
    assert dash.problems == []


def test_safe_state_is_armed_shown_and_switchable(dash: Page, server: LiveServer) -> None:
    page = dash.page
    base = server.base_url
    safety = get(base + "/api/safety")
    sel = page.get_by_label("E-STOP:", exact=True)
    assert sel.input_value() == safety["estop"]
    assert sel.locator("option").evaluate_all("os => os.map(o => o.value)") == safety["modes"]
    ensure_running(server)  # no safe state in force (a stop holds one too)
    dash.wait("() => document.getElementById('safe-active').hidden")
    try:
        sent: list[Any] = []
        page.on(
            "request",
            lambda r: (
                sent.append(r) if r.url.endswith("/api/safety") and r.method == "PUT" else None
            ),
        )
        sel.select_option("ramp")
        dash.wait(
            "() => document.getElementById('run-msg').textContent === 'E-STOP safe state: ramp'"
        )
        assert [r.post_data_json for r in sent] == [{"estop": "ramp"}]
        assert get(base + "/api/safety")["estop"] == "ramp"
        ensure_running(server)
        page.get_by_role("button", name="E-STOP", exact=True).click()
        dash.wait("() => document.getElementById('run-state').textContent === 'SAFE STATE'")
        active = get(base + "/api/safety")["active"]
        assert active["mode"] == "ramp" and active["cause"] == "estop"
        dash.wait("() => !document.getElementById('safe-active').hidden")
        assert page.locator("#safe-active").inner_text() == "SAFE: ramp · estop"
        dash.shot("dashboard-safe-state.png")
        # Changed elsewhere (REST): the selector follows the status.
        st, _ = call("PUT", base + "/api/safety", {"estop": "hold"})
        assert st == 200
        dash.wait("() => document.getElementById('sel-estop').value === 'hold'")
    finally:
        call("PUT", base + "/api/safety", {"estop": safety["estop"]})
    page.get_by_role("button", name="Start", exact=True).click()
    dash.wait("() => document.getElementById('safe-active').hidden")
    assert get(base + "/api/safety")["active"] is None
    assert dash.problems == []


def test_pause_freezes_the_view_while_recording_continues(dash: Page) -> None:
    page = dash.page
    page.get_by_role("button", name="Pause", exact=True).click()
    assert page.locator("#view-state").inner_text() == "PAUSED"
    frozen = dash.js("() => [__pam.charts.xRange(), __pam.ring.lastK, __pam.stats.draws]")
    dash.wait("(k) => __pam.ring.lastK > k + 100", frozen[1])  # recording goes on
    assert dash.js("() => __pam.charts.xRange()") == frozen[0]
    # Switching to the 30 s window while paused widens the frozen view around the same end.
    page.get_by_label("Window", exact=True).select_option("30")
    dash.wait("(x) => __pam.charts.xRange()[0] < x - 15", frozen[0][0])
    lo, hi = dash.js("() => __pam.charts.xRange()")
    assert hi == pytest.approx(frozen[0][1]) and hi - lo == pytest.approx(30.0)
    page.get_by_role("button", name="Resume live", exact=True).click()
    dash.wait("(x) => __pam.charts.xRange()[1] > x + 0.2", frozen[0][1])
    assert page.locator("#view-state").inner_text() == "LIVE"


def test_the_page_takes_the_trace_columns_from_the_hello(browser: Any, server: LiveServer) -> None:
    # The page keeps no list of its own: a hello naming the columns in another order, with one
    # more, gives a ring (and a CSV) in exactly that order. The WebSocket is relayed to the real
    # server and only the hello is rewritten.
    assert dash_columns(browser, server, None) == list(TRACE_COLUMNS)
    shuffled = ["k", "t", "u2", "u1", *[c for c in TRACE_COLUMNS[2:] if c not in ("u1", "u2")]]
    shuffled.append("x_extra")
    assert dash_columns(browser, server, shuffled) == shuffled


def dash_columns(browser: Any, server: LiveServer, columns: list[str] | None) -> list[str]:
    """The ring's columns and the CSV header of a page whose hello says ``columns``."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    try:
        pg = ctx.new_page()
        if columns is not None:

            def relay(ws: Any) -> None:
                srv = ws.connect_to_server()

                def from_server(msg: str | bytes) -> None:
                    m = json.loads(msg)
                    if m.get("type") == "hello":
                        m["columns"] = columns
                        msg = json.dumps(m)
                    ws.send(msg)

                srv.on_message(from_server)

            pg.route_web_socket("**/ws*", relay)
        p = Page(pg, server.base_url)
        p.open()
        p.wait("() => __pam.ring.length > 50")
        ring_cols = p.js("() => __pam.ring.columns")
        with pg.expect_download() as info:
            pg.get_by_role("button", name="Download CSV", exact=True).click()
        header = Path(info.value.path()).read_text().splitlines()[0].split(",")
        assert header == ring_cols
        assert not p.problems, p.problems
        return list(ring_cols)
    finally:
        ctx.close()


def test_download_csv_has_the_trace_columns(dash: Page) -> None:
    page = dash.page
    dash.wait("() => __pam.ring.length > 1000")
    with page.expect_download() as info:
        page.get_by_role("button", name="Download CSV", exact=True).click()
    text = Path(info.value.path()).read_text()
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == list(TRACE_COLUMNS)
    data = rows[1:]
    ks = [int(r[0]) for r in data]
    assert len(ks) > 900 and all(b - a == 1 for a, b in itertools.pairwise(ks))
    ts = [float(r[1]) for r in data]
    # t is run time: one tick's worth per row, back to 0 only at a run's start
    assert all(b == 0.0 or b - a == pytest.approx(0.005) for a, b in itertools.pairwise(ts))
    for r in data:
        e, ref, theta = float(r[4]), float(r[2]), float(r[3])
        assert e == pytest.approx(ref - theta, abs=1e-9)  # e_k = r_k - y_k (eq. 4)
        assert r[12] != ""  # the twin knows its true disturbance


def test_server_restart_is_survived_by_reconnecting(browser: Any) -> None:
    srv = serve()
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        dash.wait("() => __pam.ring.lastK > 100")
        srv.stop()
        dash.wait(
            "() => document.getElementById('conn-state').textContent.startsWith('reconnecting')"
        )
        draws = dash.js("() => __pam.stats.draws")
        srv.start()  # a new process on the same port (the harness keeps it): k starts from 0
        dash.wait("() => document.getElementById('conn-state').textContent === 'connected'")
        dash.wait("(d) => __pam.stats.draws > d + 3 && __pam.ring.length > 50", draws)
        ks, last = dash.js("() => [Array.from(__pam.ring.views().k), __pam.ring.lastK]")
        assert all(b - a == 1 for a, b in itertools.pairwise(ks))
        assert ks[-1] == last and ks[0] < 5000  # the new server's ticks only
        dash.shot("dashboard-reconnected.png")
        # While the server was down the browser logged failed connections; nothing else.
        others = [p for p in dash.problems if "WebSocket" not in p and "ERR_CONNECTION" not in p]
        assert others == []
    finally:
        ctx.close()
        srv.stop()


def test_a_dead_loop_process_is_shown_and_a_restart_recovers_in_the_safe_state(
    browser: Any,
) -> None:
    srv = serve()
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    pids: list[int] = []
    try:
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        dash.wait("() => __pam.ring.lastK > 50")
        pids.append(int(get(srv.base_url + "/api/loop")["pid"]))
        os.kill(pids[0], signal.SIGKILL)  # the loop process this test's server started
        # The stream stays up (the web process is fine) and says why the loop is gone.
        dash.wait("() => document.getElementById('run-state').textContent === 'LOOP DOWN'")
        # The alarm's text, with the signal: waited for, since a status poll answered just
        # before the kill may land after the stream's loop event (the next poll brings it).
        dash.wait("() => document.getElementById('alarms').textContent.includes('SIGKILL')")
        assert dash.js("() => document.getElementById('conn-state').textContent") == "connected"
        restart = dash.page.get_by_role("button", name="Restart loop", exact=True)
        assert restart.is_visible()
        dash.shot("dashboard-loop-down.png")
        dialogs: list[str] = []  # a browser dialog (window.confirm) would block E-STOP too
        dash.page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
        restart.click()
        # The question is asked in the page, not modal: E-STOP stays in reach.
        dash.wait("() => document.getElementById('dlg-ask').open")
        assert "safe state" in dash.page.locator("#dlg-ask-text").inner_text()
        assert dash.js("() => !document.querySelector('dialog:modal')")
        assert dash.page.get_by_role("button", name="E-STOP", exact=True).is_enabled()
        dash.page.locator("#btn-ask-ok").click()  # the operator's decision, confirmed
        dash.wait("() => document.getElementById('run-state').textContent === 'SAFE STATE'")
        assert dialogs == []
        assert not dash.js("() => document.getElementById('dlg-ask').open")
        info = get(srv.base_url + "/api/loop")
        assert info["alive"] is True and info["restarts"] == 1
        pids.append(int(info["pid"]))
        assert not restart.is_visible()
        dash.page.get_by_role("button", name="Start", exact=True).click()
        dash.wait("() => document.getElementById('run-state').textContent === 'RUNNING'")
        # While the loop was down /api/status answered 503 (the page showed its reason).
        others = [p for p in dash.problems if "503" not in p]
        assert others == []
    finally:
        ctx.close()
        srv.stop()
        for pid in pids:  # a loop process that outlived its server (not expected)
            with contextlib.suppress(OSError, IndexError):
                if Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z":
                    os.kill(pid, signal.SIGKILL)


def test_token_from_the_url_opens_rest_and_stream(browser: Any) -> None:
    token = "browser-test-token-0123"
    srv = serve(PAM_TOKEN=token)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        # Without the token the page asks for it (and the API answers 401).
        bare = Page(ctx.new_page(), srv.base_url)
        bare.page.goto(srv.base_url + "/")
        bare.wait("() => document.getElementById('dlg-token').open")
        assert any("401" in p for p in bare.problems)
        bare.page.close()
        # With ?token= it connects, and the token leaves the address bar.
        page = ctx.new_page()
        dash = Page(page, srv.base_url)
        page.goto(f"{srv.base_url}/?token={token}")
        dash.wait("() => window.__pam && __pam.state.connected && __pam.stats.draws > 2")
        assert "token" not in page.url
        page.get_by_label("lam (rad/s)", exact=True).fill("13.5")
        page.get_by_role("button", name="Apply", exact=True).click()
        dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('applied')")
        st, body = call_auth("GET", srv.base_url + "/api/controller", token)
        assert st == 200 and body["lam"] == 13.5
        assert dash.problems == []
    finally:
        ctx.close()
        srv.stop()


def call_auth(method: str, url: str, token: str) -> tuple[int, Any]:
    req = urllib.request.Request(url, method=method)
    req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=10) as resp:
        return resp.status, json.loads(resp.read())


def start_rig_emulator() -> tuple[subprocess.Popen[str], int]:
    """``pam-control rig`` (the twin behind the UDP rig protocol) on a free loopback port."""
    cmd = [sys.executable, "-m", "pam_control.cli", "rig", "--plant", "twin", "--port", "0"]
    proc = subprocess.Popen(
        [*cmd, "--seed", "0"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    assert proc.stdout is not None
    for line in proc.stdout:  # it prints its address first
        if "on udp://127.0.0.1:" in line:
            port = int(line.split("udp://127.0.0.1:")[1].split(":")[0].split()[0])
            # Keep draining its output so it never blocks on a full pipe.
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc, port
    proc.wait(10)
    raise RuntimeError(f"rig emulator exited ({proc.returncode}) before printing its address")


@contextlib.contextmanager
def real_rig_server(browser: Any) -> Iterator[tuple[Any, LiveServer, int]]:
    """A server on the UDP plant against the rig emulator, a fresh browser context, and the
    rig's port; all three stopped afterwards."""
    rig, rig_port = start_rig_emulator()
    srv = None
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        args = ["--plant", "udp", "--rig", f"127.0.0.1:{rig_port}", "--no-record"]
        srv = LiveServer(args=args).start()
        assert status(srv)["simulated"] is False
        yield ctx, srv, rig_port
    finally:
        ctx.close()
        if srv is not None:
            srv.stop()
        rig.terminate()
        rig.wait(10)


def test_real_rig_is_unmistakable(browser: Any) -> None:
    with real_rig_server(browser) as (ctx, srv, rig_port):
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        badge = dash.page.locator("#plant-badge")
        assert badge.inner_text().startswith("REAL RIG")
        assert f"127.0.0.1:{rig_port}" in badge.inner_text()
        assert "plant-real" in (badge.get_attribute("class") or "")
        # Only a simulation knows the true disturbance: its trace is hidden on a real rig.
        shown = dash.js("() => __pam.charts.charts[3].series.map(s => s.show)")
        assert shown == [True, True, False]
        dash.shot("dashboard-real-rig.png")
        assert dash.problems == []


def test_real_rig_asks_before_paper_mode(browser: Any) -> None:
    with real_rig_server(browser) as (ctx, srv, _rig_port):
        # The server itself refuses the paper's law on a real rig without the confirmation.
        code, body = call("PUT", srv.base_url + "/api/controller", {"preset": "paper"})
        assert code == 409, body
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        page = dash.page
        sent = controller_requests(page)
        page.get_by_label("Preset", exact=True).select_option("paper")
        page.get_by_role("button", name="Apply preset", exact=True).click()
        dash.wait("() => document.getElementById('dlg-paper').open")
        assert "real rig" in page.locator("#dlg-paper-text").inner_text()
        # The question is not modal: E-STOP stays in reach.
        assert page.get_by_role("button", name="E-STOP", exact=True).is_enabled()
        assert dash.js("() => !document.querySelector('.topbar').closest('[inert]')")
        dash.shot("dashboard-paper-confirm.png")
        page.get_by_role("button", name="Cancel", exact=True).click()
        dash.wait("() => !document.getElementById('dlg-paper').open")
        assert page.locator("#ctl-msg").inner_text() == "not sent: paper mode was not confirmed"
        assert sent == []
        assert get(srv.base_url + "/api/controller")["preset"] == "hardware"
        # Confirmed: sent with ?confirm=paper, and the page then warns.
        page.get_by_role("button", name="Apply preset", exact=True).click()
        dash.wait("() => document.getElementById('dlg-paper').open")
        page.get_by_role("button", name="Apply paper mode", exact=True).click()
        dash.wait(
            "() => document.getElementById('ctl-msg').textContent"
            ".startsWith('preset paper applied')"
        )
        assert [(r.method, r.url.split("/api/")[1]) for r in sent] == [
            ("PUT", "controller?confirm=paper")
        ]
        assert sent[0].post_data_json == {"preset": "paper"}
        ctl = get(srv.base_url + "/api/controller")
        assert ctl["preset"] == "paper" and ctl["mode"] == "paper"
        assert page.locator("#paper-warning").is_visible()
        # Leaving paper mode needs no confirmation.
        page.get_by_label("Preset", exact=True).select_option("hardware")
        page.get_by_role("button", name="Apply preset", exact=True).click()
        dash.wait("() => document.getElementById('paper-warning').hidden")
        assert len(sent) == 2 and "confirm" not in sent[1].url
        assert dash.problems == []


def test_apply_reference_and_the_servers_peak_check(dash: Page, server: LiveServer) -> None:
    page = dash.page
    page.get_by_label("Frequency (Hz)", exact=True).fill("0.2")
    page.get_by_role("button", name="Apply reference", exact=True).click()
    dash.wait("() => document.getElementById('ref-msg').textContent.startsWith('applied at k=')")
    ref = get(server.base_url + "/api/reference")
    assert ref["freq_hz"] == 0.2 and ref["kind"] == "pure_sine"
    dash.wait("() => __pam.state.events.some(e => e.kind === 'reference')")
    # Amplitude and offset each pass the page's bounds, but the peak |offset| + A exceeds the
    # server's theta_limit_deg: only the server knows that, and its message shows by Amplitude.
    limit = status(server)["theta_limit_deg"]
    page.get_by_label("Amplitude (deg)", exact=True).fill(str(limit - 10))
    page.get_by_label("Offset (deg)", exact=True).fill("20")
    page.get_by_role("button", name="Apply reference", exact=True).click()
    dash.wait("() => document.getElementById('err-amplitude_deg').textContent !== ''")
    shown = page.locator("#err-amplitude_deg").inner_text()
    assert "theta_limit_deg" in shown and f"{limit + 10:g}" in shown
    assert get(server.base_url + "/api/reference")["freq_hz"] == 0.2  # unchanged
    assert [p for p in dash.problems if "422" not in p] == []


def test_keyboard_reaches_estop_first_and_enter_applies_gains(
    hardware: None, dash: Page, server: LiveServer
) -> None:
    page = dash.page
    page.locator("body").focus()
    page.keyboard.press("Tab")
    assert dash.js("() => document.activeElement.textContent.trim()") == "E-STOP"
    # Gains can be set without a mouse: focus by label, type, Enter submits the form (Apply).
    page.get_by_label("k_s (rad/s)", exact=True).focus()
    page.keyboard.press("Control+A")
    page.keyboard.type("11.5")
    page.keyboard.press("Enter")
    dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('applied at k=')")
    assert get(server.base_url + "/api/controller")["k_s"] == 11.5
