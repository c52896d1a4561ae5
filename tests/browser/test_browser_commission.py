"""The dashboard's Commission panel (issue 21): Chromium against a live twin and its real job.

The panel starts a commissioning job (``POST /api/commission``), follows it (``GET
/api/commission/{id}`` about twice a second and each stream event of kind ``commission``), lists
the seven stages with their figures and a chart of each stage's trace (θ and u, the window's
band on θ), cancels, shows the E-STOP's end of the job, the result (the polarity stage's fix for
an inverted rig) and applies the profile.

The jobs the page starts are the server's own (:class:`Job` follows them over REST). The body the
page posts is checked as sent; on its way to the server the test adds shorter identification and
verification runs and no robust tuner (:data:`FAST`, the job's own optional fields), so a job
takes about 30 s instead of 100: what the page shows does not depend on the lengths, and the
tuner in its process is tested through the loop process in ``tests/e2e/test_commission_live.py``.
Screenshots: ``artifacts/commission-<stage>.png`` for every stage, ``commission-result.png``,
``commission-polarity-fix.png``, ``commission-phone.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urlparse

import pytest
from conftest import LiveServer
from test_browser import Page, browser, call, get, kinds_of, recording_twin
from test_browser_estop import in_reach

from pam_control.commissioning.sequence import (
    SIGN_FIX,
    STAGES,
)

__all__ = ["browser"]  # the fixture, imported for pytest

#: Shorter identification and verification runs (the job's own optional lengths, s) and no
#: robust tuner, for every job the tests start (from the page or outside it): about 30 s each on
#: the twin instead of 100.
FAST: dict[str, Any] = {"ident_s": 10.0, "small_s": 4.0, "verify_s": 5.0, "tune_budget": 0}

TRACE_POINTS = 400
#: A 404 of ``GET /api/commission/current`` means "no job yet": expected, not a problem.
NOT_A_PROBLEM = ("/api/commission/current", "status of 404")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "commission-ui")


@pytest.fixture(scope="module")
def inverted_server(
    server: LiveServer, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[LiveServer]:
    """A rig whose measured angle is inverted: a twin served with ``--invert-theta``."""
    db = tmp_path_factory.mktemp("commission-inverted") / "runs.db"
    srv = LiveServer(args=["--plant", "twin", "--invert-theta"], env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()


def problems(dash: Page) -> list[str]:
    """The page's problems, less the expected 404 of a server that has had no job yet."""
    return [p for p in dash.problems if not any(x in p for x in NOT_A_PROBLEM)]


# ------------------------------------------------------------------ the job
class Job:
    """The server's own job: the stages come at the loop's pace; ``advance`` and ``finish`` wait
    on the server (``GET /api/commission/{id}``) for the next stage, or for the job's end."""

    """The server's commissioning job, followed over REST."""

    def __init__(self, server: LiveServer) -> None:
        self.server = server

    def _view(self, job: dict[str, Any] | None) -> dict[str, Any]:
        path = "current" if job is None else job["id"]
        return dict(get(self.server.base_url + f"/api/commission/{path}"))

    def _until(
        self, job: dict[str, Any] | None, cond: Callable[[dict[str, Any]], bool], timeout_s: float
    ) -> dict[str, Any]:
        """The job's view once ``cond`` holds (or at the timeout)."""
        deadline = time.monotonic() + timeout_s
        while True:
            v = self._view(job)
            if cond(v) or time.monotonic() > deadline:
                return v
            time.sleep(0.1)  # a condition poll on loopback, not a timed wait

    def advance(self, job: dict[str, Any] | None = None) -> None:
        """Until the job has one more stage finished than now, or has ended."""
        n = len(self._view(job)["stages"])

        def more(v: dict[str, Any]) -> bool:
            return len(v["stages"]) > n or v["state"] != "running"

        assert more(self._until(job, more, 180.0)), "no stage finished within 180 s"

    def finish(self, job: dict[str, Any] | None = None) -> None:
        """Until the job has ended."""

        def ended(v: dict[str, Any]) -> bool:
            return v["state"] != "running"

        assert ended(self._until(job, ended, 600.0)), "the job did not end within 600 s"

    def start_external(self, body: dict[str, Any] | None = None) -> dict[str, Any]:
        st, reply = call("POST", self.server.base_url + "/api/commission", body or {})
        assert st == 202, reply
        return dict(reply)


# ------------------------------------------------------------------ the page
def open_dash(
    browser: Any, server: LiveServer, w: int = 1280, h: int = 800
) -> tuple[Any, Page, Job]:
    ctx = browser.new_context(viewport={"width": w, "height": h})
    dash = Page(ctx.new_page(), server.base_url)
    dash.page.route("**/api/commission", _fast)  # before the page's first request
    dash.open()
    dash.wait("() => document.querySelectorAll('#ctl-preset option').length > 0")
    return ctx, dash, Job(server)


def _fast(route: Any) -> None:
    """The page's ``POST /api/commission`` as sent, with :data:`FAST` added on its way."""
    req = route.request
    if req.method != "POST":
        route.continue_()
        return
    body = req.post_data_json
    route.continue_(post_data=json.dumps({**body, **FAST}) if isinstance(body, dict) else None)


def stop_loop(server: LiveServer) -> None:
    st, body = call("POST", server.base_url + "/api/stop")
    assert st == 200, body


def open_panel(dash: Page) -> None:
    dash.page.locator("#btn-commission").click()
    dash.wait("() => document.getElementById('dlg-commission')?.open === true")
    dash.wait("() => document.getElementById('cm-status').textContent !== ''")


def start(dash: Page) -> dict[str, Any]:
    """Start commissioning from the panel; the body the page posted (before :func:`_fast`)."""
    posted = dash.page.expect_request(
        lambda r: r.method == "POST" and urlparse(r.url).path == "/api/commission"
    )
    with posted as req:
        dash.page.locator("#cm-start").click()
    dash.wait(
        "() => /^started: commissioning /.test(document.getElementById('cm-msg').textContent)"
    )
    return dict(req.value.post_data_json)


def stage_state(dash: Page, name: str) -> str:
    return str(
        dash.js(
            "(n) => document.querySelector(`#cm-stages li[data-stage='${n}']`)"
            "?.dataset.state ?? ''",
            name,
        )
    )


def wait_stage(dash: Page, name: str, states: tuple[str, ...]) -> None:
    dash.wait(
        "([n, s]) => s.includes("
        "document.querySelector(`#cm-stages li[data-stage='${n}']`)?.dataset.state)",
        [name, list(states)],
    )


def job_view(dash: Page) -> dict[str, Any]:
    """The job view the panel shows (as the server sent it)."""
    return dict(dash.js("() => __pam.commission.view"))


def flat(obj: Any, prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in obj.items():
        p = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out += flat(v, p)
        else:
            out.append((p, v))
    return out


#: Key figures each stage shows first, and a word of their text (the unit, mostly).
KEY_UNITS: dict[str, list[tuple[str, str]]] = {
    "link": [("rate_hz", "Hz"), ("loss_fraction", "%"), ("jitter_ms", "ms")],
    "sensor": [("noise_sigma_deg", "deg"), ("quant_step_deg", "deg"), ("drift_deg_per_s", "deg/s")],
    "polarity": [("sign", "normal"), ("static_gain_deg_per_v", "deg/V"), ("bias_v", "V")],
    "dead_time": [
        ("dead_time_ms", "ms"),
        ("dead_ticks", "ticks"),
        ("static_gain_deg_per_v", "deg/V"),
    ],
    "identification": [
        ("K", "± "),
        ("K", "deg/V"),
        ("wn", "rad/s"),
        ("zeta", "± "),
        ("fit_percent", "%"),
    ],
    "design": [
        ("controller.type", "asmc_hw"),
        ("designed.rmse_deg", "preset"),
    ],
    "verification": [
        ("rmse_deg", "deg (preset"),
        ("saturated_fraction", "% (preset"),
        ("mean_abs_du_v", "V (preset"),
    ],
}


def check_stage_shown(dash: Page, stage: dict[str, Any], window: dict[str, Any] | None) -> None:
    """Every figure of the stage in the panel (its value as sent), its message, its chart."""
    name = stage["name"]
    shown = dash.js(
        "(n) => { const li = document.querySelector(`#cm-stages li[data-stage='${n}']`);"
        " const rows = {}; for (const r of li.querySelectorAll('tr[data-fig]'))"
        " rows[r.dataset.fig] = {value: JSON.parse(r.dataset.value), text: r.textContent};"
        " const keys = {}; for (const r of li.querySelectorAll('tr[data-key]'))"
        " keys[r.dataset.key] = r.textContent;"
        " return {rows, keys, msg: li.querySelector('.cm-stage-msg')?.textContent,"
        " canvas: !!li.querySelector('.cm-chart canvas'),"
        " band: li.querySelector('.cm-chart')?.dataset.band ?? null,"
        " nochart: !!li.querySelector('.cm-nochart')}; }",
        name,
    )
    assert shown["msg"] == stage["message"], name
    for path, value in flat(stage["figures"]):
        assert path in shown["rows"], f"{name}: figure {path} not shown"
        assert shown["rows"][path]["value"] == value, (name, path)
    # the key figures first, with their units (and the preset's beside, where there is one)
    for path, unit in KEY_UNITS[name]:
        assert path in shown["keys"], f"{name}: key figure {path} not shown"
        assert unit in shown["keys"][path], (name, path, shown["keys"][path])
    trace = stage.get("trace")
    if trace and len(trace["t"]) > 1:
        assert shown["canvas"], f"{name}: no chart"
        data = dash.js(
            "(n) => { const u = __pam.commission.charts.get(n);"
            " return [Array.from(u.data[0]), Array.from(u.data[1]), Array.from(u.data[2])]; }",
            name,
        )
        assert data[0] == pytest.approx(trace["t"]) and len(data[0]) <= TRACE_POINTS
        assert data[1] == pytest.approx(
            [math.nan if v is None else v for v in trace["theta"]], nan_ok=True
        )
        assert data[2] == pytest.approx(
            [math.nan if v is None else v for v in trace["u"]], nan_ok=True
        )
        if window is not None:
            c, hw = window["center_deg"], window["half_width_deg"]
            assert json.loads(shown["band"]) == pytest.approx([c - hw, c + hw]), name
    else:
        assert shown["nochart"], f"{name}: no trace, and the panel does not say so"


def shot_stage(dash: Page, name: str, file: str) -> None:
    dash.js(
        "(n) => document.querySelector(`#cm-stages li[data-stage='${n}']`)"
        ".scrollIntoView({block: 'center'})",
        name,
    )
    dash.shot(file)


# ------------------------------------------------------------------ tests
def test_commission_walks_every_stage_and_applies(browser: Any, server: LiveServer) -> None:
    stop_loop(server)
    st, preset = call("PUT", server.base_url + "/api/controller", {"preset": "hardware"})
    assert st == 200, preset
    ctx, dash, job = open_dash(browser, server)
    try:
        open_panel(dash)
        # the form's defaults
        vals = dash.js(
            "() => ({w: document.getElementById('cm-window_deg').value,"
            " du: document.getElementById('cm-du_limit_v').value,"
            " p: document.getElementById('cm-profile').value,"
            " save: document.getElementById('cm-save').checked,"
            " apply: document.getElementById('cm-apply').disabled})"
        )
        assert vals == {"w": "10", "du": "0.3", "p": "rig", "save": True, "apply": True}
        body = start(dash)
        assert body["window_deg"] == 10 and body["du_limit_v"] == 0.3
        assert body["profile"] == "rig" and body["save"] is True
        # the verification reference from the page's Reference form
        ref = get(server.base_url + "/api/reference")
        ref = ref.get("reference", ref)
        assert body["reference"] == {k: ref[k] for k in ("kind", "amplitude_deg", "freq_hz")}
        wait_stage(dash, "link", ("running", "pass"))
        assert dash.js("() => document.getElementById('cm-cancel').disabled") is False
        for i, name in enumerate(STAGES):
            if i + 1 < len(STAGES):
                assert stage_state(dash, STAGES[i + 1]) in ("pending", "running", "pass")
            job.advance()
            wait_stage(dash, name, ("pass",))
            view = job_view(dash)
            stage = next(s for s in view["stages"] if s["name"] == name)
            check_stage_shown(dash, stage, view["window"])
            # drawn again from the next view (the list is rebuilt, the charts kept): the same
            rendered = dash.js("() => __pam.commission.renders")
            dash.js("() => __pam.commission.open()")
            dash.wait("(n) => __pam.commission.renders > n", rendered)
            check_stage_shown(dash, stage, view["window"])
            if i + 1 < len(STAGES) and view["state"] == "running":
                # the next stage is running, the later ones pending; Apply stays off meanwhile
                assert stage_state(dash, STAGES[i + 1]) in ("running", "pass")
                # (read with the page's own view: the short job may have ended meanwhile)
                assert dash.js(
                    "() => __pam.commission.view.state !== 'running'"
                    " || document.getElementById('cm-apply').disabled"
                )
            if name == "design":
                # the law's fields with their kind's units (GET /api/controller/kinds)
                c = stage["figures"]["controller"]
                units = {f["name"]: f["unit"] for f in kinds_of(server)[c["type"]]["fields"]}
                texts = dash.js(
                    "() => Object.fromEntries(Array.from(document.querySelectorAll("
                    "\"li[data-stage='design'] tr[data-fig^='controller.']\"),"
                    " r => [r.dataset.fig.slice(11), r.cells[1].textContent]))"
                )
                for f, v in c.items():
                    if isinstance(v, float | int) and not isinstance(v, bool):
                        want = units[f]
                        assert texts[f].endswith(f" {want}") if want else " " not in texts[f], f
            shot_stage(dash, name, f"commission-{name}.png")
        dash.wait("() => __pam.commission.view.state === 'done'")
        # polled and told by the stream
        assert dash.js("() => __pam.commission.polls") > 0
        assert dash.js("() => __pam.commission.events") >= len(STAGES)
        res = job_view(dash)["result"]
        assert res["ok"] is True
        text = dash.page.locator("#cm-result").inner_text()
        assert text.startswith("Ready: profile “rig”") and "Verification RMSE" in text
        assert dash.js("() => document.getElementById('cm-fix').hidden") is True
        dash.wait("() => !document.getElementById('cm-apply').disabled")
        dash.js("() => document.getElementById('cm-result').scrollIntoView()")
        dash.shot("commission-result.png")
        # Apply profile: what was applied, and the page's controller display follows
        dash.page.locator("#cm-apply").click()
        dash.wait(
            "() => /^applied profile “rig”/.test(document.getElementById('cm-applied').textContent)"
        )
        applied = dash.page.locator("#cm-applied").inner_text()
        ctl = res["controller"]
        assert preset["delay_ticks"] != ctl["delay_ticks"]  # Apply changes what the loop runs
        assert (
            f"controller {ctl['type']}" in applied and "model K" in applied and "window" in applied
        )
        now = get(server.base_url + "/api/controller")
        assert now["type"] == ctl["type"] and now["delay_ticks"] == ctl["delay_ticks"]
        # the page's controller panel follows (its normal status and settings refresh)
        dash.wait(
            "(c) => document.getElementById('ctl-type').value === c.type"
            " && Number(document.getElementById('ctl-f-delay_ticks').value) === c.delay_ticks"
            " && Math.abs(Number(document.getElementById('ctl-f-noise_deg').value)"
            " - c.noise_deg) < 1e-6",
            ctl,
        )
        assert problems(dash) == []
    finally:
        ctx.close()


def test_commission_inverted_rig_shows_the_fix_and_no_apply(
    browser: Any, inverted_server: LiveServer
) -> None:
    stop_loop(inverted_server)
    ctx, dash, job = open_dash(browser, inverted_server)
    try:
        open_panel(dash)
        start(dash)
        job.finish()
        dash.wait("() => __pam.commission.view?.state === 'done'")
        wait_stage(dash, "polarity", ("FAIL",))
        assert stage_state(dash, "link") == "pass" and stage_state(dash, "sensor") == "pass"
        for name in STAGES[3:]:
            assert stage_state(dash, name) == "not reported", name
        fix = dash.page.locator("#cm-fix")
        assert fix.is_visible()
        assert SIGN_FIX in fix.inner_text()
        result = dash.page.locator("#cm-result").inner_text()
        assert result.startswith("Not ready: stopped at stage polarity")
        # the sign figure says inverted
        sign = dash.js(
            "() => document.querySelector("
            "\"li[data-stage='polarity'] tr[data-key='sign']\").textContent"
        )
        assert "inverted" in sign
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert dash.page.locator("#cm-apply").is_hidden()
        fix.scroll_into_view_if_needed()
        dash.shot("commission-polarity-fix.png")
        assert problems(dash) == []
    finally:
        ctx.close()


def test_commission_cancel_and_estop(browser: Any, server: LiveServer) -> None:
    stop_loop(server)
    ctx, dash, job = open_dash(browser, server)
    try:
        open_panel(dash)
        start(dash)
        job.advance()
        job.advance()
        wait_stage(dash, "sensor", ("pass",))
        dash.page.locator("#cm-cancel").click()
        dash.wait("() => __pam.commission.view.state === 'cancelled'")
        status = dash.page.locator("#cm-status").inner_text()
        assert "cancelled" in status
        assert dash.page.locator("#cm-result").inner_text().startswith("Cancelled")
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert dash.js("() => document.getElementById('cm-cancel').disabled") is True
        assert dash.js("() => document.getElementById('cm-start').disabled") is False
        # E-STOP, the page's own button, during a job: the job ends failed with the e-stop message
        start(dash)
        job.advance()
        wait_stage(dash, "link", ("pass",))
        first = job_view(dash)["id"]
        dash.page.locator("#btn-estop").click()
        dash.wait("() => __pam.commission.view.state === 'failed'")
        assert job_view(dash)["id"] == first
        status = dash.page.locator("#cm-status").inner_text()
        assert "failed" in status and "e-stop" in status.lower()
        assert get(server.base_url + "/api/status")["safe_state"] is True
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert "e-stop" in dash.page.locator("#cm-result").inner_text().lower()
        assert problems(dash) == []
    finally:
        ctx.close()
        call("POST", server.base_url + "/api/reset")


def test_commission_refusals(browser: Any, server: LiveServer) -> None:
    stop_loop(server)
    ctx, dash, _ = open_dash(browser, server)
    posts: list[Any] = []
    dash.page.on(
        "request",
        lambda r: (
            posts.append(r)
            if r.method == "POST" and urlparse(r.url).path == "/api/commission"
            else None
        ),
    )
    try:
        open_panel(dash)
        # the page's checks: the field and its bounds, nothing sent
        for fid, value, msg in (
            ("cm-window_deg", "50", "Window ± must be in [0.5, 45]"),
            ("cm-du_limit_v", "0", "|u − bias| limit must be in [0.01, 2]"),
            ("cm-ref-freq_hz", "9", "Verification frequency must be in [0.01, 5]"),
            ("cm-profile", "no spaces", "Profile must be 1-40 characters"),
        ):
            before = dash.js("(id) => document.getElementById(id).value", fid)
            dash.page.locator(f"#{fid}").fill(value)
            dash.page.locator("#cm-start").click()
            dash.wait("(id) => document.getElementById(id + '-err').textContent !== ''", fid)
            err = dash.js("(id) => document.getElementById(id + '-err').textContent", fid)
            assert err.startswith(msg), (fid, err)
            assert (
                dash.js("(id) => document.getElementById(id).getAttribute('aria-invalid')", fid)
                == "true"
            )
            assert dash.page.locator("#cm-msg").inner_text() == "not sent: fix the marked fields"
            dash.page.locator(f"#{fid}").fill(before)
        assert posts == []
        # the server's 422, verbatim: a built-in preset's name for the profile
        dash.page.locator("#cm-profile").fill("hardware")
        with dash.page.expect_response(lambda r: urlparse(r.url).path == "/api/commission") as got:
            dash.page.locator("#cm-start").click()
        resp = got.value
        assert resp.status == 422
        dash.wait("() => /^422: /.test(document.getElementById('cm-msg').textContent)")
        msg = dash.page.locator("#cm-msg").inner_text()
        detail = resp.json()["detail"]
        words = detail if isinstance(detail, str) else detail[0]["msg"]
        assert words in msg
        assert dash.page.locator("#cm-profile-err").inner_text() != ""
        dash.page.locator("#cm-profile").fill("rig")
        # 409 while a run is in progress, verbatim
        st, body = call("POST", server.base_url + "/api/start")
        assert st == 200, body
        with dash.page.expect_response(lambda r: urlparse(r.url).path == "/api/commission") as got:
            dash.page.locator("#cm-start").click()
        resp = got.value
        assert resp.status == 409
        want = f"409: {resp.json()['detail']}"
        dash.wait("(w) => document.getElementById('cm-msg').textContent === w", want)
        # the refusals are the only problems the page met
        assert [
            p for p in problems(dash) if not any(x in p for x in ("409", "422", "status of 4"))
        ] == []
    finally:
        ctx.close()
        stop_loop(server)


def test_commission_reopen_shows_the_current_job(browser: Any, server: LiveServer) -> None:
    stop_loop(server)
    ctx, dash, job = open_dash(browser, server)
    try:
        # none yet (404): nothing to act on (a real server has had the other tests' jobs)
        if call("GET", server.base_url + "/api/commission/current")[0] == 404:
            open_panel(dash)
            assert dash.page.locator("#cm-status").inner_text() == "no commissioning job yet"
            assert dash.js("() => document.getElementById('cm-apply').disabled") is True
            dash.page.locator("#cm-close").click()
        # a job run to its end by another client: reopening shows it, ready to apply
        a = job.start_external({"profile": "rig", **FAST})
        job.finish(a)
        open_panel(dash)
        dash.wait(
            "(id) => __pam.commission.view?.id === id && __pam.commission.view.state === 'done'",
            a["id"],
        )
        dash.wait("() => !document.getElementById('cm-apply').disabled")
        traced = [x["name"] for x in job_view(dash)["stages"] if (x.get("trace") or {}).get("t")]
        assert sorted(dash.js("() => Array.from(__pam.commission.charts.keys())")) == sorted(traced)
        assert len(traced) == 6
        dash.page.locator("#cm-close").click()
        # then another job starts: reopening shows that one, running, no result and no Apply
        b = job.start_external({"profile": "rig", **FAST})
        open_panel(dash)
        dash.wait("(id) => __pam.commission.view?.id === id", b["id"])
        assert job_view(dash)["state"] == "running"
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert dash.js("() => document.getElementById('cm-result').hidden") is True
        # only this job's charts (the stages it has finished on the server): the view and the
        # charts read together, once the page has drawn the view it holds (a stage may end
        # between two reads)
        dash.wait(
            "(id) => { const v = __pam.commission.view; if (v?.id !== id) return false;"
            " const traced = v.stages.filter(x => x.trace?.t?.length).map(x => x.name).sort();"
            " const charts = Array.from(__pam.commission.charts.keys()).sort();"
            " return JSON.stringify(traced) === JSON.stringify(charts); }",
            b["id"],
        )
        assert (
            dash.page.locator("#cm-status")
            .inner_text()
            .startswith(f"commissioning {b['id']}: running")
        )
        # it follows the new job to its end (cancelled by the other client)
        st, reply = call("POST", server.base_url + f"/api/commission/{b['id']}/cancel")
        assert st in (200, 202), reply
        job.finish(b)
        dash.wait("() => __pam.commission.view.state === 'cancelled'")
        assert problems(dash) == []
    finally:
        ctx.close()


def test_commission_panel_on_a_phone(browser: Any, server: LiveServer) -> None:
    stop_loop(server)
    w, h = 390, 844
    ctx, dash, job = open_dash(browser, server, w, h)
    try:
        dash.page.locator("#btn-commission").evaluate("e => e.click()")
        dash.wait("() => document.getElementById('dlg-commission')?.open === true")
        dash.page.locator("#cm-start").evaluate("e => e.click()")
        dash.wait("() => /^started/.test(document.getElementById('cm-msg').textContent)")
        for _ in range(4):
            job.advance()
        wait_stage(dash, "dead_time", ("pass",))
        box = dash.js(
            "() => { const d = document.getElementById('dlg-commission');"
            " const r = d.getBoundingClientRect();"
            " return {left: r.left, right: r.right, top: r.top, bottom: r.bottom,"
            " sw: d.scrollWidth,"
            " cw: d.clientWidth, sh: d.scrollHeight, ch: d.clientHeight,"
            " oy: getComputedStyle(d).overflowY}; }"
        )
        assert box["left"] >= 0 and box["right"] <= w, box
        assert box["bottom"] <= h, box
        assert box["sw"] <= box["cw"], "the panel scrolls sideways"
        assert box["oy"] == "auto" and box["sh"] > box["ch"], box
        # it scrolls vertically, and E-STOP stays in reach at every scroll position
        for where in ("0", "d.scrollHeight / 2", "d.scrollHeight"):
            dash.js(
                "() => { const d = document.getElementById('dlg-commission');"
                f" d.scrollTop = {where}; }}"
            )
            misses, _, _ = in_reach(dash, w, h)
            assert misses == [], (where, misses)
        assert dash.js("() => document.getElementById('dlg-commission').scrollTop") > 0
        # the charts fit the panel's width
        widths = dash.js(
            "() => Array.from(document.querySelectorAll('#dlg-commission .cm-chart .uplot'),"
            " u => u.getBoundingClientRect().right)"
        )
        assert widths and max(widths) <= w
        dash.js("() => { document.getElementById('dlg-commission').scrollTop = 0; }")
        dash.shot("commission-phone.png")
        assert problems(dash) == []
    finally:
        ctx.close()
