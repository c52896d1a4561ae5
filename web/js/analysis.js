// The analysis panel (issue 15): phase portraits (e, ė) and (s_k, Δs_k) with the boundary layer
// ±Φ, and the Lyapunov view V_k, ΔV_k over time, of the last N seconds. It reads the ring that
// main.js fills and draws at most ANALYSIS_HZ times a second, from main.js's animation frame,
// only while open. The numbers come from analysis/compute.js; the last ones are `last` (the
// browser test reads them through window.__pam.analysis).

import { analyse } from "./analysis/compute.js";
import { lines, scatter } from "./analysis/plot.js";
import { findStep, stepMetrics } from "./analysis/step.js";
import { lowerBound } from "./ring.js";

const ANALYSIS_HZ = 10;
const WINDOWS_S = [2, 5, 10, 20];
const DEFAULT_WINDOW_S = 5;

function el(tag, props = {}, children = []) {
  const x = document.createElement(tag);
  Object.assign(x, props);
  x.append(...children);
  return x;
}

/**
 * The stretch of the ring the panel analyses: the newest `windowS` seconds by tick (k is
 * monotonic; the trace's t restarts at every Start, so a search in t finds nonsense for up to a
 * ring's length after one), and, when the newest tick shown is in a run, none of the ticks
 * before its start (the loop was not driving then: the hold's e is no tracking error).
 * @param {ArrayLike<number>} k the ring's ticks, ascending
 * @param {number} windowS seconds
 * @param {number} ts s per tick
 * @param {{from: number|null, to: number|null} | null} run the run on screen (main.js state.run)
 * @returns {[number, number, boolean]} i0, i1 and whether the run's start cut the window
 */
export function windowIndices(k, windowS, ts, run) {
  const i1 = k.length;
  if (i1 === 0) return [0, 0, false];
  const kEnd = k[i1 - 1];
  let kFrom = kEnd - Math.round(windowS / ts) + 1;
  let clipped = false;
  // the run that holds the newest tick shown (live: the run in progress; paused: the frozen end)
  const holds = run && run.from !== null && run.from <= kEnd && (run.to === null || run.to > kEnd);
  if (holds && run.from > kFrom) {
    kFrom = run.from;
    clipped = true;
  }
  return [lowerBound(k, kFrom), i1, clipped];
}

/**
 * @param {{ring: import("./ring.js").SampleRing, state: object,
 *          band: () => {half: number, label: string},
 *          adaptationRate: () => number}} deps the ring and main.js's state; the s band in
 *   force (main.js's bandInfo: the boundary layer Φ, else ±K_sw); the ASMC's adaptation rate φ
 *   of eq. (18), NaN when the law has none
 */
export function initAnalysis({ ring, state, band, adaptationRate }) {
  const options = WINDOWS_S.map((s) =>
    el("option", { value: String(s), textContent: `${s} s`, selected: s === DEFAULT_WINDOW_S }),
  );
  const sel = el(
    "select",
    { id: "sel-analysis-window", title: "How many seconds of samples the views show" },
    options,
  );
  const frac = el("span", { id: "analysis-frac", className: "analysis-frac" });
  const close = el("button", { type: "button", textContent: "Close", title: "Back to the charts" });
  const canvases = {
    phaseE: el("canvas", { id: "cv-phase-e", ariaLabel: "Phase portrait: e against its rate" }),
    phaseS: el("canvas", { id: "cv-phase-s", ariaLabel: "Phase portrait: s against its step" }),
    V: el("canvas", { id: "cv-lyap-v", ariaLabel: "Lyapunov function V over time" }),
    dV: el("canvas", { id: "cv-lyap-dv", ariaLabel: "Lyapunov difference dV over time" }),
  };
  const head = el("div", { className: "analysis-head" }, [
    el("h2", { textContent: "Analysis" }),
    el("label", { htmlFor: "sel-analysis-window", textContent: "last" }),
    sel,
    frac,
    close,
  ]);
  const stepLine = el("div", { id: "analysis-step", className: "analysis-step", hidden: true });
  const grid = el("div", { className: "analysis-grid" }, Object.values(canvases));
  const panel = el("section", { id: "analysis", className: "analysis", hidden: true,
    ariaLabel: "Analysis: phase portraits and Lyapunov function" }, [head, stepLine, grid]);
  document.body.append(panel);

  const me = {
    windowS: DEFAULT_WINDOW_S,
    last: null, // the newest analyse() result, plus `window_s`
    draws: 0,
    step: null, // the newest reference step in the ring and its metrics (theta), or null
    vlines: [], // the s values of the ±Φ lines drawn on the (s, Δs) portrait
    get isOpen() {
      return !panel.hidden;
    },
    open() {
      panel.hidden = false;
      dirty = true;
    },
    close() {
      panel.hidden = true;
    },
    frame,
  };
  let dirty = true;
  let lastK = NaN;
  let lastAt = -Infinity;

  sel.addEventListener("change", () => {
    me.windowS = Number(sel.value);
    dirty = true;
  });
  close.addEventListener("click", () => me.close());
  const btn = document.getElementById("btn-analysis");
  if (btn) btn.addEventListener("click", () => (me.isOpen ? me.close() : me.open()));

  /** From main.js's animation frame: recompute and redraw when open and new samples came. */
  function frame(now) {
    if (panel.hidden) return;
    const cols = state.live || !state.frozen ? ring.views() : state.frozen.cols;
    if (!cols.k || !cols.s || cols.k.length < 3) return;
    const kNew = cols.k[cols.k.length - 1];
    if (!dirty && (kNew === lastK || now - lastAt < 1000 / ANALYSIS_HZ)) return;
    dirty = false;
    lastK = kNew;
    lastAt = now;
    const [i0, i1, clipped] = windowIndices(cols.k, me.windowS, state.ts, state.run);
    const b = band();
    // The time axis is the charts' clock k·Ts (cols.x): the trace's t is run time, which starts
    // again at 0 at every Start, so it is not monotonic across a start.
    const r = analyse({ ...cols, t: cols.x || cols.t }, i0, i1, {
      ts: state.ts, layer: b.half || 0, gamma: adaptationRate(),
    });
    me.last = { ...r, window_s: me.windowS, band_label: b.label, k_from: cols.k[i0], clipped };
    draw(r, b);
    showStep(cols);
    me.draws += 1;
  }

  /** Step metrics of theta for the newest step of ref in the ring (a step or square reference). */
  function showStep(cols) {
    const n = cols.t.length;
    const st = cols.ref && cols.theta ? findStep(cols.t, cols.ref, 0, n) : null;
    if (!st) {
      me.step = null;
      stepLine.hidden = true;
      return;
    }
    const m = stepMetrics(cols.t, cols.theta, st.j, n, st.rFinal, st.rInitial, st.tStep);
    me.step = { ...st, kFrom: cols.k[st.j], kTo: cols.k[n - 1], metrics: m };
    const f = (v, d, unit = "") =>
      Number.isFinite(v) ? `${v.toFixed(d)}${unit}` : v === Infinity ? "not yet" : "–";
    stepLine.hidden = false;
    stepLine.textContent =
      `step ${f(st.rInitial, 2, "°")} → ${f(st.rFinal, 2, "°")} at t = ${f(st.tStep, 2, " s")}: ` +
      `rise (10–90 %) ${f(m.rise_time_s, 3, " s")} · overshoot ${f(m.overshoot_pct, 1, " %")} · ` +
      `settling (2 %) ${f(m.settling_time_s, 3, " s")} · e_ss ${f(m.steady_state_error, 3, "°")} · ` +
      `peak ${f(m.peak, 2, "°")} at ${f(m.peak_time_s, 3, " s")}`;
  }

  function draw(r, b) {
    const vl = b.half > 0 ? [{ x: -b.half, label: `−${b.half}` }, { x: b.half, label: `+${b.half}` }] : [];
    me.vlines = vl.map((l) => l.x);
    scatter(canvases.phaseE, {
      x: r.e, y: r.edot, title: "e against ė", xlabel: "e (deg)", ylabel: "ė (deg/s)", color: "#1f5fbf",
    });
    scatter(canvases.phaseS, {
      x: r.s, y: r.ds, title: `s_k against Δs_k = s_{k+1} − s_k${b.label ? ` · ${b.label}` : ""}`,
      xlabel: "s (deg)", ylabel: "Δs (deg)", color: "#7a3fb0", vlines: vl,
    });
    const vTitle = r.withP ? "V_k = s²/2 + p̃²/(2φ) (eq. 18)" : "V_k = s²/2";
    lines(canvases.V, {
      t: r.t, title: vTitle, ylabel: "V (deg²)", series: [{ y: r.V, color: "#1c7c3a", label: "V" }],
    });
    // ΔV split at |s_k| > Φ: outside the layer the proof says it is negative.
    const outside = r.dV.map((v, j) => (Math.abs(r.s[j]) > r.layer ? v : NaN));
    lines(canvases.dV, {
      t: r.t, title: "ΔV_k = V_{k+1} − V_k", ylabel: "ΔV (deg²)",
      series: [
        { y: r.dV, color: "#9aa3ad", label: "ΔV" },
        { y: outside, color: "#c0162b", label: "ΔV where |s| > Φ", dots: true },
      ],
    });
    const pct = Number.isFinite(r.fracDecreasing) ? `${(100 * r.fracDecreasing).toFixed(1)} %` : "–";
    const since = me.last && me.last.clipped
      ? ` · since the run's start (k=${me.last.k_from}, ${((r.k.length - 1) * r.ts).toFixed(2)} s)` : "";
    frac.textContent = `ΔV < 0 on ${pct} of ${r.outside} ticks with |s| > ${b.half}${since}`;
    frac.title = "Share of the ticks outside the band (|s_k| > Φ) on which V decreased (ΔV_k < 0)";
  }

  return me;
}
