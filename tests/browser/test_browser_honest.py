"""Honest charts (issue 23): no reference or error drawn as if tracked while the loop is not
driving, the autoscale over what is drawn, and a fixed / auto y range per chart kept between
visits. Chromium against a live twin.

While the loop is stopped (or in the safe state) the reference goes on moving and e = r - θ
climbs to tens of degrees with nothing tracking it. Before this change the θ and e charts drew
that r and e like any other, and after a Start the e chart's autoscale stayed on the hold's
20-35° for a whole window, so 0.1° of tracking read as a flat line: this test failed then (the
e chart's data held the hold's values and its y range spanned them). Now the charts hold null
(a gap) for r and e on every tick outside a closed-loop run -- known from the stream's ``run``
events and ``/api/status`` (``running``, ``t_origin_k``) -- hatch those stretches, and the
autoscale sees only what is drawn. The data themselves stay whole (ring, CSV).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import LiveServer, wait_until
from test_browser import ARTIFACTS, Page, browser, call, get, serve

__all__ = ["browser"]  # the fixture, imported for pytest

CHART_JS = """(i) => { const u = __pam.charts.charts[i];
  const nan = (v) => (v === v ? v : null), v = __pam.ring.views();
  return {x: Array.from(u.data[0]), data: u.data.slice(1).map(d => Array.from(d, nan)),
          y: [u.scales.y.min, u.scales.y.max],
          idle: (__pam.charts.idleShown || {})[u._spec.id] || null,
          ring: {k: Array.from(v.k), e: Array.from(v.e)}}; }"""


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    srv = serve()
    yield srv
    srv.stop()


def stop_for(server: LiveServer, seconds: float) -> int:
    """Stop the loop and wait until it has held for `seconds`; the tick it stopped at."""
    base = server.base_url
    st, body = call("POST", base + "/api/stop")
    assert st == 200, body
    ts = float(get(base + "/api/status")["model"]["Ts"])
    k_stop = int(body["k"])
    assert wait_until(lambda: get(base + "/api/status")["k"] > k_stop + round(seconds / ts), 60)
    return k_stop


def test_no_reference_or_error_while_not_driving(
    browser: Any, server: LiveServer, tmp_path: Path
) -> None:
    base = server.base_url
    ts = float(get(base + "/api/status")["model"]["Ts"])
    k_stop = stop_for(server, 4.0)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        dash = Page(ctx.new_page(), base)
        dash.open()
        dash.wait("(n) => __pam.ring.length > n", round(4.0 / ts))
        # Stopped: θ is drawn, r and e are not (null from the stop on), the hold hatched. (The
        # window may still begin in the run the server started with.)
        th = dash.js(CHART_JS, 0)
        held_k = [i for i, x in enumerate(th["x"]) if round(x / ts) >= k_stop]
        assert len(held_k) > round(3.0 / ts)
        assert all(th["data"][0][i] is None for i in held_k), "r drawn while stopped"
        assert all(th["data"][1][i] is not None for i in held_k), "θ is measured: drawn"
        er = dash.js(CHART_JS, 1)
        assert all(er["data"][0][i] is None for i in held_k), "e drawn while stopped"
        idle = th["idle"]
        assert idle and abs(idle[-1][0] - max(k_stop * ts, th["x"][0])) < 1e-6, (idle, k_stop)
        assert idle[-1][1] - idle[-1][0] > 3.0, idle
        # ... though the hold's e is large (the reference goes on moving)
        held = get(base + "/api/samples?last=800")
        assert max(abs(v) for v in held["e"]) > 5.0
        dash.page.screenshot(path=str(tmp_path / "honest-stopped.png"))

        st, body = call("POST", base + "/api/start")
        assert st == 200, body
        k_start = int(body["k"])
        dash.wait("(k) => __pam.ring.lastK > k + 400 && !__pam.state.viewDirty", k_start)
        dash.js("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        er = dash.js(CHART_JS, 1)
        ks = [round(x / ts) for x in er["x"]]
        assert ks[0] < k_start - 400  # the window still holds the hold
        ring = dict(zip(er["ring"]["k"], er["ring"]["e"], strict=True))
        for kk, v in zip(ks, er["data"][0], strict=True):
            if k_stop <= kk < k_start:  # the hold
                assert v is None, (kk, v)
            else:
                assert v == ring[kk], (kk, v)
        # the autoscale covers the run's e only (the twin tracks to a fraction of a degree)
        drawn = [v for v in er["data"][0] if v is not None]
        lo, hi = er["y"]
        assert lo <= min(drawn) and hi >= max(drawn)
        assert hi - lo < 3.0, (lo, hi)
        # the hatch ends at the run's start
        idle = dash.js(CHART_JS, 0)["idle"]
        assert idle and abs(idle[-1][1] - k_start * ts) < 1e-9, (idle, k_start * ts)
        # the ring and the CSV keep the hold's samples as they were
        assert any(abs(er["ring"]["e"][i]) > 5.0 for i in range(len(er["ring"]["k"])))
        path = tmp_path / "honest-after-start.png"
        dash.page.screenshot(path=str(path))
        ARTIFACTS.mkdir(exist_ok=True)
        dash.page.screenshot(path=str(ARTIFACTS / "dashboard-honest-after-start.png"))
        assert dash.problems == []
    finally:
        ctx.close()


def test_y_range_fixed_or_auto_per_chart_is_kept(browser: Any, server: LiveServer) -> None:
    base = server.base_url
    st, body = call("POST", base + "/api/start")
    assert st == 200, body
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        dash = Page(ctx.new_page(), base)
        dash.open()
        page = dash.page
        btn = page.locator("#yr-chart-e")
        assert btn.inner_text() == "y auto" and btn.get_attribute("aria-pressed") == "false"
        # the u chart starts fixed at its limits
        assert page.locator("#yr-chart-u").inner_text() == "y fixed"
        before = dash.js(
            "() => [__pam.charts.charts[1].scales.y.min, __pam.charts.charts[1].scales.y.max]"
        )
        btn.click()
        assert btn.inner_text() == "y fixed" and btn.get_attribute("aria-pressed") == "true"
        fixed = dash.js("() => __pam.charts.yFixed['chart-e']")
        assert fixed[0] < fixed[1]
        # a load step moves e; the fixed range does not move
        st, body = call("POST", base + "/api/load", {"mass_kg": 5.0})
        assert st == 200, body
        k = int(body["k"])
        dash.wait("(k) => __pam.ring.lastK > k + 100 && !__pam.state.viewDirty", k)
        now = dash.js(
            "() => [__pam.charts.charts[1].scales.y.min, __pam.charts.charts[1].scales.y.max]"
        )
        assert now == fixed, (now, fixed, before)
        # kept for the next visit (localStorage), in a new page of the same browser profile
        page2 = Page(ctx.new_page(), base)
        page2.open()
        assert page2.page.locator("#yr-chart-e").inner_text() == "y fixed"
        assert page2.js("() => __pam.charts.yFixed['chart-e']") == fixed
        page2.wait(
            "(f) => { const s = __pam.charts.charts[1].scales.y;"
            " return s.min === f[0] && s.max === f[1]; }",
            fixed,
        )
        # back to auto: it follows the data again, and that is kept too
        page2.page.locator("#yr-chart-e").click()
        assert page2.page.locator("#yr-chart-e").inner_text() == "y auto"
        page2.wait(
            "(f) => { const s = __pam.charts.charts[1].scales.y;"
            " return s.min !== f[0] || s.max !== f[1]; }",
            fixed,
        )
        stored = page2.js("() => JSON.parse(localStorage.getItem('pam.chartYRange.v1'))")
        assert stored["chart-e"]["mode"] == "auto"
        # the u chart: switched to auto and back to its limits
        page2.page.locator("#yr-chart-u").click()
        assert page2.page.locator("#yr-chart-u").inner_text() == "y auto"
        page2.page.locator("#yr-chart-u").click()
        page2.wait("() => __pam.charts.charts[4].scales.y.max === 5.25")
        call("POST", base + "/api/load", {"mass_kg": 0.0})
        assert dash.problems == [] and page2.problems == []
    finally:
        ctx.close()
