"""The dashboard's own modules (web/js), run in Chromium and checked against Python.

No server: Playwright answers the page's requests from the ``web/`` directory on disk, and each
test imports one ES module and compares what it computes with an independent computation here
(the ring buffer against a plain list, the metrics against numpy, the CSV against the trace
columns, the bounds against the server's own request models).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import CHROMIUM, CHROMIUM_ARGS

from pam_control.loop import TRACE_COLUMNS

WEB = Path(__file__).resolve().parents[2] / "web"
ORIGIN = "http://dashboard.test"

if not CHROMIUM.exists() and not os.environ.get("CI"):
    pytest.skip(
        f"browser tests need Debian's Chromium at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (dev group) missing")

_TYPES = {".js": "text/javascript", ".html": "text/html", ".css": "text/css"}


@pytest.fixture(scope="module")
def page() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.fail(f"CI is set but Debian's Chromium is missing at {CHROMIUM}")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        pg = browser.new_page()

        def serve(route: Any) -> None:
            path = route.request.url[len(ORIGIN) :].split("?")[0].lstrip("/") or "blank.html"
            if path == "blank.html":
                route.fulfill(body="<!doctype html><title>units</title>", content_type="text/html")
                return
            f = (WEB / path).resolve()
            if WEB not in f.parents or not f.is_file():
                route.fulfill(status=404, body="not found")
                return
            route.fulfill(path=str(f), content_type=_TYPES.get(f.suffix, "text/plain"))

        pg.route(ORIGIN + "/**", serve)
        pg.goto(ORIGIN + "/blank.html")
        yield pg
        browser.close()


def run(page: Any, module: str, body: str, arg: Any = None) -> Any:
    """Import web/js/<module> as ``m`` and evaluate ``body`` (an async function body)."""
    js = f"async (arg) => {{ const m = await import('{ORIGIN}/js/{module}'); {body} }}"
    return page.evaluate(js, arg)


def test_ring_buffer_keeps_the_newest_samples_in_order_across_wraps(page: Any) -> None:
    # Capacity 7, pushed in uneven frames, 40 samples in all: the ring wraps several times.
    frames = [3, 1, 5, 7, 2, 6, 4, 9, 3]
    got = run(
        page,
        "ring.js",
        """
        const r = new m.SampleRing(7, ["k", "v"]);
        const out = [];
        let k = 0;
        for (const n of arg) {
          const f = {k: [], v: []};
          for (let i = 0; i < n; i++) { f.k.push(k); f.v.push(k % 3 === 0 ? null : k * 0.5); k++; }
          r.pushColumns(f, 0, n);
          const v = r.views();
          out.push({k: Array.from(v.k), v: Array.from(v.v).map(x => Number.isNaN(x) ? "nan" : x),
                    last3: Array.from(r.views(3).k), lastK: r.lastK, len: r.length});
        }
        return out;
        """,
        frames,
    )
    model: list[int] = []
    k = 0
    for n, g in zip(frames, got, strict=True):
        model.extend(range(k, k + n))
        k += n
        newest = model[-7:]
        assert g["k"] == newest
        assert g["v"] == ["nan" if x % 3 == 0 else x * 0.5 for x in newest]
        assert g["last3"] == newest[-3:]
        assert g["lastK"] == newest[-1] and g["len"] == len(newest)


def test_ring_snapshot_is_a_copy_and_lower_bound_is_a_bisection(page: Any) -> None:
    got = run(
        page,
        "ring.js",
        """
        const r = new m.SampleRing(4, ["k"]);
        r.pushColumns({k: [1, 2, 3]}, 0, 3);
        const snap = r.snapshot();
        r.pushColumns({k: [4, 5, 6]}, 0, 3);
        const a = [0.0, 0.5, 0.5, 1.0, 2.0];
        return {snap: Array.from(snap.k), now: Array.from(r.views().k),
                lb: [-1, 0, 0.5, 0.7, 2.0, 3.0].map(x => m.lowerBound(a, x))};
        """,
    )
    assert got["snap"] == [1, 2, 3]
    assert got["now"] == [3, 4, 5, 6]
    a = [0.0, 0.5, 0.5, 1.0, 2.0]
    assert got["lb"] == [int(np.searchsorted(a, x, side="left")) for x in (-1, 0, 0.5, 0.7, 2, 3)]


def test_ring_columns_are_set_from_a_list_and_a_new_list_empties_it(page: Any) -> None:
    got = run(
        page,
        "ring.js",
        """
        const r = new m.SampleRing(4);
        const before = [...r.columns];  // only its own axis before the hello
        const changed = r.setColumns(arg);
        const held = [...r.columns];
        r.pushColumns({k: [1, 2], t: [0.005, 0.01], theta: [3, 4]}, 0, 2);
        const same = r.setColumns([...arg]);
        const kept = r.length;
        const other = r.setColumns(["k", "t", "theta"]);
        return {before, changed, held, same, kept, other, len: r.length,
                noAxis: new m.SampleRing(2, ["v"]).columns};
        """,
        list(TRACE_COLUMNS),
    )
    assert got["before"] == ["k", "t"]
    assert got["changed"] is True and got["held"] == list(TRACE_COLUMNS)
    assert got["same"] is False and got["kept"] == 2  # the same list keeps the samples
    assert got["other"] is True and got["len"] == 0
    assert got["noAxis"] == ["k", "t", "v"]


def test_error_metrics_match_numpy(page: Any) -> None:
    rng = np.random.default_rng(5)
    e = rng.normal(0.0, 2.0, 1000)
    e[[3, 500]] = np.nan
    vals = [None if math.isnan(x) else float(x) for x in e]
    got = run(
        page,
        "metrics.js",
        """
        const e = Float64Array.from(arg, x => x === null ? NaN : x);
        const w = m.errorStats(e, 100, 900);
        const s = new m.SinceStats();
        s.restart(42);
        s.add(arg, 0, 400); s.add(arg, 400, 1000);
        return {w: [w.rmse, w.maxAbs, w.n], s: [s.rmse, s.max, s.n],
                empty: Number.isNaN(m.errorStats([], 0, 0).rmse)};
        """,
        vals,
    )
    win = e[100:900][~np.isnan(e[100:900])]
    assert got["w"][0] == pytest.approx(np.sqrt(np.mean(win**2)), rel=1e-12)
    assert got["w"][1] == pytest.approx(np.max(np.abs(win)), rel=1e-12)
    assert got["w"][2] == win.size
    fin = e[~np.isnan(e)]
    assert got["s"] == pytest.approx([np.sqrt(np.mean(fin**2)), np.max(np.abs(fin)), fin.size])
    assert got["empty"] is True


def test_csv_has_the_trace_columns_and_empty_cells_for_unknowns(page: Any) -> None:
    text = run(
        page,
        "csv.js",
        """
        const cols = {k: [10, 11, 12], t: [0.05, 0.055, 0.06], ref: [1, 2, 3],
          theta: [0.5, 1.5, 2.5], e: [0.5, 0.5, 0.5], s: [NaN, 0.55, 0.55], p_hat: [0, 0, 0],
          u_raw: [3, -40, 0.1],
          u: [2, -2, 0.1], u1: [4, 0, 2.1], u2: [0, 4, 1.9], load_kg: [0, 0, 5],
          p_true: [NaN, NaN, NaN]};
        return m.traceCsv(cols, 1, 3, arg);
        """,
        list(TRACE_COLUMNS),
    )
    lines = text.splitlines()
    assert lines[0] == "k,t,ref,theta,e,s,p_hat,u_raw,u,u1,u2,load_kg,p_true"
    assert lines[1:] == [
        "11,0.055,2,1.5,0.5,0.55,0,-40,-2,0,4,0,",
        "12,0.06,3,2.5,0.5,0.55,0,0.1,0.1,2.1,1.9,5,",
    ]


def test_bounds_come_from_the_servers_request_models(page: Any) -> None:
    from server.api.app import create_app
    from server.settings import Settings

    # The schema the page reads for the reference and the load: the real app's /openapi.json
    # (no lifespan needed for it). The controller's bounds come from /api/controller/kinds.
    app = create_app(Settings(plant="arx", timing="manual", record=False, gc_freeze=False))
    spec = app.openapi()
    got = run(
        page,
        "bounds.js",
        """
        const r = m.boundsFromOpenApi(arg, "/api/reference", "put", ["freq_hz", "amplitude_deg"]);
        const l = m.boundsFromOpenApi(arg, "/api/load", "post", ["mass_kg"]);
        const chk = (label, text, b) => m.checkNumber(label, text, b).error;
        return {r, l, none: m.boundsFromOpenApi(arg, "/api/nope", "get", ["x"]),
          defaults: Object.keys(m.DEFAULT_BOUNDS),
          msgs: [chk("Load mass", "", l.mass_kg), chk("Load mass", "20.5", l.mass_kg),
                 chk("Load mass", "2", l.mass_kg), chk("Amplitude", "abc", r.amplitude_deg),
                 chk("Frequency", "0.001", r.freq_hz), chk("x", "Infinity", {})]};
        """,
        spec,
    )
    assert got["r"]["freq_hz"] == {"min": 0.01, "max": 5}
    assert got["l"]["mass_kg"] == {"min": 0, "max": 20}
    assert got["none"] is None
    assert got["defaults"] == ["reference", "load"]  # no controller field is built in
    assert got["msgs"] == [
        "Load mass is required (in [0, 20])",
        "Load mass must be in [0, 20]",
        "",
        "Amplitude must be a finite number",
        "Frequency must be in [0.01, 5]",
        "x must be a finite number",
    ]


def _probes(p: Any) -> list[Any]:
    """Values around a field's bounds (and a few that are never numbers)."""
    if p.type == "choice":
        return [*p.choices, "nope", ""]
    out: list[Any] = ["", "abc", "Infinity", "NaN", "1e999"]
    for b in (p.lo, p.hi):
        if b is not None:
            out += [b, b - 1, b + 1, b - 1e-6, b + 1e-6, b + 0.5]
    out += [p.default, 0, -1, 2.5, 1e9]
    return [x for x in out if x is not None]


def test_controller_checks_agree_with_the_param_records(page: Any) -> None:
    from pam_control.controllers.base import GainError
    from pam_control.controllers.registry import KINDS, describe_kinds

    # The page checks a generated field against the server's description of it; for every field
    # of every kind and values around its bounds it refuses exactly what Param.check refuses,
    # with the message "NAME must be BOUND" in the server's own bound text.
    cases = []
    params = []
    for kind in describe_kinds():
        for f in kind["fields"]:
            param = next(p for p in KINDS[kind["type"]].params if p.name == f["name"])
            for v in _probes(param):
                text = v if isinstance(v, str) else repr(v)
                cases.append({"f": f, "text": text})
                params.append(param)
    got = run(
        page,
        "bounds.js",
        "return arg.map(c => ({...m.checkField(c.f, c.text), hint: m.shortBound(c.f)}));",
        cases,
    )
    for case, param, g in zip(cases, params, got, strict=True):
        text = case["text"]
        value: Any
        if text == "":
            value = None
        elif param.type == "choice":
            value = text
        else:
            try:
                value = int(text)
            except ValueError:
                # JS reads "Infinity" and "1e999" as infinite, "NaN" and "abc" as not a number.
                value = float(text) if text not in ("abc",) else text
        try:
            param.check(value)
            ok = True
        except GainError:
            ok = False
        if text == "" and not param.nullable:
            assert g["error"] == f"{param.name} is required ({param.bound()})", case
        elif ok:
            assert g["error"] == "", (case, g)
        else:
            assert g["error"] == f"{param.name} must be {param.bound()}", (case, g)
    hints = {c["f"]["name"]: g["hint"] for c, g in zip(cases, got, strict=True)}
    assert hints["alpha"] == "(0, 1)"
    assert hints["delay_ticks"] == "integer [0, 40]"
    assert hints["slew_v_per_s"] == "(0, 10000] or empty"
    assert hints["eta"] == "[0, 1000]"
    assert hints["mode"] == ""


def test_controller_panel_helpers(page: Any) -> None:
    from pam_control.controllers.registry import PRESETS, describe_kinds

    kinds = {k["type"]: k for k in describe_kinds()}
    bodies = {p.name: p.body() for p in PRESETS.values()}
    got = run(
        page,
        "ctlpanel.js",
        """
        const {kinds, bodies} = arg;
        const paper = Object.fromEntries(Object.entries(bodies).map(
          ([n, b]) => [n, m.isPaper(kinds[b.type], b)]));
        const hw = bodies.hardware;
        const edited = {...hw, lam: 15, slew_v_per_s: null};
        return {
          paper,
          changed: m.changedFields(kinds.asmc_hw, edited, hw),
          none: m.changedFields(kinds.asmc_hw, {...hw}, hw),
          config: m.configOf({...hw, k: 12, preset: "hardware"}, kinds.asmc_hw),
          nulls: kinds.asmc.fields.filter(f => f.nullable).map(m.nullMeaning),
          same: [m.sameValue(null, ""), m.sameValue(1, 1.0), m.sameValue(0, null),
                 m.sameValue("a", "a")],
          ids: [m.fieldId("type"), m.errId("type")],
        };
        """,
        {"kinds": kinds, "bodies": bodies},
    )
    # Paper mode is a choice field set to "paper": the paper's presets, not the others.
    assert got["paper"] == {n: b.get("mode") == "paper" for n, b in bodies.items()}
    assert got["changed"] == {"lam": 15, "slew_v_per_s": None}
    assert got["none"] == {}
    assert got["config"] == bodies["hardware"]
    assert got["nulls"] == ["sign(s)", "from the model"]
    assert got["same"] == [True, True, False, True]
    assert got["ids"] == ["ctl-f-type", "err-ctl-type"]


def test_header_helpers_and_signal_units(page: Any) -> None:
    from pam_control.controllers.registry import describe_kinds

    got = run(
        page,
        "header.js",
        """
        const ch = {window_s: 2, saturated_fraction: 0.1234, mean_abs_du_v: 0.01234,
                    du_flips_per_s: 12.34, level: "amber"};
        return {t: m.healthTexts(ch), none: m.healthTexts(null),
                cls: ["ok", "amber", "red", "purple", undefined].map(l => m.levelClass({level: l})),
                active: [m.activeText({mode: "ramp", cause: "estop"}), m.activeText(null)]};
        """,
    )
    assert got["t"] == {"sat": "12.3", "du": "0.012", "flips": "12.3"}
    assert got["none"] == {"sat": "–", "du": "–", "flips": "–"}
    assert got["cls"] == [
        "health-ok",
        "health-amber",
        "health-red",
        "health-unknown",
        "health-unknown",
    ]
    assert got["active"] == ["ramp · estop", ""]
    signals = {k["type"]: k["signals"] for k in describe_kinds()}
    units = run(
        page,
        "charts.js",
        "return Object.fromEntries(Object.entries(arg).map(([k, s]) => "
        "[k, [m.signalUnit(s.s), m.signalUnit(s.p_hat)]]));",
        signals,
    )
    assert units == {
        "asmc": ["deg", "deg"],
        "smc": ["deg", "deg"],
        "asmc_hw": ["deg/s", "deg"],
        "pid2dof": ["", "deg"],
    }


def test_error_bodies_become_field_messages(page: Any) -> None:
    got = run(
        page,
        "api.js",
        """
        return [
          m.parseError({message: "k_sw: Input should be greater than 0 (allowed: > 0)",
                        detail: [{loc: ["body", "k_sw"], field: "k_sw",
                                  msg: "Input should be greater than 0", type: "greater_than",
                                  allowed: "a finite number > 0 and <= 90"}]}, 422),
          m.parseError({detail: [{loc: ["body", "alpha"], msg: "bad"}]}, 422),
          m.parseError({detail: "nope"}, 409),
          m.parseError("text body", 500),
          m.parseError(null, 503),
        ];
        """,
    )
    assert got[0] == {
        "fields": {
            "k_sw": "Input should be greater than 0 (allowed: a finite number > 0 and <= 90)"
        },
        "message": "k_sw: Input should be greater than 0 (allowed: > 0)",
    }
    assert got[1] == {"fields": {"alpha": "bad"}, "message": "alpha: bad"}
    assert got[2] == {"fields": {}, "message": "nope"}
    assert got[3] == {"fields": {}, "message": "text body"}
    assert got[4] == {"fields": {}, "message": "HTTP 503"}


def test_no_controller_field_is_written_into_the_page() -> None:
    import re

    from pam_control.controllers.registry import all_params

    # The controller form, its labels and checks come from /api/controller/kinds; web/ names no
    # controller field by hand. The exceptions are the two chart overlays that read a setting
    # (main.js's OVERLAY_FIELDS: the s band and the u limits) and the u chart's "u_max" caption.
    # ("mode" is left out: it is also the safe state's mode, and a word in the page's text.)
    names = set(all_params()) - {"mode"}
    hits = []
    for f in [*sorted((WEB / "js").glob("*.js")), WEB / "index.html", WEB / "dashboard.css"]:
        for i, line in enumerate(f.read_text().splitlines(), 1):
            for n in names:
                if not re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", line):
                    continue
                if f.name == "main.js" and line.startswith("const OVERLAY_FIELDS = "):
                    continue
                if f.name == "charts.js" and n == "u_max" and "u_max" in line and "`" in line:
                    continue
                hits.append(f"{f.name}:{i}: {n}: {line.strip()}")
    assert hits == []


def test_min_max_decimation_keeps_each_buckets_extremes_in_order(page: Any) -> None:
    # An hour-like trace, uneven x, NaN gaps and a one-sample spike: each bucket's two values are
    # its min and max (in the order they occur), checked bucket by bucket with numpy.
    rng = np.random.default_rng(23)
    n = 5000
    x = np.cumsum(rng.uniform(0.001, 0.01, size=n))
    y = np.sin(x) + 0.1 * rng.normal(size=n)
    y[rng.integers(0, n, size=300)] = np.nan
    y[1234] = 50.0
    y[2000:2600] = np.nan  # whole buckets without a value
    x0, x1, nb = float(x[10]), float(x[-10]), 97
    got = run(
        page,
        "layout.js",
        """
        const [xs, ys, x0, x1, nb] = arg;
        const out = new Float64Array(2 * nb);
        m.decimateMinMax(xs, ys.map(v => v === null ? NaN : v), 0, xs.length, x0, x1, nb, out);
        const gx = new Float64Array(2 * nb);
        m.gridX(x0, x1, nb, gx);
        return {v: Array.from(out, v => v === v ? v : null), x: Array.from(gx)};
        """,
        [x.tolist(), [None if math.isnan(v) else v for v in y], x0, x1, nb],
    )
    w = (x1 - x0) / nb
    assert got["x"] == pytest.approx([x0 + (b + h) * w for b in range(nb) for h in (0, 0.5)])
    seen_empty = False
    for b in range(nb):
        inside = (
            (x >= x0 + b * w) & (x < x0 + (b + 1) * w)
            if b < nb - 1
            else (x >= x0 + b * w) & (x < x1)
        )
        vals = y[inside]
        idx = np.flatnonzero(inside)[~np.isnan(vals)]
        pair = got["v"][2 * b : 2 * b + 2]
        if idx.size == 0:
            assert pair == [None, None]
            seen_empty = True
            continue
        lo_i, hi_i = idx[np.argmin(y[idx])], idx[np.argmax(y[idx])]
        first, second = (lo_i, hi_i) if lo_i <= hi_i else (hi_i, lo_i)
        assert pair == [y[first], y[second]], b
    assert seen_empty and 50.0 in got["v"]


def test_long_trace_folds_live_samples_into_the_records_grid(page: Any) -> None:
    # The record's buckets first (an envelope reply), then live samples folded in uneven frames
    # from a ring that moves on: every bucket is the min and max of its ticks (numpy), on the
    # grid of B ticks, and points left of the window are dropped.
    rng = np.random.default_rng(7)
    B, ts, k_join, n_live = 50, 0.005, 1000, 4321
    k = np.arange(k_join - 30, k_join + n_live)  # the ring starts inside a bucket
    y = rng.normal(size=k.size)
    y[rng.integers(0, k.size, size=200)] = np.nan
    frames = rng.integers(1, 90, size=400).tolist()
    env = {"k": [0, 500, 950], "y": {"min": [-1.0, -2.0, None], "max": [1.0, 2.0, None]}}
    got = run(
        page,
        "longtrace.js",
        """
        const [B, ts, kJoin, ks, ys, frames, env] = arg;
        const t = new m.LongTrace();
        t.setup(B, ts, ["y"], kJoin);
        const Y = ys.map(v => v === null ? NaN : v);
        let end = 0, fi = 0, x0 = -1;
        while (end < ks.length) {
          end = Math.min(ks.length, end + frames[fi++ % frames.length]);
          const a = Math.max(0, end - 600); // a ring of 600 samples
          t.fold({k: ks.slice(a, end), y: Y.slice(a, end)});
          if (fi === 5) t.setHistory(env, 0); // the record arrives after a few frames
        }
        const all = t.view(-1);
        const whole = {x: Array.from(all.x), k: Array.from(all.k),
                       y: Array.from(all.y, v => v === v ? v : null)};
        const cut = t.view(20.0);
        return {whole, cutX0: cut.x[0], cutN: cut.x.length};
        """,
        [B, ts, k_join, k.tolist(), [None if math.isnan(v) else v for v in y], frames, env],
    )
    w = got["whole"]
    # the record's buckets before kJoin: (min, max) at the bucket's start and middle
    assert w["k"][:6] == [0, 0, 500, 500, 950, 950]
    assert w["y"][:6] == [-1.0, 1.0, -2.0, 2.0, None, None]
    assert w["x"][:2] == pytest.approx([0.0, 25 * ts])
    # then one bucket per B live ticks from kJoin on (the last one still open)
    ids = sorted({int(kk) // B for kk in k if kk >= k_join})
    assert w["k"][6:] == [i * B for i in ids for _ in (0, 1)]
    for j, b in enumerate(ids):
        inside = (k >= b * B) & (k < (b + 1) * B) & ~np.isnan(y)
        vals, pos = y[inside], np.flatnonzero(inside)
        pair = w["y"][6 + 2 * j : 8 + 2 * j]
        if vals.size == 0:
            assert pair == [None, None]
            continue
        lo, hi = pos[np.argmin(vals)], pos[np.argmax(vals)]
        assert pair == [y[min(lo, hi)], y[max(lo, hi)]], b
    assert got["cutX0"] >= 20.0 - B * ts and got["cutN"] < len(w["x"])


def test_rig_link_loss_is_over_the_last_10_s(page: Any) -> None:
    # Polls every 0.5 s of counters since start: 1000 sent per poll, 3 lost per poll from t = 20 s
    # on; the pill shows the window's loss (3 / 1000 = 0.3 %), not since start's.
    polls = [(500 * i, 1000 * i, 3 * max(0, i - 40)) for i in range(61)]
    got = run(
        page,
        "header.js",
        """
        const w = new m.LinkLoss(10000);
        for (const [t, s, l] of arg) w.add(t, s, l);
        const r = w.recent();
        const st = {simulated: false, link: {sent: arg.at(-1)[1], lost: arg.at(-1)[2],
                    rtt_p50_ms: 1.5, rtt_p99_ms: 4.2}};
        const v = m.linkView(st, r);
        const since = m.linkView(st);
        w.add(31000, 10, 0); // a restarted server: its counters start again
        return {r, figs: v.figs, title: v.title, since: since.figs, after: w.recent()};
        """,
        polls,
    )
    # the window: from the last poll at least 10 s old (t = 20 s) to the newest (t = 30 s)
    t0, s0, l0 = next(p for p in reversed(polls) if p[0] <= 30_000 - 10_000)
    assert got["r"] == {"sent": 60_000 - s0, "lost": 60 - l0, "span_s": (30_000 - t0) / 1000}
    assert got["figs"] == "loss 0.3 % · rtt 1.50/4.20 ms"
    assert "over the last 10 s (60 of 20000)" in got["title"]
    assert got["since"] == "loss 0.1 % · rtt 1.50/4.20 ms"  # 60 of 60000 since start
    assert got["after"] is None
