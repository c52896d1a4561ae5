"""Browser tests of issue 14: user presets, run labels, what a reset keeps, the paper-mode flag.

Debian's Chromium, driven by Playwright, against a real ``pam-control serve`` (the twin,
recording to a temp database; and the rig emulator behind ``--plant udp`` for the real-rig
question). The page helper, the browser and the REST helpers are ``test_browser.py``'s; waits
are conditions, never sleeps.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import Page, browser, call, get, real_rig_server, status

__all__ = ["browser"]  # the fixture, imported for pytest


@pytest.fixture
def rec_server(tmp_path: Path) -> Iterator[LiveServer]:
    srv = LiveServer(args=[], env={"PAM_DB": str(tmp_path / "runs.db")}).start()
    yield srv
    srv.stop()


def test_save_apply_delete_a_user_preset_and_label_a_run(
    browser: Any, rec_server: LiveServer
) -> None:
    srv = rec_server
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    try:
        code, body = call("PATCH", srv.base_url + "/api/controller", {"k_s": 9.5})
        assert code == 200, body
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        page = dash.page
        # Save the settings the loop runs now.
        page.get_by_role("button", name="Save as preset…", exact=True).click()
        page.get_by_label("Save as", exact=True).fill("k_s-9.5")
        page.get_by_role("button", name="Save preset", exact=True).click()
        dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('saved preset')")
        listed = get(srv.base_url + "/api/controller/presets")["presets"]
        mine = [p for p in listed if not p["builtin"]]
        assert [(p["name"], p["body"]["k_s"]) for p in mine] == [("k_s-9.5", 9.5)]
        group = page.locator("#ctl-preset optgroup[label='your presets'] option")
        assert group.evaluate_all("os => os.map(o => o.value)") == ["k_s-9.5"]
        # A clash with a built-in name: the server's message, nothing saved.
        page.get_by_role("button", name="Save as preset…", exact=True).click()
        page.get_by_label("Save as", exact=True).fill("paper")
        page.get_by_role("button", name="Save preset", exact=True).click()
        dash.wait(
            "() => document.getElementById('preset-save-msg').textContent.includes('built-in')"
        )
        assert page.get_by_role("button", name="E-STOP", exact=True).is_enabled()
        page.get_by_role("button", name="Cancel", exact=True).click()
        dash.wait("() => !document.getElementById('dlg-preset').open")
        # Apply it after another preset: exactly as a built-in one.
        code, _ = call("PUT", srv.base_url + "/api/controller", {"preset": "baseline"})
        assert code == 200
        dash.wait("() => document.getElementById('ctl-now').textContent === 'preset baseline'")
        page.get_by_label("Preset", exact=True).select_option("k_s-9.5")
        assert page.get_by_role("button", name="Delete preset", exact=True).is_enabled()
        page.get_by_role("button", name="Apply preset", exact=True).click()
        dash.wait("() => document.getElementById('ctl-now').textContent === 'preset k_s-9.5'")
        ctl = get(srv.base_url + "/api/controller")
        assert (ctl["preset"], ctl["type"], ctl["k_s"]) == ("k_s-9.5", "asmc_hw", 9.5)
        # A built-in preset cannot be deleted from the page; the user's can.
        page.get_by_label("Preset", exact=True).select_option("hardware")
        assert page.get_by_role("button", name="Delete preset", exact=True).is_disabled()
        page.get_by_label("Preset", exact=True).select_option("k_s-9.5")
        page.get_by_role("button", name="Delete preset", exact=True).click()
        dash.wait("() => document.getElementById('ctl-msg').textContent.startsWith('deleted')")
        assert all(p["builtin"] for p in get(srv.base_url + "/api/controller/presets")["presets"])
        assert group.count() == 0

        # A run label at Start; then label and notes edited in the runs drawer.
        page.get_by_label("Run label", exact=True).fill("browser run")
        page.get_by_role("button", name="Start", exact=True).click()
        dash.wait("() => document.getElementById('run-msg').textContent.includes('browser run')")
        code, _ = call("POST", srv.base_url + "/api/stop")
        assert code == 200
        page.get_by_role("button", name="Open runs", exact=True).click()
        row = page.locator("#runs-list .run-row").first
        dash.wait(
            "() => { const r = document.querySelector('#runs-list .run-row');"
            " return r && r.textContent.includes('browser run')"
            " && r.textContent.includes('stopped'); }"
        )
        rid = int(row.get_attribute("data-run") or 0)
        text = row.inner_text()
        assert "asmc_hw" in text and "preset k_s-9.5" in text and "k_s=9.5" in text
        page.get_by_role("button", name=f"Edit label of run {rid}", exact=True).click()
        page.get_by_label(f"Label of run {rid}", exact=True).fill("renamed")
        page.get_by_label(f"Notes of run {rid}", exact=True).fill("valve 2 sticky\nline 2")
        page.get_by_role("button", name=f"Save label of run {rid}", exact=True).click()
        dash.wait(
            "() => document.getElementById('runs-msg').textContent.includes('saved')"
            " && document.querySelector('#runs-list .run-row .run-label').textContent === 'renamed'"
        )
        run = get(srv.base_url + f"/api/runs/{rid}")
        assert (run["label"], run["notes"]) == ("renamed", "valve 2 sticky\nline 2")
        # Reset says what it kept.
        page.get_by_role("button", name="Close runs", exact=True).click()
        page.get_by_role("button", name="Reset", exact=True).click()
        dash.wait("() => document.getElementById('run-msg').textContent.includes('kept:')")
        msg = page.locator("#run-msg").inner_text()
        assert "controller settings" in msg and "preset" in msg and "cleared:" in msg
        dash.shot("dashboard-user-presets.png")
        assert [p for p in dash.problems if "409" not in p] == []
    finally:
        ctx.close()


def test_paper_mode_set_by_a_script_is_flagged_and_start_asks_on_a_real_rig(browser: Any) -> None:
    with real_rig_server(browser) as (ctx, srv, _rig_port):
        dash = Page(ctx.new_page(), srv.base_url)
        dash.open()
        page = dash.page
        flag = page.locator("#paper-flag")
        assert flag.is_hidden()
        # A script arms paper mode behind the page's back: the header says so at once.
        url = srv.base_url + "/api/controller?confirm=paper"
        code, body = call("PUT", url, {"preset": "paper"})
        assert code == 200, body
        dash.wait("() => !document.getElementById('paper-flag').hidden")
        tip = flag.get_attribute("title") or ""
        assert "no anti-windup" in tip and "saturates" in tip
        # Start asks first; Cancel starts nothing.
        page.get_by_role("button", name="Start", exact=True).click()
        dash.wait("() => document.getElementById('dlg-paper').open")
        assert "PAPER MODE" in page.locator("#dlg-paper-text").inner_text()
        assert page.get_by_role("button", name="E-STOP", exact=True).is_enabled()
        page.get_by_role("button", name="Cancel", exact=True).click()
        dash.wait(
            "() => document.getElementById('run-msg').textContent"
            " === 'not started: paper mode was not confirmed'"
        )
        assert status(srv)["state"] != "running"
        page.get_by_role("button", name="Start", exact=True).click()
        dash.wait("() => document.getElementById('dlg-paper').open")
        page.get_by_role("button", name="Start in paper mode", exact=True).click()
        dash.wait("() => document.getElementById('run-msg').textContent.startsWith('start at k=')")
        # Started (the paper's law may trip the rig within seconds: that is the point of asking).
        assert status(srv)["state"] in ("running", "safe")
        code, _ = call("POST", srv.base_url + "/api/stop")
        assert code == 200
        # Leaving paper mode clears the flag.
        code, _ = call("PUT", srv.base_url + "/api/controller", {"preset": "hardware"})
        assert code == 200
        dash.wait("() => document.getElementById('paper-flag').hidden")
        assert dash.problems == []
