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

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "artifacts"
TRACE_COLUMNS = ["k", "t", "ref", "theta", "e", "s", "p_hat", "u_raw", "u", "u1", "u2"]
TRACE_COLUMNS += ["load_kg", "p_true"]
WAIT_MS = 15_000  # upper bound of a condition wait; a pass normally takes a fraction of it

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


# ------------------------------------------------------------------------------ tests
def test_page_loads_without_console_errors_and_fits_1280x800(dash: Page) -> None:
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
    for name in ("E-STOP", "Start", "Stop", "Reset", "Apply", "Revert", "Apply reference"):
        box = page.get_by_role("button", name=name, exact=True).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, (name, box)
    for name in ("Add load", "Remove load", "Pause", "Download CSV"):
        box = page.get_by_role("button", name=name, exact=True).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 800, (name, box)
    for i in range(5):
        box = page.locator(".chart").nth(i).bounding_box()
        assert box is not None and box["y"] + box["height"] <= 801, (i, box)
    # Every control is labelled with its quantity (reachable by label, as a screen reader does).
    for label in (
        "K_sw (deg)",
        "α (alpha)",
        "φ (phi)",
        "Φ boundary layer (deg)",
        "Controller type",
        "Mode",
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


def test_set_k_sw_and_apply_changes_controller(dash: Page, server: LiveServer) -> None:
    page = dash.page
    old = get(server.base_url + "/api/controller")
    new_k_sw = 0.65 if old["k_sw"] != 0.65 else 0.7
    page.get_by_label("K_sw (deg)", exact=True).fill(str(new_k_sw))
    page.get_by_role("button", name="Apply", exact=True).click()
    dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('applied at k=')")
    ctl = get(server.base_url + "/api/controller")
    assert ctl["k_sw"] == new_k_sw
    assert {k: ctl[k] for k in ("type", "alpha", "phi", "mode")} == {
        k: old[k] for k in ("type", "alpha", "phi", "mode")
    }
    applied_k = int(page.locator("#ctl-msg").inner_text().split("k=")[1])
    # The change is an event: a marker at the tick it applied at.
    dash.wait(
        "(k) => __pam.state.events.some(e => e.kind === 'controller' && e.k === k)", applied_k
    )
    # Revert puts unapplied edits back to the applied set; the server is not touched.
    page.get_by_label("K_sw (deg)", exact=True).fill("3.5")
    page.get_by_role("button", name="Revert", exact=True).click()
    assert float(page.get_by_label("K_sw (deg)", exact=True).input_value()) == new_k_sw
    assert get(server.base_url + "/api/controller")["k_sw"] == new_k_sw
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


def test_estop_puts_server_in_safe_state(dash: Page, server: LiveServer) -> None:
    ensure_running(server)
    page = dash.page
    assert status(server)["running"] is True
    page.get_by_role("button", name="E-STOP", exact=True).click()
    dash.wait("() => document.getElementById('run-state').textContent === 'SAFE STATE'")
    st = status(server)
    assert st["safe_state"] is True and st["running"] is False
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


def test_bad_gain_is_refused_in_the_page(dash: Page, server: LiveServer) -> None:
    page = dash.page
    before = get(server.base_url + "/api/controller")
    page.get_by_label("α (alpha)", exact=True).fill("1.5")
    page.get_by_role("button", name="Apply", exact=True).click()
    assert page.locator("#err-alpha").inner_text() == "α must be in (0, 1)"
    assert page.get_by_label("α (alpha)", exact=True).get_attribute("aria-invalid") == "true"
    assert get(server.base_url + "/api/controller") == before  # nothing was sent


def test_bad_gain_shows_the_server_message(browser: Any, server: LiveServer) -> None:
    # The page takes its bounds from /openapi.json; with them stripped, only the server can
    # object, so what appears beside the field is the server's own message.
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()

    def strip_bounds(route: Any) -> None:
        resp = route.fetch()
        spec = resp.json()
        for schema in spec.get("components", {}).get("schemas", {}).values():
            for prop in schema.get("properties", {}).values():
                for alt in [prop, *prop.get("anyOf", [])]:
                    for key in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"):
                        alt.pop(key, None)
        route.fulfill(response=resp, json=spec)

    page.route("**/openapi.json", strip_bounds)
    dash = Page(page, server.base_url)
    dash.open()
    before = get(server.base_url + "/api/controller")
    page.get_by_label("K_sw (deg)", exact=True).fill("-1")
    page.get_by_role("button", name="Apply", exact=True).click()
    dash.wait("() => document.getElementById('err-k_sw').textContent !== ''")
    shown = page.locator("#err-k_sw").inner_text()
    code, body = call("PATCH", server.base_url + "/api/controller", {"k_sw": -1.0})
    assert code == 422
    entry = next(d for d in body["detail"] if d["field"] == "k_sw")
    assert entry["msg"] in shown and entry["allowed"] in shown
    assert get(server.base_url + "/api/controller") == before
    dash.shot("dashboard-bad-gain.png")
    # The only failed request is the rejected PATCH itself, answered 422.
    assert [p for p in dash.problems if "422" not in p] == []
    ctx.close()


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


def test_download_csv_has_the_trace_columns(dash: Page) -> None:
    page = dash.page
    dash.wait("() => __pam.ring.length > 1000")
    with page.expect_download() as info:
        page.get_by_role("button", name="Download CSV", exact=True).click()
    text = Path(info.value.path()).read_text()
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == TRACE_COLUMNS
    data = rows[1:]
    ks = [int(r[0]) for r in data]
    assert len(ks) > 900 and all(b - a == 1 for a, b in itertools.pairwise(ks))
    for r in data:
        k, t = int(r[0]), float(r[1])
        assert t == pytest.approx(k * 0.005)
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
        assert "SIGKILL" in dash.js("() => document.getElementById('alarms').textContent")
        assert dash.js("() => document.getElementById('conn-state').textContent") == "connected"
        dash.shot("dashboard-loop-down.png")
        st, body = call("POST", srv.base_url + "/api/loop/restart")
        assert st == 200, body
        pids.append(int(body["pid"]))
        dash.wait("() => document.getElementById('run-state').textContent === 'SAFE STATE'")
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
        page.get_by_label("K_sw (deg)", exact=True).fill("0.55")
        page.get_by_role("button", name="Apply", exact=True).click()
        dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('applied')")
        st, body = call_auth("GET", srv.base_url + "/api/controller", token)
        assert st == 200 and body["k_sw"] == 0.55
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


def test_real_rig_is_unmistakable(browser: Any) -> None:
    rig, rig_port = start_rig_emulator()
    srv = None
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        args = ["--plant", "udp", "--rig", f"127.0.0.1:{rig_port}", "--no-record"]
        srv = LiveServer(args=args).start()
        assert status(srv)["simulated"] is False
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
    finally:
        ctx.close()
        if srv is not None:
            srv.stop()
        rig.terminate()
        rig.wait(10)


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
    dash: Page, server: LiveServer
) -> None:
    page = dash.page
    page.locator("body").focus()
    page.keyboard.press("Tab")
    assert dash.js("() => document.activeElement.textContent.trim()") == "E-STOP"
    # Gains can be set without a mouse: focus by label, type, Enter submits the form (Apply).
    page.get_by_label("α (alpha)", exact=True).focus()
    page.keyboard.press("Control+A")
    page.keyboard.type("0.12")
    page.keyboard.press("Enter")
    dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('applied at k=')")
    assert get(server.base_url + "/api/controller")["alpha"] == 0.12
