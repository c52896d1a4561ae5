// Compare recorded runs: up to four chosen in the list (a checkbox per row), their metrics side
// by side (GET /api/runs/{id}), and their θ, e and u drawn together on the charts, aligned at
// each run's start (tick 0 of every run at the first run's first tick). The charts are frozen on
// the first chosen run (its every column, as "View" does); the others join as extra series on
// the θ, e and u charts (charts.js setCompare), decimated with the same step so that index j of
// every run is the same number of ticks into it.

import { compareCol } from "../charts.js";
import { $, VIEW_MAX_POINTS, decimationStep, el, fix } from "./format.js";

/** Most runs compared at once. */
export const COMPARE_MAX = 4;

/**
 * The table's rows: label, and the figure of a run (GET /api/runs/{id}) as shown.
 * @type {[string, (run: object) => string][]}
 */
export const COMPARE_ROWS = [
  ["RMSE (°)", (r) => fix(r.rmse_deg)],
  ["max |e| (°)", (r) => fix(r.max_abs_e_deg)],
  ["saturated (%)", (r) => (typeof r.saturated_fraction === "number" ? (100 * r.saturated_fraction).toFixed(1) : "–")],
  ["mean |Δu| (V/tick)", (r) => fix(r.chattering_v, 4)],
  ["controller", (r) => controllerKind(r.controller)],
  ["gains", (r) => gainsText(r.controller)],
  ["plant", (r) => String(r.plant ?? "–")],
  ["duration (s)", (r) => fix(r.duration_s, 2)],
];

/** "asmc_hw safe" from a controller's settings: its kind and its string choices. */
export function controllerKind(c) {
  if (!c || typeof c !== "object") return "–";
  const choices = Object.entries(c)
    .filter(([key, v]) => key !== "type" && key !== "preset" && typeof v === "string")
    .map(([, v]) => v);
  return [String(c.type ?? "?"), ...choices].join(" ");
}

/** "k_sw=0.5 alpha=0.1 ..." from a controller's settings: every number it was recorded with. */
export function gainsText(c) {
  if (!c || typeof c !== "object") return "–";
  return Object.entries(c)
    .filter(([key, v]) => key !== "k" && typeof v === "number")
    .map(([key, v]) => `${key}=${v}`)
    .join(" ");
}

/**
 * Place every `step`-th tick of a run (columns with `k`) at its index j = (k - k0) / step in
 * arrays of length n (NaN where the run has no tick there).
 */
export function alignRun(cols, k0, step, names, n) {
  const out = {};
  for (const c of names) out[c] = new Float64Array(n).fill(NaN);
  const k = cols.k;
  for (let i = 0; i < k.length; i++) {
    const j = (k[i] - k0) / step;
    if (j < 0 || j >= n || j !== Math.floor(j)) continue;
    for (const c of names) out[c][j] = cols[c][i];
  }
  return out;
}

/** The compare view; `drawer` is the runs drawer (runs.js). */
export function initCompare(drawer) {
  const { rs, state, charts, ctx } = drawer;
  rs.compare = []; // ids, in the order chosen
  rs.compareShown = false;
  const details = new Map(); // id -> GET /api/runs/{id}

  /** The row's checkbox (list.js puts it in each row). */
  function compareBox(run) {
    const id = run.id;
    const box = el("input", {
      type: "checkbox",
      class: "run-compare",
      "aria-label": `Compare run ${id}`,
      title: `Choose run ${id} for the comparison (up to ${COMPARE_MAX})`,
    });
    box.checked = rs.compare.includes(id);
    box.addEventListener("change", () => toggleCompare(id, box.checked, box));
    return el("label", { class: "run-compare-label" }, box, "Compare");
  }

  async function toggleCompare(id, on, box) {
    if (on && !rs.compare.includes(id)) {
      if (rs.compare.length >= COMPARE_MAX) {
        if (box) box.checked = false;
        drawer.setMsg("runs-msg", `at most ${COMPARE_MAX} runs are compared at once`, true);
        return;
      }
      rs.compare.push(id);
    } else if (!on) {
      rs.compare = rs.compare.filter((x) => x !== id);
    }
    await renderCompare();
  }

  async function detail(id) {
    const have = details.get(id);
    if (have && !have.recording) return have;
    const r = await drawer.call("GET", `/api/runs/${id}`);
    if (!r.ok) throw new Error(`run ${id}: ${r.message}`);
    details.set(id, r.data);
    return r.data;
  }

  async function renderCompare() {
    const box = $("run-compare");
    const ids = rs.compare.slice();
    box.hidden = ids.length === 0;
    $("btn-compare-show").disabled = ids.length < 2;
    if (!ids.length) return;
    let runs;
    try {
      runs = await Promise.all(ids.map(detail));
    } catch (err) {
      drawer.setMsg("runs-msg", err.message, true);
      return;
    }
    if (rs.compare.join() !== ids.join()) return; // changed meanwhile: a newer call draws
    const table = el("table", { class: "compare-table", id: "compare-table" });
    table.append(el("caption", { text: `${ids.length} run${ids.length === 1 ? "" : "s"} side by side` }));
    table.append(
      el(
        "thead",
        {},
        el("tr", {}, el("th", { scope: "col", text: "" }), ...runs.map((r) => el("th", { scope: "col", text: `#${r.id}` }))),
      ),
    );
    const tb = el("tbody");
    for (const [label, figure] of COMPARE_ROWS) {
      tb.append(el("tr", {}, el("th", { scope: "row", text: label }), ...runs.map((r) => el("td", { text: figure(r) }))));
    }
    table.append(tb);
    $("compare-body").replaceChildren(table);
  }

  /** The chosen runs on the charts: frozen on the first, the others' θ, e, u aligned with it. */
  async function showCompare() {
    const ids = rs.compare.slice();
    if (ids.length < 2) return;
    drawer.setMsg("runs-msg", `loading runs ${ids.join(", ")}…`);
    const columns = ctx.columns().filter((c) => c !== "k");
    let runs;
    let loaded;
    try {
      runs = await Promise.all(ids.map(detail));
      const longest = Math.max(...runs.map((r) => r.ticks || 0));
      const step = decimationStep(longest, VIEW_MAX_POINTS);
      loaded = await Promise.all(
        runs.map((r, i) => drawer.loadSamples(r.id, i === 0 ? columns : ["theta", "e", "u"], longest, VIEW_MAX_POINTS)),
      );
      if (loaded.some((l) => l.step !== step)) throw new Error("the runs came back with different steps");
    } catch (err) {
      drawer.setMsg("runs-msg", err.message, true);
      return;
    }
    const step = loaded[0].step;
    const first = runs[0];
    const ts = typeof first.Ts === "number" ? first.Ts : state.ts;
    const k0 = typeof first.k_first === "number" ? first.k_first : loaded[0].cols.k[0];
    const n = Math.max(...runs.map((r, i) => Math.ceil((r.ticks || loaded[i].cols.k.length * step) / step)));
    // The first run's own columns on its tick grid, the others aligned by run-relative tick.
    const cols = alignRun(loaded[0].cols, k0, step, columns, n);
    cols.k = new Float64Array(n);
    cols.t = new Float64Array(n);
    for (let j = 0; j < n; j++) {
      cols.k[j] = k0 + j * step;
      cols.t[j] = j * step * ts; // run time: 0 at every compared run's start
    }
    cols.x = cols.t;
    for (let i = 1; i < runs.length; i++) {
      const r = runs[i];
      const rk0 = typeof r.k_first === "number" ? r.k_first : loaded[i].cols.k[0];
      const a = alignRun(loaded[i].cols, rk0, step, ["theta", "e", "u"], n);
      for (const c of ["theta", "e", "u"]) cols[compareCol(i - 1, c)] = a[c];
    }
    if (state.live) ctx.pause();
    charts.setCompare(runs.slice(1).map((r) => ({ label: `run ${r.id}` })));
    rs.compareShown = true;
    const t1 = cols.t[n - 1];
    state.frozen = { cols, end: t1, zoom: [cols.t[0], t1 > cols.t[0] ? t1 : cols.t[0] + 1], events: [], run: { id: first.id, k_first: k0, step }, compare: ids };
    ctx.runSignals(first);
    state.viewDirty = true;
    const v = $("view-state");
    v.textContent = `COMPARE ${ids.join(", ")}`;
    v.className = "view-state paused";
    const every = step > 1 ? ` (every ${step}th tick)` : "";
    drawer.setMsg("runs-msg", `runs ${ids.join(", ")} on the charts from their starts${every}; Resume live returns`);
    drawer.renderList();
    drawer.renderView();
  }

  /** Take the compared runs off the charts once the charts show something else. */
  function compareViewChanged() {
    if (rs.compareShown && !(state.frozen && state.frozen.compare)) {
      rs.compareShown = false;
      charts.setCompare([]);
    }
  }

  function clearCompare() {
    rs.compare = [];
    renderCompare();
    drawer.renderList();
  }

  $("btn-compare-show").addEventListener("click", showCompare);
  $("btn-compare-clear").addEventListener("click", clearCompare);

  return { compareBox, toggleCompare, renderCompare, showCompare, clearCompare, compareViewChanged };
}
