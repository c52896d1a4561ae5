"""E-STOP in reach on the page, always (issue 19, item 7): Chromium against a live, recording twin.

At 1920 x 1080, 1280 x 800, 1024 x 768 and 390 x 844, with a run in progress: E-STOP and its
safe-state selector lie inside the viewport, and with every dialog, drawer and panel of the page
open in turn (then all at once), the element at E-STOP's centre is E-STOP, no dialog is modal and
nothing around the button is inert; a real mouse click there puts the server in the safe state
(``GET /api/status``). The keyboard chord Ctrl+Shift+S does the same while a field of a dialog
has the focus, and types nothing into it.

Each layer is opened the way the page opens it (its own button's click handler, run by a script
because on a narrow screen the button itself may lie outside the view -- the phone layout is
issue 23's); the paper-mode question, which the page asks on a real rig only, is shown as
ctlpanel.js shows it; the token dialog comes from a 401 of ``/api/status``, as on a server whose
token the page lacks. Screenshots with Tune open: ``artifacts/estop-tune-<w>x<h>.png``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import ARTIFACTS, Page, browser, call, get, recording_twin, sync_api
from test_browser_runs import record_run

__all__ = ["browser"]  # the fixture, imported for pytest

LIST_LIMIT = 30  # the runs drawer's list (web/js/runs/format.js)
VIEWPORTS = [(1920, 1080), (1280, 800), (1024, 768), (390, 844)]
CHORD = "Control+Shift+S"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "estop-ui")


def chirp_run(server: LiveServer) -> int:
    """A short recorded chirp run, what the Bode panel needs, among the newest runs the drawer
    lists (each E-STOP here ends a run, so one is recorded again when it has left the list)."""
    newest = get(server.base_url + f"/api/runs?limit={LIST_LIMIT // 2}")["runs"]
    for run in newest:
        if run["reference"]["kind"] == "chirp" and run["ended"] == "stopped":
            return int(run["id"])
    # a run left going (a failed test's) would hold the sine it started with
    st, body = call("POST", server.base_url + "/api/stop")
    assert st == 200, body
    ref = {"kind": "chirp", "amplitude_deg": 10.0, "freq_hz": 0.5, "offset_deg": 0.0}
    ref |= {"freq_end_hz": 3.0, "chirp_duration_s": 4.0}
    st, body = call("PUT", server.base_url + "/api/reference", ref)
    assert st == 200, body
    run_id = record_run(server, 1000)
    sine = {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.1, "offset_deg": 0.0}
    st, body = call("PUT", server.base_url + "/api/reference", sine)
    assert st == 200, body
    return run_id


def open_page(browser: Any, server: LiveServer, w: int, h: int) -> tuple[Any, Page]:
    ctx = browser.new_context(viewport={"width": w, "height": h})
    dash = Page(ctx.new_page(), server.base_url)
    dash.open()
    # the safe-state modes and the controller panel (Tune… needs it) are in
    dash.wait("() => document.querySelectorAll('#sel-estop option').length > 0")
    dash.wait("() => document.querySelectorAll('#ctl-preset option').length > 0")
    return ctx, dash


def start_run(server: LiveServer) -> None:
    st, body = call("POST", server.base_url + "/api/start")
    assert st == 200, body
    assert get(server.base_url + "/api/status")["state"] == "running"


def click_js(dash: Page, selector: str) -> None:
    """The element's own click handler, wherever it lies (a script's click, not the mouse)."""
    dash.page.locator(selector).evaluate("e => e.click()")


# ------------------------------------------------------------------------ what must hold
REACH_JS = """([w, h]) => {
  const frame = () => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
  return frame().then(() => {
    const out = [];
    for (const id of ['btn-estop', 'sel-estop']) {
      const el = document.getElementById(id);
      const r = el.getBoundingClientRect();
      const inside = r.left >= 0 && r.top >= 0 && r.right <= w && r.bottom <= h;
      if (!(r.width > 0 && r.height > 0 && inside))
        out.push(`${id} outside the ${w}x${h} viewport: ${JSON.stringify(r.toJSON())}`);
      const cx = r.left + r.width / 2, cy = r.top + r.height / 2;
      const hit = document.elementFromPoint(cx, cy);
      if (!(hit && (hit === el || el.contains(hit))))
        out.push(`${id}: the element at its centre is ${hit ? hit.outerHTML.slice(0, 60) : null}`);
      if (el.closest('[inert]')) out.push(`${id} is inert`);
      if (el.disabled) out.push(`${id} is disabled`);
    }
    const modal = document.querySelector('dialog:modal');
    if (modal) out.push(`a modal dialog is open: #${modal.id}`);
    const r = document.getElementById('btn-estop').getBoundingClientRect();
    return {misses: out, x: r.left + r.width / 2, y: r.top + r.height / 2};
  });
}"""


def in_reach(dash: Page, w: int, h: int) -> tuple[list[str], float, float]:
    """What keeps E-STOP or its selector out of reach now (nothing: []), and E-STOP's centre."""
    r = dash.js(REACH_JS, [w, h])
    return r["misses"], r["x"], r["y"]


def estop_reply(dash: Page) -> None:
    """The page's E-STOP request has been answered (POST /api/estop answers once applied)."""
    dash.wait("() => /^estop( at k=\\d+)?$/.test(document.getElementById('run-msg').textContent)")


def clear_msg(dash: Page) -> None:
    dash.js("() => { document.getElementById('run-msg').textContent = ''; }")


# ------------------------------------------------------------------------ the layers
def open_bode(dash: Page, run_id: int) -> None:
    click_js(dash, "#btn-runs")
    dash.wait("(id) => document.querySelector(`.run-row[data-run='${id}']`) !== null", run_id)
    dash.page.get_by_role("button", name=f"Show details of run {run_id}", exact=True).evaluate(
        "e => e.click()"
    )
    dash.wait("() => document.getElementById('btn-bode') !== null")
    click_js(dash, "#btn-bode")
    dash.wait("() => { const b = document.getElementById('bode'); return !!b && !b.hidden; }")


def close_bode(dash: Page) -> None:
    click_js(dash, "#btn-bode-close")
    click_js(dash, "#btn-runs-close")


def open_restart_question(dash: Page, _run: int) -> None:
    # The button shows while the loop process is down; its question is what is checked here.
    if not dash.js("() => !!document.getElementById('dlg-ask')"):
        raise AssertionError("no question in the page: window.confirm, which blocks the page")
    dash.js(
        "() => { const b = document.getElementById('btn-loop-restart');"
        " b.hidden = false; b.click(); }"
    )
    dash.wait("() => document.getElementById('dlg-ask')?.open === true")


# name -> (open, close); each open returns once the layer is shown.
Layer = tuple[Callable[[Page, int], None], Callable[[Page], None]]


def button_layer(button: str, shown: str, close: str) -> Layer:
    def do_open(dash: Page, _run: int) -> None:
        click_js(dash, button)
        dash.wait(shown)

    return do_open, lambda dash: click_js(dash, close)


LAYERS: dict[str, Layer] = {
    "bode": (open_bode, close_bode),  # first: its run is then among the newest listed
    "tune": button_layer(
        "#btn-tune",
        "() => document.getElementById('dlg-tune')?.open"
        " && document.querySelectorAll('#tune-preset option').length > 1",
        "#tune-close",
    ),
    "save preset": button_layer(
        "#btn-preset-new",
        "() => document.getElementById('dlg-preset').open",
        "#btn-preset-save-cancel",
    ),
    "paper question": (
        lambda dash, _run: dash.js("() => document.getElementById('dlg-paper').show()"),
        lambda dash: click_js(dash, "#btn-paper-cancel"),
    ),
    "experiment": button_layer(
        "#btn-experiment", "() => document.getElementById('dlg-experiment')?.open", "#btn-exp-close"
    ),
    "runs drawer": button_layer(
        "#btn-runs",
        "() => !document.getElementById('runs-drawer').hidden"
        " && document.querySelectorAll('.run-row').length > 0",
        "#btn-runs-close",
    ),
    "analysis": button_layer(
        "#btn-analysis",
        "() => document.getElementById('analysis')?.hidden === false",
        "#btn-analysis",
    ),
    "scope": button_layer(
        "#btn-scope", "() => document.getElementById('scope')?.hidden === false", "#btn-scope"
    ),
    "restart question": (open_restart_question, lambda dash: click_js(dash, "#btn-ask-cancel")),
    "annotation input": button_layer(
        "#btn-annotate", "() => document.getElementById('dlg-note')?.open", "#btn-note-cancel"
    ),
    # the operator's name (shown in the header with a control lock; opened here by its button)
    "name question": button_layer(
        "#btn-op-name", "() => document.getElementById('dlg-name')?.open", "#btn-name-cancel"
    ),
    # Layouts of your own (issue 23): the Layout panel
    "layout": button_layer(
        "#btn-layout", "() => document.getElementById('dlg-layout')?.open", "#layout-close"
    ),
    "commission": button_layer(
        "#btn-commission",
        "() => document.getElementById('dlg-commission')?.open"
        " && document.getElementById('cm-status').textContent !== ''",
        "#cm-close",
    ),
}

#: The Commission panel asks GET /api/commission/current when it opens; 404 is "no job yet".
NO_JOB_YET = ("/api/commission/current", "status of 404")


def open_token_dialog(dash: Page) -> None:
    """A 401 from /api/status, as from a server whose token the page lacks: the page asks."""
    route = "**/api/status"
    dash.page.route(route, lambda r: r.fulfill(status=401, json={"detail": "token required"}))
    try:
        dash.wait("() => document.getElementById('dlg-token').open")
    finally:
        dash.page.unroute(route)


def click_estop_and_check(dash: Page, server: LiveServer, x: float, y: float) -> str | None:
    """A real mouse click at (x, y); None if the server went safe, else what happened."""
    clear_msg(dash)
    dash.page.mouse.click(x, y)
    estop_reply(dash)
    st = get(server.base_url + "/api/status")
    return None if st["state"] == "safe" and st["safe_state"] is True else f"state {st['state']}"


# ------------------------------------------------------------------------ tests
@pytest.mark.parametrize(("w", "h"), VIEWPORTS, ids=[f"{w}x{h}" for w, h in VIEWPORTS])
def test_estop_in_reach_and_clicked_with_every_layer_open(
    browser: Any, server: LiveServer, w: int, h: int
) -> None:
    chirp = chirp_run(server)
    ctx, dash = open_page(browser, server, w, h)
    misses: list[str] = []
    try:
        start_run(server)
        found, _, _ = in_reach(dash, w, h)
        misses += [f"page: {m}" for m in found]
        for name, (do_open, do_close) in LAYERS.items():
            start_run(server)
            try:
                do_open(dash, chirp)
            except (AssertionError, sync_api.TimeoutError) as err:
                misses.append(f"{name}: did not open: {str(err).splitlines()[0]}")
                continue
            found, x, y = in_reach(dash, w, h)
            misses += [f"{name}: {m}" for m in found]
            if name == "tune":
                ARTIFACTS.mkdir(exist_ok=True)
                dash.page.screenshot(path=str(ARTIFACTS / f"estop-tune-{w}x{h}.png"))
            if not found:  # a covered button's click lands elsewhere: no reply to wait for
                bad = click_estop_and_check(dash, server, x, y)
                if bad:
                    misses.append(f"{name}: the click left the server in {bad}")
            do_close(dash)

        # every layer at once (the Bode panel brings the runs drawer)
        start_run(server)
        opened = []
        for name, (do_open, _) in LAYERS.items():
            if name != "runs drawer":
                try:
                    do_open(dash, chirp)
                    opened.append(name)
                except (AssertionError, sync_api.TimeoutError) as err:
                    misses.append(f"all at once: {name}: did not open: {str(err).splitlines()[0]}")
        found, x, y = in_reach(dash, w, h)
        misses += [f"all at once: {m}" for m in found]
        if not found and (bad := click_estop_and_check(dash, server, x, y)):
            misses.append(f"all at once: the click left the server in {bad}")
        for name in opened:
            LAYERS[name][1](dash)

        # last, as it stops the page's stream: the token dialog
        start_run(server)
        open_token_dialog(dash)
        found, x, y = in_reach(dash, w, h)
        misses += [f"token dialog: {m}" for m in found]
        if not found and (bad := click_estop_and_check(dash, server, x, y)):
            misses.append(f"token dialog: the click left the server in {bad}")
        assert not misses, "E-STOP out of reach:\n" + "\n".join(misses)
        # the 401 above is the only refusal the page met (and "no commissioning job yet")
        refusals = [p for p in dash.problems if "401" not in p]
        assert [p for p in refusals if not any(x in p for x in NO_JOB_YET)] == []
    finally:
        ctx.close()


@pytest.mark.parametrize(("w", "h"), VIEWPORTS, ids=[f"{w}x{h}" for w, h in VIEWPORTS])
def test_estop_chord_while_a_dialog_field_has_focus(
    browser: Any, server: LiveServer, w: int, h: int
) -> None:
    ctx, dash = open_page(browser, server, w, h)
    try:
        fields = [
            ("#btn-tune", "#tune-seed", "dlg-tune"),
            ("#btn-commission", "#cm-window_deg", "dlg-commission"),
            ("#btn-experiment", "#exp-text", "dlg-experiment"),
            ("#btn-preset-new", "#ctl-preset-name", "dlg-preset"),
            ("#btn-annotate", "#note-text", "dlg-note"),
        ]
        is_open = "(id) => document.getElementById(id)?.open === true"
        for button, field, dialog in fields:
            start_run(server)
            click_js(dash, button)
            dash.wait(is_open, dialog)
            inp = dash.page.locator(field)
            inp.focus()
            assert dash.js("(s) => document.activeElement === document.querySelector(s)", field)
            before = inp.input_value()
            clear_msg(dash)
            dash.page.keyboard.press(CHORD)
            estop_reply(dash)
            st = get(server.base_url + "/api/status")
            assert st["state"] == "safe" and st["safe_state"] is True, (field, st["state"])
            assert inp.input_value() == before, field  # the chord typed nothing
            assert dash.js("(s) => document.activeElement === document.querySelector(s)", field)
            dash.page.keyboard.press("Escape")  # each dialog closes on Esc
            dash.wait("(id) => !document.getElementById(id).open", dialog)
        # the button says so, to the eye and to assistive technology
        btn = dash.page.locator("#btn-estop")
        assert btn.get_attribute("aria-keyshortcuts") == CHORD
        assert "Ctrl+Shift+S" in (btn.get_attribute("title") or "")
        assert [p for p in dash.problems if not any(x in p for x in NO_JOB_YET)] == []
    finally:
        ctx.close()
