// Replay a recorded run on the twin and draw sim beside rig: POST /api/runs/{id}/replay runs the
// run's own settings, reference and events on a simulated plant (the server's worker thread), and
// its θ, e and u are drawn on the run's view as extra series of the θ, e and u charts (the compare
// slots of charts.js, labelled "sim (twin)"), aligned by the run's own ticks k; the charts are
// frozen on the recorded run ("rig"), with its every column, as "View" does. The panel under the
// button holds the legend and the sim-vs-rig figures of the whole run.

import { CHART_SPECS, COMPARE_STROKES, compareCol } from "../charts.js";
import { alignRun } from "./compare.js";
import { $, VIEW_MAX_POINTS, chartEvents, decimationStep, el, fix } from "./format.js";

/** The plant a replay runs on, and the legend's name for it. */
export const REPLAY_PLANT = "twin";
export const SIM_LABEL = `sim (${REPLAY_PLANT})`;
export const RIG_LABEL = "rig";

/** The rig's θ colour on the charts. */
const RIG_STROKE = CHART_SPECS[0].series.find((x) => x.col === "theta").stroke;

/** The columns of the replay drawn on the charts (θ, e, u charts' compare slots). */
const SIM_COLUMNS = ["theta", "e", "u"];

/** The figures shown: label, the reply's metric, decimals and unit. */
export const REPLAY_FIGURES = [
  ["θ sim − rig RMSE", "theta_rmse_deg", 3, "°"],
  ["max |θ sim − rig|", "theta_max_abs_deg", 3, "°"],
  ["RMSE of e, rig", "rig_rmse_deg", 3, "°"],
  ["RMSE of e, sim", "sim_rmse_deg", 3, "°"],
  ["u sim − rig RMSE", "u_rmse_v", 3, " V"],
];

/** The replay part of a run's details; `drawer` is the runs drawer (runs.js). */
export function initReplay(drawer) {
  const { rs, state, charts, ctx } = drawer;

  /** The button and the result panel for `run` (appended by detail.js to the run's details). */
  function replayBox(run) {
    const out = el("div", { class: "replay-out", id: "replay-out", role: "status", "aria-live": "polite" });
    const btn = el("button", {
      type: "button",
      id: "btn-replay",
      class: "btn-replay",
      text: "Replay on twin",
      title: `Replay run ${run.id}'s settings, reference and events on the simulated twin and overlay sim on rig`,
    });
    btn.addEventListener("click", () => replay(run, btn, out));
    if (rs.replay && rs.replay.id === run.id) renderResult(out, rs.replay.reply);
    return el("div", { class: "replay-box" }, btn, out);
  }

  async function replay(run, btn, out) {
    btn.disabled = true;
    out.replaceChildren(el("span", { text: `replaying run ${run.id} on the ${REPLAY_PLANT}…` }));
    try {
      await showReplay(run, out);
    } finally {
      btn.disabled = false;
    }
  }

  async function showReplay(run, out) {
    const id = run.id;
    const r = await drawer.call("POST", `/api/runs/${id}/replay`, { plant: REPLAY_PLANT, max_points: VIEW_MAX_POINTS });
    if (!r.ok) {
      out.replaceChildren(el("span", { class: "bad", text: `replay of run ${id}: ${r.message}` }));
      return;
    }
    const reply = r.data;
    const columns = ctx.columns().filter((c) => c !== "k");
    let loaded;
    try {
      loaded = await drawer.loadSamples(id, columns, reply.ticks, VIEW_MAX_POINTS);
    } catch (err) {
      out.replaceChildren(el("span", { class: "bad", text: `run ${id}: ${err.message}` }));
      return;
    }
    const step = loaded.step;
    if (step !== reply.step || step !== decimationStep(reply.ticks, VIEW_MAX_POINTS)) {
      out.replaceChildren(el("span", { class: "bad", text: "the run and its replay came back with different steps" }));
      return;
    }
    const ts = typeof run.Ts === "number" ? run.Ts : state.ts;
    const k0 = typeof run.k_first === "number" ? run.k_first : reply.columns.k[0];
    const n = reply.points;
    // The rig's columns and the sim's on one tick grid from the run's first tick.
    const cols = alignRun(loaded.cols, k0, step, columns, n);
    const sim = {};
    for (const c of ["k", ...SIM_COLUMNS]) sim[c] = Float64Array.from(reply.columns[c], (v) => (v === null ? NaN : v));
    const a = alignRun(sim, k0, step, SIM_COLUMNS, n);
    for (const c of SIM_COLUMNS) cols[compareCol(0, c)] = a[c];
    cols.k = new Float64Array(n);
    cols.x = new Float64Array(n);
    for (let j = 0; j < n; j++) {
      cols.k[j] = k0 + j * step;
      cols.x[j] = cols.k[j] * ts;
    }
    const events = chartEvents(run.events, ts);
    if (state.live) ctx.pause();
    charts.setCompare([{ label: SIM_LABEL }]);
    rs.compareShown = true; // compare.js takes the series off once the charts show something else
    rs.replay = { id, reply };
    const t0 = cols.x[0];
    const t1 = cols.x[n - 1];
    state.frozen = {
      cols,
      end: t1,
      zoom: [t0, t1 > t0 ? t1 : t0 + 1],
      events,
      run: { id, k_first: k0, step },
      compare: [id],
      replay: { id, plant: reply.plant, step },
    };
    state.viewDirty = true;
    const v = $("view-state");
    v.textContent = `REPLAY ${id}`;
    v.className = "view-state paused";
    const every = step > 1 ? ` (every ${step}th tick)` : "";
    drawer.setMsg("runs-msg", `run ${id} (${RIG_LABEL}) and its replay (${SIM_LABEL}) on the charts${every}; Resume live returns`);
    renderResult(out, reply);
    drawer.renderList();
    drawer.renderView();
  }

  /** The legend (rig vs sim, in the charts' colours) and the figures of the whole run. */
  function renderResult(out, reply) {
    const swatch = (color) => {
      const s = el("span", { class: "replay-swatch", "aria-hidden": "true" });
      s.style.borderColor = color;
      return s;
    };
    const legend = el(
      "p",
      { class: "replay-legend", id: "replay-legend" },
      el("span", { class: "replay-key" }, swatch(RIG_STROKE), `${RIG_LABEL}: run ${reply.run_id} as recorded`),
      el(
        "span",
        { class: "replay-key" },
        swatch(COMPARE_STROKES[0]),
        `${SIM_LABEL}: replayed (seed ${reply.seed ?? "–"}, ${reply.ticks} ticks)`,
      ),
    );
    const table = el("table", { class: "replay-table", id: "replay-table" });
    const tb = el("tbody");
    const m = reply.metrics || {};
    for (const [label, key, digits, unit] of REPLAY_FIGURES) {
      tb.append(el("tr", {}, el("th", { scope: "row", text: label }), el("td", { text: `${fix(m[key], digits)}${unit}` })));
    }
    table.append(tb);
    const applied = (reply.applied || []).map((e) => `${e.kind}@${e.run_tick}`).join(", ");
    const evs = el("p", { class: "detail-line", text: `events replayed: ${applied || "none"}` });
    out.replaceChildren(legend, table, evs);
  }

  return { replayBox };
}
