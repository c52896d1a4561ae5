"""Browser test of the dashboard's scope (issue 15) on a live twin server.

The scope (web/js/scope.js) triggers on a level crossing of a trace column or on a stream event
and freezes the samples from pre seconds before the trigger to post seconds after it, while the
stream goes on. Here the page is driven in Chromium against a real ``pam-control serve`` and
each figure it shows is recomputed from the same samples: the trigger tick against the load
step's ``k`` in the REST reply and against a numpy search for the first crossing in the server's
own samples (``/api/samples``), the recovery figures against
``pam_control.stepmetrics.load_recovery``, the step figures against ``step_metrics``, and the
delta cursors against the differences of the captured samples. Screenshot:
``artifacts/dashboard-scope-load-step.png``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from conftest import LiveServer
from test_browser import ARTIFACTS, Page, browser, call, dash, get, server

from pam_control.stepmetrics import load_recovery, step_metrics

__all__ = ["browser", "dash", "server"]  # the fixtures, imported for pytest

REL = 1e-9


def ts_of(server: LiveServer) -> float:
    return float(get(server.base_url + "/api/status")["model"]["Ts"])


def put_reference(server: LiveServer, **ref: float | str) -> int:
    body = {"kind": "constant", "amplitude_deg": 0.0, "freq_hz": 0.1, "offset_deg": 0.0}
    st, reply = call("PUT", server.base_url + "/api/reference", {**body, **ref})
    assert st == 200, reply
    return int(reply["k"]) if reply["k"] is not None else -1


def set_load(server: LiveServer, mass_kg: float) -> dict[str, Any]:
    st, reply = call("POST", server.base_url + "/api/load", {"mass_kg": mass_kg})
    assert st == 200, reply
    return dict(reply)


def capture(dash: Page) -> dict[str, Any]:
    """The page's capture (columns with NaN as null), trigger, cursors and figures."""
    return dict(
        dash.js(
            """() => { const s = __pam.scope;
            const c = (v) => (Number.isFinite(v) ? v : String(v));
            const obj = (o) => o && Object.fromEntries(Object.entries(o).map(([k, v]) =>
              [k, typeof v === "number" ? c(v) : v]));
            return {cap: s.dump(), cursors: obj(s.cursors), metrics: obj(s.metrics),
                    captures: s.captures, history: s.history, status: s.status,
                    text: document.getElementById("scope-status").textContent}; }"""
        )
    )


def same(got: float | str, want: float) -> bool:
    if isinstance(got, str):  # NaN, Infinity
        return str(want).lower().replace("inf", "infinity") == got.lower()
    return math.isclose(got, want, rel_tol=REL, abs_tol=1e-12)


def server_samples(server: LiveServer) -> dict[str, np.ndarray]:
    body = get(server.base_url + "/api/samples?last=12000")
    out = {c: np.asarray(body[c], dtype=float) for c in ("k", "ref", "theta", "e")}
    assert np.all(np.diff(out["k"]) == 1), "the server's samples have a gap"
    return out


def first_crossing(k: np.ndarray, x: np.ndarray, level: float, slope: str, from_k: float) -> int:
    """The tick of the first sample at or after from_k where x crosses level from the sample
    before (rising: below, then at or above; falling: the mirror), by a vectorised search."""
    prev, cur = x[:-1], x[1:]
    up = (prev < level) & (cur >= level)
    down = (prev > level) & (cur <= level)
    hit = {"rising": up, "falling": down, "either": up | down}[slope] & (k[1:] >= from_k)
    idx = np.flatnonzero(hit)
    assert idx.size, f"no {slope} crossing of {level} from k={from_k} in the server's samples"
    return int(k[idx[0] + 1])


def test_a_load_step_capture_with_recovery_figures_and_delta_cursors(
    dash: Page, server: LiveServer
) -> None:
    ts = ts_of(server)
    set_load(server, 0.0)
    k_ref = put_reference(server, offset_deg=10.0)
    # One settled second on the constant reference before the load step.
    dash.wait("(k) => __pam.ring.lastK > k", k_ref + round(1.0 / ts))
    page = dash.page
    page.click("#btn-scope")
    page.select_option("#scope-source", "event")
    page.select_option("#scope-event", "load")
    page.fill("#scope-pre", "0.5")
    page.fill("#scope-post", "3")
    page.click("#btn-scope-arm")
    dash.wait("() => __pam.scope.status === 'waiting'")
    assert "waiting for trigger" in page.inner_text("#scope-status")

    reply = set_load(server, 5.0)
    assert reply["changed"] is True
    k_load = int(reply["k"])
    dash.wait("() => __pam.scope.captures === 1")
    got = capture(dash)
    cap = got["cap"]
    cols = cap["cols"]
    # The trigger is the load event's tick: the REST reply's k, and the stream's event's.
    assert cap["trigger"]["k"] == k_load
    assert cap["trigger"]["event"]["k"] == k_load and cap["trigger"]["event"]["mass_kg"] == 5.0
    events = dash.js("() => __pam.state.events.filter(e => e.kind === 'load').map(e => e.k)")
    assert k_load in events
    # Pre and post: exactly the ticks k - 0.5 s .. k + 3 s.
    n_pre, n_post = round(0.5 / ts), round(3.0 / ts)
    assert cols["k"] == list(range(k_load - n_pre, k_load + n_post + 1))
    i_t = cap["triggerIndex"]
    assert i_t == n_pre and cols["k"][i_t] == k_load
    assert cols["load_kg"][i_t - 1] == 0.0 and cols["load_kg"][i_t] == 5.0
    assert got["status"] == "captured" and got["text"] == "captured 1"

    # The stream went on: the ring moves past the capture's end, and the capture stays frozen.
    dash.wait("(k) => __pam.ring.lastK > k", k_load + n_post + round(1.0 / ts))
    assert dash.js("() => __pam.scope.dump().cols.k")[-1] == k_load + n_post
    assert capture(dash)["cap"]["cols"]["e"] == cols["e"]
    # The captured samples are the server's.
    srv = server_samples(server)
    at = int(np.searchsorted(srv["k"], cols["k"][0]))
    assert srv["e"][at : at + len(cols["e"])].tolist() == cols["e"]
    x = np.asarray(cols["x"])
    assert np.allclose(x, np.asarray(cols["k"]) * ts, rtol=0, atol=1e-9)

    # The recovery figures: Python's load_recovery on the same samples, about the trigger.
    m = got["metrics"]
    assert m["kind"] == "load" and m["band_deg"] == 0.5
    want = load_recovery(x, cols["e"], t_step=x[i_t], band_deg=0.5)
    for name, w in dataclasses.asdict(want).items():
        assert same(m[name], w), (name, m[name], w)
    assert 0.0 < want.recovery_time_s < 3.0 and want.peak_dev_deg > 0.5  # a real excursion
    after = np.asarray(cols["e"][i_t:])
    e_ss = float(np.mean(after[-math.ceil(0.1 * after.size) :]))
    assert same(m["steady_state_error_deg"], e_ss)
    assert page.inner_text("#scope-recovery") == f"{want.recovery_time_s:.3f} s"
    assert page.inner_text("#scope-peak") == f"{want.peak_dev_deg:.3f}°"

    # Delta cursors set at two indices: Δt and Δy are the samples' differences on e.
    a, b = i_t + 20, i_t + 240
    dash.js("([a, b]) => __pam.scope.setCursors(a, b)", [a, b])
    c = capture(dash)["cursors"]
    assert (c["a"], c["b"], c["signal"]) == (a, b, "e")
    assert c["dt"] == x[b] - x[a] and c["dy"] == cols["e"][b] - cols["e"][a]
    assert c["ka"] == k_load + 20 and c["kb"] == k_load + 240

    # Dragging with the mouse moves the nearer cursor to the sample under the pointer.
    box = page.locator("#cv-scope").bounding_box()
    assert box and box["width"] > 300
    page.mouse.move(box["x"] + box["width"] - 30, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] - 15, box["y"] + box["height"] / 2, steps=3)
    page.mouse.up()
    c2 = capture(dash)["cursors"]
    assert c2["a"] == a and c2["b"] > b  # B was nearer; it went right
    assert c2["dt"] == x[c2["b"]] - x[a] and c2["dy"] == cols["e"][c2["b"]] - cols["e"][a]

    dash.js("([a, b]) => __pam.scope.setCursors(a, b)", [a, b])
    assert page.inner_text("#scope-dt") == f"{x[b] - x[a]:.4f} s"
    dash.wait("() => __pam.scope.draws > 0")
    dash.page.evaluate("() => new Promise((r) => requestAnimationFrame(() => r(null)))")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard-scope-load-step.png"))
    set_load(server, 0.0)
    assert dash.problems == []


def test_a_level_crossing_on_a_step_reference_and_its_step_figures(
    dash: Page, server: LiveServer
) -> None:
    ts = ts_of(server)
    k_ref = put_reference(server, offset_deg=0.0)
    dash.wait("(k) => __pam.ring.lastK > k && __pam.ring.views(1).ref[0] === 0", k_ref)
    dash.page.click("#btn-scope")
    r = dash.js(
        "() => __pam.scope.arm({mode: 'single', source: 'level', signal: 'ref', level: 10,"
        " slope: 'rising', pre_s: 0.2, post_s: 2.5})"
    )
    assert r == {"ok": True, "message": None}
    arm_k = dash.js("() => __pam.scope.armK")
    # The step comes 1.5 s (run time) from now: after the 0.5 s blend into the new reference.
    t_step = dash.js("() => __pam.ring.lastT") + 1.5
    put_reference(server, kind="step", amplitude_deg=20.0, offset_deg=0.0, step_time_s=t_step)
    dash.wait("() => __pam.scope.captures === 1")
    got = capture(dash)
    cap = got["cap"]
    cols = cap["cols"]
    srv = server_samples(server)
    k_t = first_crossing(srv["k"], srv["ref"], 10.0, "rising", arm_k)
    assert cap["trigger"]["k"] == k_t and cap["armK"] == arm_k
    i_t = cap["triggerIndex"]
    assert cols["k"] == list(range(k_t - round(0.2 / ts), k_t + round(2.5 / ts) + 1))
    assert cols["ref"][i_t - 1] < 10.0 <= cols["ref"][i_t]
    # The form follows a programmatic arm.
    assert dash.js("() => document.getElementById('scope-signal').value") == "ref"

    m = got["metrics"]
    assert m["kind"] == "step" and m["r_initial"] == 0.0 and m["r_final"] == 20.0
    x = np.asarray(cols["x"])
    i1 = m["i1"]
    assert set(cols["ref"][i_t:i1]) == {20.0}
    want = step_metrics(
        x[i_t:i1], cols["theta"][i_t:i1], r_final=20.0, r_initial=0.0, t_step=x[i_t]
    )
    for name, w in dataclasses.asdict(want).items():
        assert same(m[name], w), (name, m[name], w)
    assert dash.page.inner_text("#scope-overshoot") == f"{want.overshoot_pct:.1f} %"
    # The cursors start at the trigger and halfway to the end, on theta (the figures' signal).
    c = got["cursors"]
    b = i_t + (len(cols["k"]) - 1 - i_t) // 2
    assert (c["a"], c["b"], c["signal"]) == (i_t, b, "theta")
    assert c["dt"] == x[b] - x[i_t] and c["dy"] == cols["theta"][b] - cols["theta"][i_t]
    # Single mode stays with its one capture while the samples go on.
    dash.wait("(k) => __pam.ring.lastK > k", cap["kTo"] + round(1.0 / ts))
    assert capture(dash)["captures"] == 1 and capture(dash)["status"] == "captured"
    dash.page.locator("#scope").screenshot(path=str(ARTIFACTS / "dashboard-scope-step.png"))
    assert dash.problems == []


def test_normal_mode_re_arms_after_each_capture_at_the_next_tick(
    dash: Page, server: LiveServer
) -> None:
    ts = ts_of(server)
    put_reference(server, kind="pure_sine", amplitude_deg=20.0, freq_hz=1.0, offset_deg=0.0)
    dash.page.click("#btn-scope")
    dash.page.select_option("#scope-mode", "normal")
    dash.page.select_option("#scope-source", "level")
    dash.page.select_option("#scope-signal", "theta")
    dash.page.select_option("#scope-slope", "either")
    dash.page.fill("#scope-level", "5")
    dash.page.fill("#scope-pre", "0.1")
    dash.page.fill("#scope-post", "0.2")
    k_before = dash.js("() => __pam.ring.lastK")
    dash.page.click("#btn-scope-arm")
    k_after = dash.js("() => __pam.ring.lastK")
    dash.wait("() => __pam.scope.captures >= 3")
    dash.page.click("#btn-scope-stop")
    got = capture(dash)
    assert got["status"] == "stopped"
    hist = got["history"]
    assert len(hist) >= 3
    srv = server_samples(server)
    n_post = round(0.2 / ts)
    # Armed at the sample after the newest one the page held at the click.
    assert k_before + 1 <= hist[0]["armK"] <= k_after + 1
    for j, h in enumerate(hist):
        # Each capture re-arms at the tick after the previous one's end: no dead time.
        if j:
            assert h["armK"] == hist[j - 1]["kTo"] + 1
        assert h["k"] == first_crossing(srv["k"], srv["theta"], 5.0, "either", h["armK"])
        assert h["kTo"] == h["k"] + n_post == h["last"]
        assert h["first"] == h["k"] - round(0.1 / ts)
    assert got["cap"]["trigger"]["k"] == hist[-1]["k"]
    assert dash.problems == []


def test_trigger_rules_and_bad_settings(dash: Page) -> None:
    # The crossing rule on hand-made samples: the crossing belongs to the sample that reaches
    # the level; touching it from the same side is no crossing again; NaN crosses nothing.
    got = dash.js(
        """async () => { const m = await import("/js/scope/trigger.js");
        const f = (x, lvl, s) => m.findCrossing(x, 0, x.length, lvl, s);
        return [f([0, 1, 1, 2], 1, "rising"), f([2, 1, 1, 0], 1, "falling"),
                f([2, 1, 1, 0], 1, "rising"), f([0, NaN, 2, 3], 1, "either"),
                f([3, 2, 0, 2], 1, "either"), f([3, 2, 0, 2], 1, "rising"),
                m.indexOfK([3, 4, 6], 5), m.indexOfK([3, 4, 6], 7)]; }"""
    )
    assert got == [1, 1, -1, -1, 2, 3, 2, -1]
    dash.page.click("#btn-scope")
    dash.page.fill("#scope-pre", "30")
    dash.page.click("#btn-scope-arm")
    assert dash.page.inner_text("#scope-status") == "pre_s must be between 0 and 20 (got 30)"
    assert dash.js("() => __pam.scope.status") == "error"
    r = dash.js("() => __pam.scope.arm({pre_s: 1, source: 'level', signal: 'nope'})")
    assert r["ok"] is False and r["message"].startswith("signal must be one of ")
    assert "theta" in r["message"]
    assert dash.problems == []


def test_an_estop_triggers_at_its_tick_and_the_stream_goes_on(
    dash: Page, server: LiveServer
) -> None:
    ts = ts_of(server)
    dash.page.click("#btn-scope")
    r = dash.js("() => __pam.scope.arm({source: 'event', event: 'estop', pre_s: 0.3, post_s: 1})")
    assert r["ok"] is True
    st, reply = call("POST", server.base_url + "/api/estop")
    assert st == 200, reply
    try:
        dash.wait("() => __pam.scope.captures === 1")
        got = capture(dash)
        cap = got["cap"]
        alarms = dash.js(
            "() => __pam.state.events.filter(e => e.kind === 'alarm').map(e => [e.k, e.text])"
        )
        k_alarm = [k for k, text in alarms if "source=estop" in text]
        assert cap["trigger"]["k"] == reply["k"] == k_alarm[-1]
        assert cap["trigger"]["event"]["kind"] in ("alarm", "run")
        k = cap["cols"]["k"]
        assert k == list(range(reply["k"] - round(0.3 / ts), reply["k"] + round(1.0 / ts) + 1))
        assert got["metrics"] is None  # neither a load step nor a reference step
        # The loop, stopped, ticks on and the page keeps receiving its samples.
        dash.wait("(k) => __pam.ring.lastK > k", k[-1] + round(0.5 / ts))
    finally:
        st, body = call("POST", server.base_url + "/api/start", {})
        assert st == 200, body
    assert dash.problems == []


def test_the_pages_load_recovery_is_pam_controls_on_hand_made_errors(dash: Page) -> None:
    # Never out of the band (0), out at the end (inf), a decaying error (a crossing between
    # samples), samples before the step (ignored), a step between samples.
    t = [0.1 * i for i in range(40)]
    cases = [
        (t, [0.01 * (-1) ** i for i in range(40)], 0.0, 0.1),
        (t, [0.0] * 20 + [1.0] * 20, 0.0, 0.5),
        (t, [0.0] * 10 + [3.0 * math.exp(-(ti - 1.0)) for ti in t[10:]], 1.0, 0.2),
        (t, [5.0] * 5 + [-2.0 * math.exp(-2.0 * (ti - 0.5)) for ti in t[5:]], 0.45, 0.3),
    ]
    got = dash.js(
        """async (cases) => { const m = await import("/js/analysis/step.js");
        return cases.map(([t, e, ts, band]) => {
          const r = m.loadRecovery(t, e, 0, t.length, ts, band);
          const rec = r.recovery_time_s;
          return [Number.isFinite(rec) ? rec : String(rec), r.peak_dev_deg]; }); }""",
        cases,
    )
    for (tc, e, t_step, band), (rec, peak) in zip(cases, got, strict=True):
        want = load_recovery(tc, e, t_step=t_step, band_deg=band)
        assert same(rec, want.recovery_time_s), (rec, want)
        assert same(peak, want.peak_dev_deg), (peak, want)
    assert [g[0] for g in got[:2]] == [0.0, "Infinity"]
