// The Bode view of a recorded run: the measured closed loop r→θ and plant u→θ beside the design
// model's plant, from GET /api/runs/{id}/frequency-response (pam_control.freqresp computes them
// on the server; the page only draws the reply). Magnitude and phase, log frequency axis, uPlot.
//
// Offered for a run that followed a chirp, and for an identification run (open loop: the plant
// only). The button sits in the run's details; the charts open in a panel over the charts column
// (as the analysis panel does), made when the button is pressed and dropped when it closes.

import uPlot from "../../vendor/uPlot.esm.js";
import { el, fix } from "./format.js";

/** The curves, in the reply's keys; the model is the plant's, on the plant's frequencies. */
export const BODE_SERIES = [
  { key: "closed_loop", label: "closed loop r→θ", stroke: "#1f5fbf", width: 1.5 },
  { key: "plant", label: "plant u→θ", stroke: "#c0162b", width: 1.5 },
  { key: "model", label: "model plant", stroke: "#2b2f36", width: 1.25, dash: [6, 4] },
];

/** True when the run can give a frequency response (what the server accepts). */
export function hasFrequencyResponse(run) {
  return !!run && ((run.reference && run.reference.kind === "chirp") || run.kind === "identify");
}

/** One column per series: the reply's values, or nulls where a curve is missing. */
export function bodeColumns(reply, field) {
  const f = reply.plant.freq_hz;
  const cols = [Float64Array.from(f)];
  for (const s of BODE_SERIES) {
    const c = reply[s.key];
    cols.push(c && Array.isArray(c[field]) ? c[field].map((v) => (v === null ? null : v)) : f.map(() => null));
  }
  return cols;
}

/** Ticks at 1, 2 and 5 of every decade inside [lo, hi] (a sweep rarely spans a whole decade). */
export function logSplits(_u, _axis, lo, hi) {
  const out = [];
  if (!(lo > 0 && hi > lo)) return out;
  for (let e = Math.floor(Math.log10(lo)); e <= Math.ceil(Math.log10(hi)); e++) {
    for (const m of [1, 2, 5]) {
      const v = Number((m * 10 ** e).toPrecision(3));
      if (v >= lo * (1 - 1e-9) && v <= hi * (1 + 1e-9)) out.push(v);
    }
  }
  return out;
}

function chart(box, title, unit, data) {
  const width = Math.max(240, box.clientWidth || 600);
  const height = Math.max(140, (box.clientHeight || 300) - 50); // less the title and the legend
  const opts = {
    title,
    width,
    height,
    // The measured band exactly (uPlot's log scale would widen it to whole decades).
    scales: { x: { time: false, distr: 3, log: 10, range: (_u, lo, hi) => [lo, hi] }, y: { auto: true } },
    series: [
      { label: "f (Hz)", value: (_u, v) => (v === null ? "–" : fix(v, 3)) },
      ...BODE_SERIES.map((s) => ({
        label: s.label,
        stroke: s.stroke,
        width: s.width,
        dash: s.dash,
        spanGaps: false,
        value: (_u, v) => (v === null ? "–" : `${fix(v, 2)} ${unit}`),
      })),
    ],
    axes: [
      { label: "f (Hz)", size: 30, labelSize: 14, splits: logSplits, filter: (_u, v) => v, values: (_u, v) => v.map((x) => String(x)) },
      { label: unit, size: 44, labelSize: 14 },
    ],
    legend: { live: true },
    cursor: { drag: { x: false, y: false } },
  };
  return new uPlot(opts, data, box);
}

/** The panel over the charts column (made once, kept in the page, hidden while closed). */
function panel() {
  let p = document.getElementById("bode");
  if (p) return p;
  p = el("section", { id: "bode", class: "bode-panel", "aria-labelledby": "h-bode" });
  const close = el("button", { type: "button", id: "btn-bode-close", text: "Close" });
  p.append(
    el(
      "div",
      { class: "bode-head" },
      el("h2", { id: "h-bode", text: "Frequency response" }),
      el("span", { id: "bode-info", class: "bode-info", role: "status" }),
      close,
    ),
    el("div", { id: "bode-plots", class: "bode-plots" }),
  );
  p.hidden = true;
  document.body.append(p);
  close.addEventListener("click", () => closePanel());
  return p;
}

let shown = null; // {runId, charts}

function closePanel() {
  if (shown) for (const u of shown.charts) u.destroy();
  shown = null;
  const p = document.getElementById("bode");
  if (p) {
    p.hidden = true;
    document.getElementById("bode-plots").replaceChildren();
  }
}

function summary(d) {
  const minCoh = (c) => (c && Array.isArray(c.coherence) ? Math.min(...c.coherence) : null);
  const parts = [
    `${d.plant.freq_hz.length} frequencies, ${fix(d.band_hz[0], 2)}–${fix(d.band_hz[1], 2)} Hz`,
    `${d.n} ticks`,
  ];
  const cl = minCoh(d.closed_loop);
  const pl = minCoh(d.plant);
  if (cl !== null) parts.push(`coherence ≥ ${fix(cl, 3)} (closed loop)`);
  if (pl !== null) parts.push(`≥ ${fix(pl, 3)} (plant)`);
  const from = (m) => (m.from === "run" ? "the run's" : "the server's now");
  parts.push(d.model ? `model: ${d.model.source || "?"} (${from(d.model)})` : "no model");
  return parts.join(" · ");
}

function draw(run, d) {
  const p = panel();
  closePanel();
  p.hidden = false;
  document.getElementById("h-bode").textContent = `Frequency response · run ${run.id} (${d.kind})`;
  document.getElementById("bode-info").textContent = summary(d);
  const plots = document.getElementById("bode-plots");
  const magBox = el("div", { class: "bode-chart", id: "bode-mag" });
  const phBox = el("div", { class: "bode-chart", id: "bode-phase" });
  plots.append(magBox, phBox);
  const charts = [
    chart(magBox, "Magnitude (closed loop °/°, plant and model °/V)", "dB", bodeColumns(d, "magnitude_db")),
    chart(phBox, "Phase (unwrapped)", "deg", bodeColumns(d, "phase_deg")),
  ];
  shown = { runId: run.id, charts };
  // For tests and scripts: what was drawn (the charts' own arrays) and the reply.
  if (window.__pam) window.__pam.bode = { runId: run.id, reply: d, charts };
}

/**
 * The Bode block of a run's details: a button that opens (and closes) the run's charts; null when
 * the run cannot give a frequency response.
 * @param {{call: (method: string, path: string) => Promise<any>}} drawer
 * @param {object} run GET /api/runs/{id}
 */
export function bodeBlock(drawer, run) {
  if (!hasFrequencyResponse(run)) return null;
  const btn = el("button", {
    type: "button",
    id: "btn-bode",
    title: "Measured frequency response of this run beside the model's (log frequency axis)",
    text: "Bode",
  });
  const msg = el("p", { class: "msg", id: "bode-msg", role: "status" });
  btn.addEventListener("click", async () => {
    if (shown && shown.runId === run.id) {
      closePanel();
      msg.textContent = "";
      return;
    }
    msg.textContent = "estimating…";
    msg.classList.remove("bad");
    const r = await drawer.call("GET", `/api/runs/${run.id}/frequency-response`);
    if (!r.ok) {
      msg.textContent = r.message || `HTTP ${r.status}`;
      msg.classList.add("bad");
      return;
    }
    draw(run, r.data);
    msg.textContent = summary(r.data);
  });
  return el("div", { class: "bode" }, el("div", { class: "btnrow" }, btn, msg));
}
