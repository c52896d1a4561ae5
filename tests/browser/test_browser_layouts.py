"""Browser tests of issue 23: layouts of your own, saved in the browser and shared on the server.

Debian's Chromium, driven by Playwright, against one real ``pam-control serve --plant twin
--autostart`` recording to a temporary database (shared by the module). The page helper, the
browser and the REST helpers are ``test_browser.py``'s; waits are conditions, never sleeps.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import Page, browser, get

__all__ = ["browser"]  # the fixture, imported for pytest

DEFAULT_IDS = ["chart-theta", "chart-e", "chart-s", "chart-p", "chart-u"]
DEFAULT_COLS = [["ref", "theta"], ["e"], ["s"], ["p_hat", "p_true"], ["u", "u1", "u2"]]

#: What the charts are: element id, the columns drawn, the y range shown (fixed ones only).
CHARTS_JS = """() => __pam.charts.charts.map(u => ({
  id: u.root.parentElement.id,
  cols: u._spec.series.map(s => s.col),
  y: __pam.charts.yFixed[u._spec.id] || null,
  shown: [u.scales.y.min, u.scales.y.max],
}))"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    db = tmp_path_factory.mktemp("layouts") / "runs.db"
    srv = LiveServer(args=["--plant", "twin", "--autostart"], env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()


def open_dash(browser: Any, srv: LiveServer) -> tuple[Any, Page]:
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    dash = Page(ctx.new_page(), srv.base_url)
    dash.open()
    dash.wait("() => __pam.layout && __pam.layout.current()")
    return ctx, dash


def open_panel(dash: Page) -> None:
    dash.page.click("#btn-layout")
    dash.wait("() => document.getElementById('dlg-layout').open")


def chart_box(dash: Page, i: int) -> Any:
    return dash.page.locator(f"#layout-charts fieldset[data-chart='{i}']")


def test_a_layout_made_in_one_context_is_loaded_by_name_in_another(
    browser: Any, server: LiveServer
) -> None:
    ctx_a, a = open_dash(browser, server)
    try:
        assert [c["id"] for c in a.js(CHARTS_JS)] == DEFAULT_IDS
        open_panel(a)
        page = a.page
        # the signal list is the server's: every trace column after k and t
        listed = (
            chart_box(a, 0)
            .locator("input[type=checkbox]")
            .evaluate_all("bs => bs.map(b => b.dataset.signal)")
        )
        assert listed == [
            s["name"] for s in get(server.base_url + "/api/layouts/signals")["signals"]
        ]
        # remove the s chart, add one of u_raw and load_kg with a fixed y range
        chart_box(a, 2).get_by_role("button", name="Remove").click()
        page.click("#btn-layout-add")
        new = chart_box(a, 4)
        new.locator("input[data-signal='theta']").uncheck()
        new.locator("input[data-signal='u_raw']").check()
        new.locator("input[data-signal='load_kg']").check()
        new.locator("select.layout-y").select_option("fixed")
        new.locator("input.layout-ymin").fill("-3")
        new.locator("input.layout-ymax").fill("12")
        chart_box(a, 0).locator("input[data-signal='p_true']").check()
        page.select_option("#layout-window", "30")
        page.fill("#layout-name", "shared one")
        page.click("#btn-layout-save-server")
        a.wait("() => document.getElementById('layout-msg').textContent.includes('on the server')")
        want_cols = [["ref", "theta", "p_true"], ["e"], ["p_hat", "p_true"], ["u", "u1", "u2"],
                     ["u_raw", "load_kg"]]  # fmt: skip
        got_a = a.js(CHARTS_JS)
        assert [c["cols"] for c in got_a] == want_cols
        assert [c["id"] for c in got_a] == [f"chart-L{i}" for i in range(5)]
        assert got_a[4]["y"] == [-3, 12] and got_a[4]["shown"] == [-3, 12]
        assert a.js("() => document.querySelectorAll('#charts .chart').length") == 5
        stored = get(server.base_url + "/api/layouts/shared%20one")
        assert [c["signals"] for c in stored["charts"]] == want_cols
        assert stored["charts"][4]["y"] == {"min": -3, "max": 12} and stored["window_s"] == 30
        assert a.problems == []
    finally:
        ctx_a.close()

    ctx_b, b = open_dash(browser, server)  # a new context: nothing of A's in its storage
    try:
        assert [c["id"] for c in b.js(CHARTS_JS)] == DEFAULT_IDS
        open_panel(b)
        b.wait("() => [...document.querySelectorAll('#layout-server-list option')]"
               ".some(o => o.value === 'shared one')")  # fmt: skip
        b.page.select_option("#layout-server-list", "shared one")
        b.page.click("#btn-layout-load")
        b.wait("() => document.getElementById('layout-msg').textContent.includes('loaded')")
        got_b = b.js(CHARTS_JS)
        assert [c["cols"] for c in got_b] == want_cols
        assert [c["y"] for c in got_b] == [c["y"] for c in got_a]
        b.wait("() => __pam.charts.charts[4].scales.y.min === -3")
        assert b.js("() => [__pam.state.windowS, document.getElementById('sel-window').value]") == [
            30,
            "30",
        ]
        # drawn: the chart holds the live samples of its columns
        b.wait("() => __pam.charts.charts[4].data[1].length > 100")
        assert b.problems == []
    finally:
        ctx_b.close()


def test_a_browser_layout_survives_a_reload_and_reset_gives_the_default(
    browser: Any, server: LiveServer
) -> None:
    ctx, dash = open_dash(browser, server)
    try:
        open_panel(dash)
        page = dash.page
        for i in (4, 3, 2):
            chart_box(dash, i).get_by_role("button", name="Remove").click()
        chart_box(dash, 1).locator("input[data-signal='u']").check()
        page.check("#layout-readouts")
        page.select_option("#layout-window", "run")
        page.fill("#layout-name", "mine")
        page.click("#btn-layout-save")
        dash.wait(
            "() => document.getElementById('layout-msg').textContent.includes('this browser')"
        )
        want = [["ref", "theta"], ["e", "u"]]
        assert [c["cols"] for c in dash.js(CHARTS_JS)] == want
        # readouts: the latest value of each series beside the legend
        dash.wait(
            "() => /^e -?\\d+\\.\\d{3}  u -?\\d+\\.\\d{3}$/"
            ".test(document.querySelectorAll('#charts .readout')[1].textContent)"
        )
        page.reload()
        dash.wait("() => window.__pam && __pam.state.connected && __pam.stats.draws > 2")
        dash.wait("() => __pam.charts.charts.length === 2")
        assert [c["cols"] for c in dash.js(CHARTS_JS)] == want
        assert dash.js("() => [__pam.state.windowRun, __pam.charts.readouts]") == [True, True]
        assert dash.js("() => document.getElementById('sel-window').value") == "run"
        # whole run: the x range starts at the run's start tick
        st = get(server.base_url + "/api/status")
        dash.wait(
            "(k0) => { const u = __pam.charts.charts[0]; const ts = __pam.state.ts;"
            " return Math.abs(u.scales.x.min - Math.max(0, k0) * ts) < 0.5 ||"
            " u.scales.x.max - u.scales.x.min === 10; }",
            st.get("t_origin_k", 0),
        )
        # in this browser's list; Reset brings the default five back, and a reload keeps them
        open_panel(dash)
        opts = page.locator("#layout-local-list option").evaluate_all("os => os.map(o => o.value)")
        assert "mine" in opts
        page.click("#btn-layout-reset")
        dash.wait("() => __pam.charts.charts.length === 5")
        got = dash.js(CHARTS_JS)
        assert [c["id"] for c in got] == DEFAULT_IDS and [c["cols"] for c in got] == DEFAULT_COLS
        assert dash.js("() => document.querySelectorAll('#charts .chart').length") == 5
        assert dash.js("() => [__pam.state.windowS, __pam.state.windowRun]") == [10, False]
        page.reload()
        dash.wait("() => window.__pam && __pam.state.connected && __pam.stats.draws > 2")
        assert [c["id"] for c in dash.js(CHARTS_JS)] == DEFAULT_IDS
        assert dash.problems == []
    finally:
        ctx.close()


def test_a_long_window_draws_the_records_min_and_max(browser: Any, server: LiveServer) -> None:
    """The older part of a 10 min window comes from the run's record as min/max buckets: a
    recorded run put just before the page's ring (the benchmarks' history source) shows its
    extremes on the charts, exactly the server's envelope."""
    ctx, dash = open_dash(browser, server)
    try:
        runs = get(server.base_url + "/api/runs")["runs"]
        rid = runs[0]["id"]
        dash.wait("() => __pam.ring.length > 2000")
        first_k = dash.js("() => __pam.ring.views(__pam.ring.length).k[0]")
        # the run recorded so far, drawn as if it had ended where the page's samples begin
        env = get(
            f"{server.base_url}/api/runs/{rid}/envelope?columns=theta&buckets=5"
            f"&k_from={runs[0]['k_first'] if runs[0].get('k_first') is not None else 0}"
        )
        k_first, k_to = env["k_from"], env["k_to"]
        assert k_to > k_first
        # every tick the page asks for ([.., kJoin - shift), kJoin <= first_k + B, B ~ 140 ticks
        # a bucket at 1280 px) is stored already: the run is still being recorded
        shift = first_k + 600 - k_to
        dash.js(
            "(src) => { __pam.layout.historySource(src); }",
            {"run_id": rid, "k_shift": shift, "k_first": k_first},
        )
        dash.js("() => __pam.layout.use({name: '', window_s: 600, readouts: false,"
                " charts: [{signals: ['theta'], y: 'auto'}]}, false)")  # fmt: skip
        dash.wait("() => __pam.layout.history.n > 0")
        q = dash.js("() => __pam.layout.history.query")
        assert f"/api/runs/{rid}/envelope?" in q and "theta" in q
        same = get(server.base_url + q)  # the server's buckets, asked again
        assert len(same["k"]) > 10
        assert dash.js("() => __pam.layout.long.B") <= 600
        pairs = [v for lo, hi in zip(same["theta"]["min"], same["theta"]["max"], strict=True)
                 for v in (lo, hi)]  # fmt: skip
        # on the chart: the record's buckets (min, max) before the live ones, the newest last
        dash.wait("() => __pam.charts.charts[0].data[0].length > 20")
        drawn = dash.js(
            "() => { const u = __pam.charts.charts[0], ts = __pam.state.ts, out = [];"
            " const kJoin = __pam.layout.long.kJoin;"
            " for (let i = 0; i < u.data[0].length; i++) if (u.data[0][i] < kJoin * ts - 1e-9)"
            " out.push(u.data[1][i] === u.data[1][i] ? u.data[1][i] : null); return out; }"
        )
        assert len(drawn) >= 20 and drawn == pairs[len(pairs) - len(drawn) :]
        # and they lie before the page's own samples (the record is seconds long)
        x_first = dash.js("() => __pam.ring.views(__pam.ring.length).x[0]")
        assert dash.js("() => __pam.charts.charts[0].data[0][0]") < x_first - 2.0
        # Pause freezes the buckets as drawn: the record's part stays on the chart
        dash.js("() => __pam.pause()")
        dash.wait("() => __pam.stats.draws > 0 && !__pam.state.live")
        dash.wait("(x) => __pam.charts.charts[0].data[0][0] < x - 2.0", x_first)
        frozen_n = dash.js("() => __pam.state.frozen.drawCols.x.length")
        assert frozen_n == dash.js("() => __pam.charts.charts[0].data[0].length") > 20
        dash.js("() => __pam.resume()")
        assert dash.problems == []
    finally:
        ctx.close()
