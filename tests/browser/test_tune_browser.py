"""Browser test of the Tune dialog (web/js/tune.js) on a live twin server, in Chromium.

Open Tune from the controller panel, start a small tune, watch the progress bar and the best cost
move (what the page showed, ``window.__pamTune.seen``, against the job's own record), read the
result table against ``GET /api/tune/{id}``, press Apply and check that the loop then runs the
tune's ``controller`` exactly (``GET /api/controller``); Cancel ends a long tune ``cancelled``.
The screenshot goes to artifacts/dashboard-tune.png.
"""

from __future__ import annotations

from collections.abc import Iterator
from decimal import ROUND_HALF_UP, Decimal
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import ARTIFACTS, Page, browser, call, controller, get, put_preset, serve

__all__ = ["browser"]  # the fixture, imported for pytest


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    # its own run database, so the user preset saved below lands in a file of this test's
    srv = serve(PAM_DB=str(tmp_path_factory.mktemp("tune") / "runs.db"))
    yield srv
    srv.stop()


@pytest.fixture
def dash(browser: Any, server: LiveServer) -> Iterator[Page]:
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    p = Page(ctx.new_page(), server.base_url)
    p.open()
    yield p
    ctx.close()


def fill(dash: Page, values: dict[str, str]) -> None:
    for sel, v in values.items():
        loc = dash.page.locator(sel)
        if loc.evaluate("e => e.tagName") == "SELECT":
            loc.select_option(v)
        else:
            loc.fill(v)


def fmt(v: float) -> str:
    """JavaScript's ``v.toPrecision(4)``, as the page writes a number (ECMA-262's rule)."""
    if v == 0:
        return "0.000"
    x = Decimal(v)  # the double exactly; a tie goes to the larger digits, as in JavaScript
    e = x.adjusted()
    digits = x.scaleb(-e).quantize(Decimal("1.000"), ROUND_HALF_UP)
    if abs(digits) >= 10:
        e += 1
        digits = x.scaleb(-e).quantize(Decimal("1.000"), ROUND_HALF_UP)
    if e < -6 or e >= 4:
        return f"{digits}e{'+' if e >= 0 else '-'}{abs(e)}"
    return str(digits.scaleb(e).quantize(Decimal(1).scaleb(e - 3)))


def test_tune_shows_progress_then_apply_puts_the_result(dash: Page, server: LiveServer) -> None:
    put_preset(server, "hardware")
    dash.page.get_by_role("button", name="Tune…").click()
    dash.wait("() => document.getElementById('dlg-tune').open")
    dash.wait("() => document.querySelectorAll('#tune-preset option').length > 1")
    budget = 14
    fill(
        dash,
        {
            "#tune-preset": "hardware",
            "#tune-plant": "twin",
            "#tune-seed": "4",
            "#tune-budget": str(budget),
            "#tune-variants": "0",
            "#tune-cells": "pure:0.8",
            "#tune-duration": "4",
        },
    )
    dash.page.locator("#tune-start").click()
    dash.wait("() => __pamTune.last && __pamTune.last.state === 'done'")
    job = dash.js("() => __pamTune.last")
    srv_job = get(server.base_url + f"/api/tune/{job['id']}")
    res = srv_job["result"]
    assert job["result"] == res
    assert res["budget"] == budget and res["seed"] == 4 and res["plant"] == "twin"
    assert res["preset"] == "hardware" and res["duration_s"] == 4.0
    assert res["cells"] == [["pure_sine", 0.8]] and len(res["variants"]) == 2

    # What the page showed while it ran: the bar at the evaluations, never going back.
    seen = [s for s in dash.js("() => __pamTune.seen") if s["id"] == job["id"]]
    assert any(s["state"] == "running" and 1 <= s["evaluations"] < budget for s in seen), seen
    evals = [s["evaluations"] for s in seen]
    assert evals == sorted(evals)
    bests = [s["best_cost"] for s in seen if s["best_cost"] is not None]
    assert bests == sorted(bests, reverse=True) and bests[-1] == res["cost"]
    for s in seen:
        assert s["max"] == budget
        assert s["bar"] == (budget if s["state"] == "done" else s["evaluations"])
        assert f"{s['evaluations']}/{budget} evaluations" in s["text"]

    # The result table: start and tuned gains and costs, as the job has them.
    rows = dash.js(
        "() => [...document.querySelectorAll('#tune-table tbody tr')]"
        ".map(tr => [...tr.children].map(c => c.textContent))"
    )
    want = [
        [f["name"], fmt(res["start_controller"][f["name"]]), fmt(res["controller"][f["name"]])]
        for f in res["fields"]
    ]
    want.append(["cost", fmt(res["start_cost"]), fmt(res["cost"])])
    assert [r[:3] for r in rows] == want

    ARTIFACTS.mkdir(exist_ok=True)
    dash.page.locator("#tune-apply").click()
    dash.wait(
        "() => /applied at k = \\d+/.test(document.getElementById('tune-apply-msg').textContent)"
    )
    assert controller(server) == res["controller"]
    reply = dash.js("() => __pamTune.applied")
    assert {k: reply[k] for k in res["controller"]} == res["controller"]
    assert f"applied at k = {reply['k']}" in dash.page.locator("#tune-apply-msg").text_content()
    dash.page.locator("#dlg-tune").screenshot(path=str(ARTIFACTS / "dashboard-tune.png"))
    assert dash.problems == []


def test_cancel_ends_a_long_tune(dash: Page, server: LiveServer) -> None:
    # a user preset saved before the dialog opens is offered as a start, marked as the user's
    presets = server.base_url + "/api/controller/presets"
    hw = next(p["body"] for p in get(presets)["presets"] if p["name"] == "hardware")
    st, saved = call("POST", presets, {"name": "mine-hw", "controller": hw})
    assert st == 201, saved
    dash.page.get_by_role("button", name="Tune…").click()
    dash.wait("() => document.querySelectorAll('#tune-preset option').length > 1")
    label = dash.js(
        "() => document.querySelector('#tune-preset option[value=mine-hw]')?.textContent"
    )
    assert label == "mine-hw (asmc_hw, yours)"
    call("DELETE", presets + "/mine-hw")
    fill(dash, {"#tune-plant": "twin", "#tune-budget": "2000", "#tune-variants": "0",
                "#tune-cells": "pure:0.8", "#tune-duration": "20"})  # fmt: skip
    dash.page.locator("#tune-start").click()
    dash.wait("() => __pamTune.last && __pamTune.last.state === 'running'")
    job_id = dash.js("() => __pamTune.last.id")
    dash.wait("() => !document.getElementById('tune-cancel').disabled")
    dash.page.locator("#tune-cancel").click()
    dash.wait("() => __pamTune.last.state === 'cancelled'")
    assert get(server.base_url + f"/api/tune/{job_id}")["state"] == "cancelled"
    assert "cancelled" in dash.page.locator("#tune-status").text_content()
    assert not dash.page.locator("#tune-start").is_disabled()
    assert dash.problems == []
