"""The control lock on the page (issue 23): two operators and a viewer share one rig.

A real ``pam-control serve`` with an operator token and a viewer token (the control lock is on
with a token), recording; three Chromium contexts: operators A and B, and a viewer. Checked: A's
gain change takes the lock (A's header reads "you drive"), B's header reads "driven by A" and
its panel says a change will be refused; B's change is refused with A's name in its message; B
takes over through the page's own question (not ``window.confirm``); B's change then applies,
A's header reads "driven by B"; the run's events record the take-over with ``by`` (B) and
``previous`` (A). The viewer's controls are read only, with no Take over, and its E-STOP works.
Screenshots: ``artifacts/lock-*.png``.
"""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import ARTIFACTS, WAIT_MS, Page, browser
from test_browser_phone import HEADER_CUTS_JS

__all__ = ["browser"]  # the fixture, imported for pytest

TOKEN = "lock-operator-token-0123"
VIEWER = "lock-viewer-token-4567"


def auth_call(srv: LiveServer, method: str, path: str, token: str = TOKEN) -> tuple[int, Any]:
    req = urllib.request.Request(srv.base_url + path, method=method)
    req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"null")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    db = tmp_path_factory.mktemp("lock") / "runs.db"
    args = ["--plant", "twin", "--autostart", "--token", TOKEN]
    srv = LiveServer(args=args, env={"PAM_DB": str(db), "PAM_VIEWER_TOKEN": VIEWER}).start()
    yield srv
    srv.stop()
    if srv.log_path is not None:
        srv.log_path.unlink(missing_ok=True)


def open_as(browser: Any, srv: LiveServer, token: str, name: str | None) -> tuple[Any, Page]:
    """A fresh context (its own storage) on the page with ``token``; ``name`` typed into the
    name question the page asks once (None: a viewer, who is not asked)."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    dash = Page(ctx.new_page(), srv.base_url)
    dash.page.goto(f"{srv.base_url}/?token={token}")
    dash.wait("() => window.__pam && __pam.state.connected && __pam.stats.draws > 2")
    dash.wait("() => !document.getElementById('lock-box').hidden")
    if name is not None:
        dash.wait("() => document.getElementById('dlg-name').open")
        dash.page.locator("#op-name-input").fill(name)
        dash.page.get_by_role("button", name="Save name", exact=True).click()
        dash.wait("(n) => document.getElementById('op-name').textContent === n", name)
    else:
        assert not dash.js("() => document.getElementById('dlg-name').open")
    dash.wait("() => document.querySelectorAll('#ctl-preset option').length > 0")
    return ctx, dash


def pill(dash: Page) -> str:
    return str(dash.js("() => document.getElementById('lock-state').textContent"))


def wait_pill(dash: Page, pattern: str) -> None:
    dash.wait(
        "(p) => new RegExp(p).test(document.getElementById('lock-state').textContent)", pattern
    )


def apply_lam(dash: Page, value: str) -> str:
    """Type lam and press Apply; the controller panel's message once the reply came."""
    dash.js("() => { document.getElementById('ctl-msg').textContent = ''; }")
    dash.page.get_by_label("lam (rad/s)", exact=True).fill(value)
    dash.page.get_by_role("button", name="Apply", exact=True).click()
    dash.wait("() => document.getElementById('ctl-msg').textContent !== ''")
    return str(dash.js("() => document.getElementById('ctl-msg').textContent"))


def shot(dash: Page, name: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    dash.page.screenshot(path=str(ARTIFACTS / f"lock-{name}.png"))


def take_over_event(srv: LiveServer) -> dict[str, Any]:
    """The run's recorded ``control`` event of the take-over (the recorder commits within
    its interval: polled, a condition with a bound)."""
    deadline = time.monotonic() + WAIT_MS / 1000
    while time.monotonic() < deadline:
        st, runs = auth_call(srv, "GET", "/api/runs?limit=1")
        assert st == 200, runs
        rid = runs["runs"][0]["id"]
        st, run = auth_call(srv, "GET", f"/api/runs/{rid}")
        assert st == 200, run
        for ev in run["events"]:
            if ev["kind"] == "control" and ev.get("action") == "taken over":
                return dict(ev)
        time.sleep(0.05)
    raise AssertionError("no take-over among the run's events")


def test_two_operators_and_a_viewer_share_the_rig(browser: Any, server: LiveServer) -> None:
    ctx_a, a = open_as(browser, server, TOKEN, "Alice")
    ctx_b, b = open_as(browser, server, TOKEN, "Bob")
    ctx_v, v = open_as(browser, server, VIEWER, None)
    try:
        assert pill(a) == "free" and pill(b) == "free"
        assert a.js("() => document.getElementById('btn-take').hidden")

        # A changes a gain: A holds the lock; B sees who drives, and that a change is refused
        assert apply_lam(a, "13.5").startswith("applied")
        wait_pill(a, "^you drive$")
        wait_pill(b, "^driven by Alice since \\d\\d:\\d\\d:\\d\\d$")
        assert b.js("() => !document.getElementById('btn-take').hidden")
        note = b.js(
            "() => { const n = document.getElementById('lock-note');"
            " return n.hidden ? null : n.textContent; }"
        )
        assert note is not None and "Alice" in note and "refused" in note
        assert b.js(HEADER_CUTS_JS) == []  # the header (in two rows now) clips nothing
        shot(b, "b-driven-by-a")

        # B's change is refused with A's name in the page's message
        msg = apply_lam(b, "14.5")
        assert "Alice" in msg and "refused" in msg, msg
        st, body = auth_call(server, "GET", "/api/controller")
        assert st == 200 and body["lam"] == 13.5

        # B takes over: the page's own question, then B's change applies
        b.page.get_by_role("button", name="Take over", exact=True).click()
        b.wait("() => document.getElementById('dlg-ask').open")
        assert "Alice" in b.js("() => document.getElementById('dlg-ask-text').textContent")
        assert b.js("() => !document.querySelector('dialog:modal')")
        shot(b, "b-take-over-question")
        b.page.locator("#btn-ask-ok").click()
        wait_pill(b, "^you drive$")
        assert apply_lam(b, "14.5").startswith("applied")
        st, body = auth_call(server, "GET", "/api/controller")
        assert st == 200 and body["lam"] == 14.5
        wait_pill(a, "^driven by Bob since ")
        shot(a, "a-driven-by-b")

        # the run records the take-over, by whom and from whom
        ev = take_over_event(server)
        assert ev["by"]["name"] == "Bob" and ev["by"]["role"] == "operator"
        assert ev["holder"]["name"] == "Bob" and ev["previous"]["name"] == "Alice"

        # the viewer: who drives, read-only controls, no Take over, E-STOP allowed
        wait_pill(v, "^driven by Bob since ")
        assert v.js("() => document.getElementById('btn-take').hidden")
        assert v.js("() => document.getElementById('btn-apply').disabled")
        assert v.js("() => document.getElementById('btn-start').disabled")
        assert v.js("() => document.getElementById('sel-estop').disabled")
        assert v.js("() => !document.getElementById('btn-runs').disabled")  # reading stays
        assert v.js("() => !document.getElementById('btn-estop').disabled")
        assert "View only" in v.js("() => document.getElementById('lock-note').textContent")
        shot(v, "viewer")
        v.page.locator("#btn-estop").click()
        v.wait("() => /^estop( at k=\\d+)?$/.test(document.getElementById('run-msg').textContent)")
        st, status = auth_call(server, "GET", "/api/status", VIEWER)
        assert st == 200 and status["state"] == "safe"

        # the only refusals were B's change (409) before it took over
        assert a.problems == []
        assert [p for p in b.problems if "409" not in p] == []
        assert v.problems == []
    finally:
        for ctx in (ctx_a, ctx_b, ctx_v):
            ctx.close()


def test_the_name_is_kept_and_the_session_is_per_tab(browser: Any, server: LiveServer) -> None:
    ctx, dash = open_as(browser, server, TOKEN, "Carol")
    try:
        st = dash.js("() => __pam.control.info")
        assert st["you"]["name"] == "Carol" and st["you"]["session"].startswith("tab-")
        # a second tab of the same browser: the same name (not asked again), its own session
        other = Page(ctx.new_page(), server.base_url)
        other.page.goto(f"{server.base_url}/?token={TOKEN}")
        other.wait("() => window.__pam && __pam.control.info !== null")
        you = other.js("() => __pam.control.info.you")
        assert you["name"] == "Carol" and you["session"] != st["you"]["session"]
        assert not other.js("() => document.getElementById('dlg-name').open")
        # a reload keeps the tab's session
        dash.page.reload()
        dash.wait("() => window.__pam && __pam.control.info !== null")
        assert dash.js("() => __pam.control.info.you.session") == st["you"]["session"]
    finally:
        ctx.close()


def test_the_lock_state_is_asked_again_without_an_event(browser: Any, server: LiveServer) -> None:
    """Between control events the page asks GET /api/control again (every 5 s with a lock): the
    holder's idle time it shows grows while nobody changes anything."""
    ctx, dash = open_as(browser, server, VIEWER, None)
    try:
        req = urllib.request.Request(server.base_url + "/api/control/take", method="POST")
        req.add_header("Authorization", f"Bearer {TOKEN}")
        req.add_header("X-PAM-Session", "script-idle")
        with urllib.request.urlopen(req, timeout=10) as resp:
            assert resp.status == 200
        wait_pill(dash, "driven by")
        first = dash.js("() => __pam.control.info.holder.idle_s")
        asked: list[str] = []
        dash.page.on("request", lambda r: asked.append(r.url) if "/api/control" in r.url else None)
        # no event in between: only the page's own polling can bring a newer idle time
        dash.wait("(t) => __pam.control.info.holder.idle_s > t + 3", first)
        assert any(u.endswith("/api/control") for u in asked)
        assert dash.js("() => __pam.control.info.holder.session") == "script-idle"
    finally:
        ctx.close()
