"""The rig link in the header (issue 23): Chromium against ``serve --plant udp`` and the UDP rig
emulator (``pam-control rig``), and against the twin.

The header's green ``connected`` pill is the page's own WebSocket; before this change it was all
the header said about links, so after a rig-link trip it still showed green, the link's figures
were only in ``/api/status``, and the alarm text was cut ("trip: rig link stale: n..."). This
test failed then (there was no rig link group). Now a ``Rig link`` group shows the link's state
from ``/api/status`` ``link`` -- ``ok`` with its loss (lost / sent) and round trip (p50 / p99),
red ``TRIP`` once the loop tripped on it, ``simulated`` for the twin -- and the alarms' whole
text is their title and opens under the header on a tap, below E-STOP.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import LiveServer, wait_until
from test_browser import (
    ARTIFACTS,
    Page,
    browser,
    call,
    get,
    serve,
    start_rig_emulator,
    status,
)

__all__ = ["browser"]  # the fixture, imported for pytest

RED = "rgb(192, 22, 43)"  # --bad


@pytest.fixture
def udp() -> Iterator[tuple[Any, LiveServer, int]]:
    """The rig emulator and a server on the UDP plant against it; both stopped afterwards."""
    rig, rig_port = start_rig_emulator()
    srv = None
    try:
        args = ["--plant", "udp", "--rig", f"127.0.0.1:{rig_port}", "--no-record"]
        srv = LiveServer(args=args).start()
        assert status(srv)["simulated"] is False
        yield rig, srv, rig_port
    finally:
        if srv is not None:
            srv.stop()
        if rig.poll() is None:
            rig.terminate()
        rig.wait(10)


def test_rig_link_state_loss_rtt_and_a_trip(
    browser: Any, udp: tuple[Any, LiveServer, int], tmp_path: Path
) -> None:
    rig, srv, rig_port = udp
    base = srv.base_url
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        dash = Page(ctx.new_page(), base)
        dash.open()
        page = dash.page
        dash.wait("() => document.getElementById('rig-state').textContent === 'ok'")
        assert "rig-ok" in (page.locator("#rig-state").get_attribute("class") or "")
        figs = page.locator("#rig-figs").inner_text()
        assert figs.startswith("loss ") and " % · rtt " in figs and figs.endswith(" ms"), figs
        link = status(srv)["link"]
        assert link["sent"] > 0 and link["rtt_p50_ms"] is not None
        title = page.locator("#rig-link").get_attribute("title") or ""
        assert f"127.0.0.1:{rig_port}" in title and "healthy" in title, title

        # a run, then the rig goes away: the loop trips on the stale link
        st, body = call("POST", base + "/api/start")
        assert st == 200, body
        dash.wait("() => __pam.state.run.from !== null && __pam.state.run.to === null")
        rig.terminate()
        rig.wait(10)
        assert wait_until(lambda: any(a["source"] == "trip" for a in status(srv)["alarms"]), 30)
        alarm = next(a for a in status(srv)["alarms"] if a["source"] == "trip")
        assert "rig link" in alarm["reason"]
        dash.wait("() => document.getElementById('rig-state').textContent === 'TRIP'", None)
        pill = page.locator("#rig-state")
        assert "rig-trip" in (pill.get_attribute("class") or "")
        assert pill.evaluate("e => getComputedStyle(e).backgroundColor") == RED
        assert alarm["reason"] in (page.locator("#rig-link").get_attribute("title") or "")
        # the page's own link is still up: that pill says so, and only that
        assert page.locator("#conn-state").inner_text() == "connected"

        # the whole alarm text: its title, and a tap opens it
        want = f"trip: {alarm['reason']} (k={alarm['k']})"
        dash.wait("(w) => document.getElementById('alarms').textContent.includes(w)", want)
        al = page.locator("#alarms")
        assert want in (al.get_attribute("title") or "")
        full = page.locator("#alarms-full")
        assert full.is_hidden()
        al.click()
        assert full.is_visible() and want in full.inner_text()
        assert al.get_attribute("aria-expanded") == "true"
        box = full.bounding_box()
        assert box is not None and box["x"] >= 0 and box["x"] + box["width"] <= 1280
        # E-STOP stays above it
        hit = dash.js(
            "() => { const b = document.getElementById('btn-estop').getBoundingClientRect();"
            " const h = document.elementFromPoint(b.left + b.width / 2, b.top + b.height / 2);"
            " return h && h.id; }"
        )
        assert hit == "btn-estop"
        path = tmp_path / "rig-link-trip.png"
        page.screenshot(path=str(path))
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-rig-link-trip.png"))
        al.click()
        assert full.is_hidden()
        assert dash.problems == []
    finally:
        ctx.close()


def test_twin_says_simulated(browser: Any) -> None:
    srv = serve()
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        assert "link" not in get(srv.base_url + "/api/status")
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        dash.wait("() => document.getElementById('rig-state').textContent === 'simulated'")
        assert "rig-sim" in (dash.page.locator("#rig-state").get_attribute("class") or "")
        assert dash.page.locator("#rig-figs").is_hidden()
        assert dash.problems == []
    finally:
        ctx.close()
        srv.stop()
