// What the runs drawer's parts share: its limits, the pure helpers (decimation, overlay
// alignment, page joining, ± formatting) and the small DOM and text helpers.

import { lowerBound } from "../ring.js";

/** Runs listed in the drawer (newest first). */
export const LIST_LIMIT = 30;
/** Most samples of a past run kept for an overlay (10 min at 200 Hz); longer runs are decimated. */
export const OVERLAY_MAX_POINTS = 120_000;
/** Most samples of a run viewed on the charts (all trace columns). */
export const VIEW_MAX_POINTS = 60_000;
/** Rows per request to /api/runs/{id}/samples (the server allows up to 100,000). */
export const PAGE_ROWS = 50_000;
export const IDENTIFY_POLL_MS = 400;
export const RECORDING_REFRESH_MS = 2000;

/** Bounds of the identification fields when /openapi.json cannot be read (IdentifyRequest). */
export const IDENTIFY_BOUNDS = {
  duration_s: { min: 2, max: 600 },
  amplitude_v: { min: 0, max: 1, exclusiveMin: true },
};
export const IDENTIFY_LABELS = { duration_s: "Duration", amplitude_v: "Amplitude" };
/** The fields PUT /api/model takes (it refuses any other). */
export const MODEL_FIELDS = ["a", "b", "Ts", "source", "a_std", "b_std", "run_id"];
export const MODEL_NAMES = { fit: "fit", second_order: "second-order" };


/** Keep every step-th tick so that a run of `ticks` ticks gives at most `maxPoints` samples. */
export function decimationStep(ticks, maxPoints) {
  return Number.isFinite(ticks) && ticks > maxPoints ? Math.ceil(ticks / maxPoints) : 1;
}

/**
 * Align a past run to the samples on the charts by run-relative tick.
 *
 * The sample on screen at tick k is (k - anchorK) ticks into its run; it is given the past run's
 * value at the same number of ticks into the past run (`ov.rel` = k - k_first, ascending, every
 * `ov.step`-th tick), or NaN where the past run has no sample within one step (before its
 * start, after its end, across a gap in its recording). One merge walk: O(n + samples passed).
 *
 * @param {ArrayLike<number>} k ticks on screen, ascending
 * @param {number} anchorK tick at which the run on screen started
 * @param {{rel: ArrayLike<number>, step: number, theta: ArrayLike<number>, e: ArrayLike<number>}} ov
 * @param {Float64Array} outTheta written at 0..n-1
 * @param {Float64Array} outE written at 0..n-1
 * @param {number} [n] samples to align (default k.length)
 */
export function alignOverlay(k, anchorK, ov, outTheta, outE, n = k.length) {
  const rel = ov.rel;
  const m = rel.length;
  const step = ov.step || 1;
  let j = n > 0 ? lowerBound(rel, k[0] - anchorK) : 0;
  for (let i = 0; i < n; i++) {
    const r = k[i] - anchorK;
    while (j < m && rel[j] < r) j++;
    if (r >= 0 && j < m && rel[j] - r < step) {
      outTheta[i] = ov.theta[j];
      outE[i] = ov.e[j];
    } else {
      outTheta[i] = NaN;
      outE[i] = NaN;
    }
  }
}

/**
 * Concatenate pages of /api/runs/{id}/samples (column-wise, nulls for unknown) into
 * Float64Arrays, NaN for unknown.
 * @param {Array<Object<string, Array<number|null>>>} pages
 * @param {string[]} columns the columns wanted (k is always there)
 * @returns {Object<string, Float64Array>}
 */
export function joinPages(pages, columns) {
  const cols = ["k", ...columns.filter((c) => c !== "k")];
  const n = pages.reduce((s, p) => s + (Array.isArray(p.k) ? p.k.length : 0), 0);
  const out = {};
  for (const c of cols) {
    const dst = new Float64Array(n);
    let w = 0;
    for (const p of pages) {
      const src = p[c];
      const len = Array.isArray(p.k) ? p.k.length : 0;
      for (let i = 0; i < len; i++) {
        const v = src ? src[i] : null;
        dst[w++] = v === null || v === undefined ? NaN : v;
      }
    }
    out[c] = dst;
  }
  return out;
}

/** A value with its standard error, to the digits the error allows (2 significant digits). */
export function plusMinus(v, sd) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  if (typeof sd !== "number" || !Number.isFinite(sd) || sd <= 0) return fmtNum(v);
  const d = Math.min(10, Math.max(0, 1 - Math.floor(Math.log10(sd))));
  return `${v.toFixed(d)} ± ${sd.toFixed(d)}`;
}

export function fmtNum(v, sig = 5) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  return Number(v.toPrecision(sig)).toString();
}

export const fix = (v, d = 3) => (typeof v === "number" && Number.isFinite(v) ? v.toFixed(d) : "–");

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else e.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}

export function when(iso) {
  const d = new Date(iso);
  if (!(d.getTime() === d.getTime())) return "?";
  const pad = (x) => String(x).padStart(2, "0");
  const today = new Date();
  const time = `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
  if (d.toDateString() === today.toDateString()) return time;
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ${time}`;
}

/**
 * A recorded run's controller, e.g. "ASMC safe · NAME 0.5 · ...": its kind and its choices, then
 * every number it was recorded with (whatever the kind's fields are).
 */
export function controllerText(c) {
  if (!c || typeof c !== "object") return "";
  const skip = ["type", "k", "preset"];
  const entries = Object.entries(c).filter(([key, v]) => !skip.includes(key) && v !== null);
  const choices = entries.filter(([, v]) => typeof v === "string").map(([, v]) => v);
  const head = [String(c.type || "?").toUpperCase(), ...choices].join(" ");
  const parts = [head];
  for (const [key, v] of entries) if (typeof v === "number") parts.push(`${key} ${v}`);
  return parts.join(" · ");
}

export function referenceText(r) {
  if (!r || typeof r !== "object") return "";
  const kind = String(r.kind || "?").replace("_", " ");
  if (r.kind === "table" && Array.isArray(r.table)) {
    const n = r.table.length;
    return `table of ${n} points over ${fix(n ? r.table[n - 1][0] - r.table[0][0] : 0, 2)} s offset ${fix(r.offset_deg, 1)}°`;
  }
  return `${kind} ${fix(r.amplitude_deg, 1)}° ${fix(r.freq_hz, 2)} Hz offset ${fix(r.offset_deg, 1)}°`;
}

/** The controller's kind and choices, e.g. "ASMC safe". */
export const ctlName = (c) => controllerText(c).split(" · ")[0];

export const SEGMENT_HEADS = ["from–to (s)", "opened by", "RMSE °", "max|e| °"];

/** Event fields that are not worth a marker's text. */
export const SKIP_EVENT_KEYS = ["k", "t", "kind", "wall_time", "sent_at"];

export function endedText(run) {
  const ended = run.ended || "?";
  return run.incomplete ? `${ended}, incomplete` : ended;
}

export const $ = (id) => document.getElementById(id);

/** A run's events as chart markers on the loop's clock (k·ts): {k, t, kind, text}. */
export function chartEvents(events, ts, k0 = 0) {
  // k0: the run's first tick, for a run drawn on its own run time (k - k0)·Ts
  const out = [];
  for (const ev of events || []) {
    if (typeof ev.k !== "number") continue;
    const text = Object.entries(ev)
      .filter(([key, v]) => !SKIP_EVENT_KEYS.includes(key) && (v === null || typeof v !== "object"))
      .map(([key, v]) => `${key}=${v}`)
      .join(" ");
    const mark = { k: ev.k, t: (ev.k - k0) * ts, kind: ev.kind, text };
    if (ev.kind === "annotation") mark.note = String(ev.text ?? ""); // drawn beside its marker
    out.push(mark);
  }
  return out;
}
