// Layouts of your own: which signals go on which chart, y auto or fixed per chart, the window
// (up to the whole run) and readouts of the latest values; saved by name in this browser
// (localStorage) or on the server to share (/api/layouts). A layout is data:
//   {name, window_s: seconds | "run", charts: [{signals: [column, ...], y: "auto" | {min, max}}], readouts}
// The column list, units and bounds are the server's (GET /api/layouts/signals); the default
// layout is what the page drew before layouts: the five charts of CHART_SPECS, their ids kept.
//
// Also here: the min/max decimation the long windows are drawn through (decimateMinMax), written
// once and tested against an independent computation (tests/browser/test_browser_units.py).

import { CHART_SPECS } from "./charts.js";
import { wirePanelClose } from "./panel.js";

/** Where the layout in force is kept between visits, and the ones saved in this browser. */
export const LAYOUT_KEY = "pam.layout.v1";
export const SAVED_KEY = "pam.layouts.v1";

/** The windows offered (s); "run" is the whole run in progress. */
export const WINDOWS = [10, 30, 60, 600, "run"];

/** The default layout: the five charts the page has always drawn, 10 s, no readouts. */
export const DEFAULT_LAYOUT = Object.freeze({
  name: "default",
  window_s: 10,
  charts: CHART_SPECS.map((s) => ({ signals: s.series.map((x) => x.col), y: "auto" })),
  readouts: false,
});

/** Colours for a custom chart's series, in order (one not taken by the default's style). */
const STROKES = ["#1f5fbf", "#c0162b", "#1c7c3a", "#e07000", "#7b3fb5", "#0e8a8a", "#a0522d", "#1b1f24"];

const clone = (v) => JSON.parse(JSON.stringify(v));

/** Whether `layout` draws exactly the default's charts (then the default's specs and ids are used). */
export function isDefaultCharts(layout) {
  const a = layout.charts;
  const b = DEFAULT_LAYOUT.charts;
  return (
    a.length === b.length &&
    a.every((c, i) => c.y === "auto" && c.signals.length === b[i].signals.length && c.signals.every((s, j) => s === b[i].signals[j]))
  );
}

/**
 * The chart specs (charts.js) a layout draws. The default's charts are CHART_SPECS themselves
 * (ids chart-theta ... chart-u, bands, limits, overlay slots); a custom chart i is `chart-L<i>`,
 * each series styled like the default's series of the same column where there is one.
 * @param {Object} layout
 * @param {Object<string, string>} units column -> unit (from the server)
 */
export function specsOf(layout, units = {}) {
  if (isDefaultCharts(layout)) return CHART_SPECS;
  const known = {};
  for (const spec of CHART_SPECS) for (const s of spec.series) known[s.col] = s;
  const n = layout.charts.length;
  return layout.charts.map((c, i) => {
    const series = c.signals.map((col, j) => {
      const k = known[col];
      const unit = units[col] || "";
      const base = { col, short: col, label: unit ? `${col} (${unit})` : col, stroke: STROKES[j % STROKES.length], width: 1.25 };
      // The default's look (and a controller signal's symbol, whose legend follows its meaning)
      return k ? { ...base, label: k.label, stroke: k.stroke, dash: k.dash, symbol: k.symbol, simOnly: k.simOnly } : base;
    });
    const spec = {
      id: `chart-L${i}`,
      yLabel: units[c.signals[0]] || "",
      series,
      y: c.y === "auto" ? "auto" : [c.y.min, c.y.max],
    };
    if (i === n - 1) spec.xLabel = "t (s)";
    // A past run drawn over the charts (runs.js) lands on a chart showing theta, e or u.
    if (c.signals.includes("theta")) {
      spec.overlay = { col: "ov_theta", label: "θ" };
      spec.compare = { col: "theta", label: "θ", unit: "deg" };
    } else if (c.signals.includes("e")) {
      spec.overlay = { col: "ov_e", label: "e" };
      spec.compare = { col: "e", label: "e", unit: "deg" };
    } else if (c.signals.includes("u")) {
      spec.compare = { col: "u", label: "u", unit: "V" };
    }
    return spec;
  });
}

/**
 * A layout's shape checked in the page (the server checks it again, with the same bounds):
 * the cleaned layout, or throws an Error naming what is wrong.
 * @param {Object} v
 * @param {{signals: string[], maxCharts: number, maxSignals: number}} allowed
 */
export function checkLayout(v, allowed) {
  if (!v || typeof v !== "object") throw new Error("a layout is an object");
  const w = v.window_s;
  if (!(w === "run" || (typeof w === "number" && w >= 1 && w <= 86400))) throw new Error("window_s: seconds or \"run\"");
  if (!Array.isArray(v.charts) || v.charts.length < 1 || v.charts.length > allowed.maxCharts) {
    throw new Error(`charts: 1 to ${allowed.maxCharts}`);
  }
  const charts = v.charts.map((c, i) => {
    const sig = Array.isArray(c && c.signals) ? c.signals : [];
    if (sig.length < 1 || sig.length > allowed.maxSignals) throw new Error(`chart ${i + 1}: 1 to ${allowed.maxSignals} signals`);
    for (const s of sig) if (!allowed.signals.includes(s)) throw new Error(`chart ${i + 1}: ${s} is not a signal`);
    const y = c.y === "auto" || c.y === undefined ? "auto" : c.y;
    if (y !== "auto" && !(typeof y.min === "number" && typeof y.max === "number" && y.max > y.min)) {
      throw new Error(`chart ${i + 1}: y is "auto" or {min, max} with min < max`);
    }
    return { signals: [...sig], y: y === "auto" ? "auto" : { min: y.min, max: y.max } };
  });
  return { name: String(v.name || ""), window_s: w, charts, readouts: !!v.readouts };
}

/**
 * Min/max decimation onto a shared grid: [x0, x1) cut into `n` buckets of equal width; bucket b
 * gives two values, out[2b] and out[2b + 1]: its min and its max in the order they occur (NaN,
 * NaN for a bucket without a finite value), so peaks survive and an hour draws as smoothly as
 * ten seconds. Every series of a chart decimated over the same grid shares one x column
 * (gridX). NaN and null are skipped.
 * @param {ArrayLike<number>} xs increasing x
 * @param {ArrayLike<number>} ys values (any unit)
 * @param {number} i0 first index
 * @param {number} i1 one past the last index
 * @param {number} x0 left edge
 * @param {number} x1 right edge (exclusive)
 * @param {number} n buckets
 * @param {Float64Array} out at least 2·n long
 */
export function decimateMinMax(xs, ys, i0, i1, x0, x1, n, out) {
  out.fill(NaN, 0, 2 * n);
  const w = (x1 - x0) / n;
  for (let i = i0; i < i1; i++) {
    const x = xs[i];
    if (!(x >= x0 && x < x1)) continue;
    foldPair(out, 2 * Math.min(n - 1, Math.floor((x - x0) / w)), ys[i]);
  }
}

/**
 * Fold value `y` into the bucket whose two values are pair[j], pair[j + 1] (NaN, NaN: empty):
 * afterwards they are the bucket's min and max in the order they occurred. NaN and null are
 * skipped. The one rule of the page's decimation (decimateMinMax, longtrace.js).
 */
export function foldPair(pair, j, y) {
  if (y == null || y !== y) return;
  const p = pair[j];
  if (p !== p) {
    pair[j] = y; // the first value: both ends until another one comes
    pair[j + 1] = y;
    return;
  }
  const q = pair[j + 1];
  const lo = p < q ? p : q;
  const hi = p < q ? q : p;
  // A new extreme comes last; the other end (which occurred before it) goes first.
  if (y < lo) {
    pair[j] = hi;
    pair[j + 1] = y;
  } else if (y > hi) {
    pair[j] = lo;
    pair[j + 1] = y;
  }
}

/** The shared x of decimateMinMax's output: bucket b's values at its start and its middle. */
export function gridX(x0, x1, n, out) {
  const w = (x1 - x0) / n;
  for (let b = 0; b < n; b++) {
    out[2 * b] = x0 + b * w;
    out[2 * b + 1] = x0 + (b + 0.5) * w;
  }
}

function readJson(key, fallback) {
  try {
    const v = JSON.parse(localStorage.getItem(key) || "null");
    return v === null ? fallback : v;
  } catch {
    return fallback;
  }
}

function writeJson(key, v) {
  try {
    localStorage.setItem(key, JSON.stringify(v));
    return true;
  } catch {
    return false; // private mode or full
  }
}

const el = (tag, props = {}, ...kids) => {
  const e = Object.assign(document.createElement(tag), props);
  e.append(...kids);
  return e;
};

/**
 * The Layout panel (#dlg-layout) and the layout in force.
 * @param {{
 *   api: (path: string, opts?: Object) => Promise<any>,
 *   apply: (layout: Object, specs: Object[]) => void,
 * }} ctx `apply` puts a layout on the charts (main.js)
 */
export function initLayout(ctx) {
  const dlg = document.getElementById("dlg-layout");
  const btn = document.getElementById("btn-layout");
  const list = document.getElementById("layout-charts");
  const msg = document.getElementById("layout-msg");
  const selWindow = document.getElementById("layout-window");
  const chkReadouts = document.getElementById("layout-readouts");
  const inName = document.getElementById("layout-name");
  const selServer = document.getElementById("layout-server-list");
  const selLocal = document.getElementById("layout-local-list");
  let allowed = { signals: DEFAULT_LAYOUT.charts.flatMap((c) => c.signals), units: {}, maxCharts: 12, maxSignals: 8 };
  let draft = clone(DEFAULT_LAYOUT);
  let current = clone(DEFAULT_LAYOUT);
  const say = (text, bad = false) => {
    msg.textContent = text;
    msg.classList.toggle("bad", bad);
  };

  function render() {
    list.replaceChildren();
    draft.charts.forEach((c, i) => {
      const row = el("fieldset", { className: "layout-chart" });
      row.dataset.chart = String(i);
      row.append(el("legend", { textContent: `Chart ${i + 1}` }));
      const picks = el("div", { className: "layout-signals" });
      for (const s of allowed.signals) {
        const cb = el("input", { type: "checkbox", value: s, checked: c.signals.includes(s) });
        cb.dataset.signal = s;
        cb.addEventListener("change", () => {
          c.signals = allowed.signals.filter((x) => (x === s ? cb.checked : c.signals.includes(x)));
        });
        const unit = allowed.units[s];
        picks.append(el("label", { title: unit ? `${s} (${unit})` : s }, cb, ` ${s}`));
      }
      row.append(picks);
      const fixed = c.y !== "auto";
      const yMode = el("select", { className: "layout-y" });
      yMode.append(el("option", { value: "auto", textContent: "y auto", selected: !fixed }), el("option", { value: "fixed", textContent: "y fixed", selected: fixed }));
      const lo = el("input", { type: "number", step: "any", className: "layout-ymin", value: fixed ? String(c.y.min) : "-1", disabled: !fixed, ariaLabel: `chart ${i + 1} y min` });
      const hi = el("input", { type: "number", step: "any", className: "layout-ymax", value: fixed ? String(c.y.max) : "1", disabled: !fixed, ariaLabel: `chart ${i + 1} y max` });
      const setY = () => {
        const f = yMode.value === "fixed";
        lo.disabled = hi.disabled = !f;
        c.y = f ? { min: Number(lo.value), max: Number(hi.value) } : "auto";
      };
      yMode.addEventListener("change", setY);
      lo.addEventListener("input", setY);
      hi.addEventListener("input", setY);
      const del = el("button", { type: "button", className: "layout-remove", textContent: "Remove", title: "Remove this chart" });
      del.addEventListener("click", () => {
        if (draft.charts.length <= 1) return say("a layout has at least one chart", true);
        draft.charts.splice(i, 1);
        render();
      });
      row.append(el("div", { className: "layout-yrow" }, yMode, lo, "…", hi, del));
      list.append(row);
    });
    selWindow.value = String(draft.window_s);
    if (selWindow.value !== String(draft.window_s)) {
      selWindow.append(el("option", { value: String(draft.window_s), textContent: `${draft.window_s} s` }));
      selWindow.value = String(draft.window_s);
    }
    chkReadouts.checked = !!draft.readouts;
    inName.value = draft.name === "default" ? "" : draft.name;
    document.getElementById("btn-layout-add").disabled = draft.charts.length >= allowed.maxCharts;
  }

  function fromForm() {
    const w = selWindow.value === "run" ? "run" : Number(selWindow.value);
    return checkLayout({ ...draft, window_s: w, readouts: chkReadouts.checked, name: inName.value.trim() }, allowed);
  }

  /** Put `layout` on the charts and keep it for the next visit. */
  function use(layout, keep = true) {
    const lay = checkLayout(layout, allowed);
    current = lay;
    draft = clone(lay);
    ctx.apply(lay, specsOf(lay, allowed.units));
    if (keep) writeJson(LAYOUT_KEY, lay);
    if (dlg.open) render();
  }

  function refreshLocal() {
    const saved = readJson(SAVED_KEY, {});
    selLocal.replaceChildren(el("option", { value: "", textContent: "– in this browser –" }));
    for (const n of Object.keys(saved).sort()) selLocal.append(el("option", { value: n, textContent: n }));
  }

  async function refreshServer() {
    try {
      const r = await ctx.api("/api/layouts");
      selServer.replaceChildren(el("option", { value: "", textContent: "– on the server –" }));
      for (const l of r.layouts) selServer.append(el("option", { value: l.name, textContent: l.name }));
    } catch (e) {
      say(`server layouts: ${e.message}`, true);
    }
  }

  const named = () => {
    const lay = fromForm();
    if (!lay.name) throw new Error("name: give the layout a name (1 to 64 letters, digits, blanks, _ . -)");
    return lay;
  };

  const act = (fn) => async () => {
    try {
      await fn();
    } catch (e) {
      say(e.message || String(e), true);
    }
  };

  document.getElementById("btn-layout-add").addEventListener("click", () => {
    if (draft.charts.length >= allowed.maxCharts) return;
    draft.charts.push({ signals: [allowed.signals.includes("theta") ? "theta" : allowed.signals[0]], y: "auto" });
    render();
  });
  document.getElementById("btn-layout-apply").addEventListener(
    "click",
    act(() => {
      use(fromForm());
      say("applied");
    }),
  );
  document.getElementById("btn-layout-save").addEventListener(
    "click",
    act(() => {
      const lay = named();
      const saved = readJson(SAVED_KEY, {});
      saved[lay.name] = lay;
      if (!writeJson(SAVED_KEY, saved)) throw new Error("this browser keeps nothing (private mode or full)");
      use(lay);
      refreshLocal();
      say(`saved in this browser as ${lay.name}`);
    }),
  );
  document.getElementById("btn-layout-save-server").addEventListener(
    "click",
    act(async () => {
      const lay = named();
      const { name, ...body } = lay;
      await ctx.api(`/api/layouts/${encodeURIComponent(name)}`, { method: "PUT", body });
      use(lay);
      await refreshServer();
      selServer.value = name;
      say(`saved on the server as ${name}`);
    }),
  );
  document.getElementById("btn-layout-load").addEventListener(
    "click",
    act(async () => {
      const name = selServer.value;
      if (!name) throw new Error("pick a layout on the server");
      const lay = await ctx.api(`/api/layouts/${encodeURIComponent(name)}`);
      use(lay);
      say(`loaded ${name} from the server`);
    }),
  );
  document.getElementById("btn-layout-load-local").addEventListener(
    "click",
    act(() => {
      const name = selLocal.value;
      const lay = readJson(SAVED_KEY, {})[name];
      if (!lay) throw new Error("pick a layout saved in this browser");
      use(lay);
      say(`loaded ${name} from this browser`);
    }),
  );
  document.getElementById("btn-layout-reset").addEventListener("click", () => {
    use(clone(DEFAULT_LAYOUT));
    say("the default five charts");
  });
  wirePanelClose(dlg, document.getElementById("layout-close"), btn, () => {});
  btn.addEventListener("click", () => {
    if (dlg.open) {
      dlg.close();
      return;
    }
    draft = clone(current);
    render();
    refreshLocal();
    refreshServer();
    say("");
    dlg.show();
    btn.setAttribute("aria-expanded", "true");
  });

  // The signals the server knows, then the layout kept from the last visit (once the page has
  // its token: main.js calls this after the first status).
  let ready = null;
  const load = () =>
    (ready ||= (async () => {
      try {
        const s = await ctx.api("/api/layouts/signals");
        allowed = {
          signals: s.signals.map((x) => x.name),
          units: Object.fromEntries(s.signals.map((x) => [x.name, x.unit])),
          maxCharts: s.max_charts,
          maxSignals: s.max_signals,
        };
      } catch {
        // an older server without layouts: the default's columns only
      }
      const kept = readJson(LAYOUT_KEY, null);
      if (kept) {
        try {
          use(kept, false);
        } catch {
          // a kept layout this server cannot draw: the default
        }
      }
    })());

  return {
    /** The layout in force. */
    current: () => current,
    use,
    load,
    get ready() {
      return load();
    },
  };
}
