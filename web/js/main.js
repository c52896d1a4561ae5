// The dashboard's wiring: state, ingest -> ring buffer, requestAnimationFrame -> charts, header,
// controls. Ingest (stream.js) and drawing (charts.js) meet only here, through the ring and a
// dirty flag: a WebSocket message never draws, a frame never parses.

import { initAnalysis } from "./analysis.js";
import { askInPage } from "./ask.js";
import { AuthError, api, request, setEstopPort, setToken, takeTokenFromUrl, wsUrl } from "./api.js";
import { ChartGroup } from "./charts.js";
import { initAnnotate } from "./annotate.js";
import { initControl } from "./control.js";
import { initCommission } from "./commission.js";
import { initControls } from "./controls.js";
import { initControllerPanel, isPaper } from "./ctlpanel.js";
import { initEstopKey } from "./estop.js";
import { initExperiment } from "./experiment.js";
import { initLayout } from "./layout.js";
import { LongTrace } from "./longtrace.js";
import { download, traceCsv } from "./csv.js";
import { initAlarms, initSafety, showCommandHealth, showLink } from "./header.js";
import { SinceStats, errorStats, runSpan } from "./metrics.js";
import { SampleRing, lowerBound } from "./ring.js";
import { RunSpans } from "./spans.js";
import { initRuns } from "./runs.js";
import { initScope } from "./scope.js";
import { Stream } from "./stream.js";

const RATE_HZ = 200;
const MAX_WINDOW_S = 60;
const RING_CAPACITY = MAX_WINDOW_S * RATE_HZ; // 12,000 samples per column
const STATUS_POLL_MS = 500; // the header's loop and command health, ~2 Hz
const METRICS_EVERY_MS = 250;
// Long windows (over the ring's 60 s): one min/max bucket per pixel column of the plotting area
// across the window (longtrace.js; LONG_BUCKETS until the charts have a size); the part older
// than the ring comes from the run's record.
const LONG_BUCKETS = 1000;

const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------- state
const ring = new SampleRing(RING_CAPACITY);
const since = new SinceStats();
// The ticks the loop drove (closed-loop runs): the charts draw r and e only there (spans.js).
const spans = new RunSpans();
const honestBuf = { ref: [], e: [] };
let spansDrawn = -1;
const state = {
  ts: 1 / RATE_HZ, // s per tick; replaced by the model Ts in /api/status
  windowS: 10,
  windowRun: false, // the window is the whole run in progress (windowS then follows it)
  live: true,
  frozen: null, // {cols, end, zoom} while paused
  dataDirty: false,
  viewDirty: true,
  syncing: false,
  pending: [],
  simulated: true,
  status: null,
  loadKg: 0,
  // The last run's ticks [from, to) (to null while it runs; from null: no run seen): the
  // toolbar's RMSE and max |e| cover these only, never a stopped loop's hold ticks.
  run: { from: null, to: null },
  // The tick of the newest run start or end the stream reported: a status answered after it
  // but taken before it (a poll in flight across a Start) must not undo it.
  runEventK: -Infinity,
  events: [], // {k, t, kind, text}
  gaps: 0,
  connected: false,
  controller: null, // the applied controller set, as the server reports it
  controllerPaper: false, // it runs the paper's law as printed (paper mode)
  // Benchmarks only: redraw on every animation frame, not just when samples arrived.
  redrawEveryFrame: false,
};

// Measurement for tests and benchmarks/bench_dashboard.py (read through window.__pam).
const stats = {
  rafTimes: [], // requestAnimationFrame timestamps (ms)
  draws: 0,
  drawMs: [], // time to redraw all charts (ms)
  latencies: [], // server sent_at -> drawn (ms), one per samples frame
  framesIn: 0,
  samplesIn: 0,
  pendingSent: [],
  reset() {
    this.rafTimes = [];
    this.draws = 0;
    this.drawMs = [];
    this.latencies = [];
    this.framesIn = 0;
    this.samplesIn = 0;
    this.pendingSent = [];
  },
};
const STATS_KEEP = 20000;
const keep = (arr, v) => {
  arr.push(v);
  if (arr.length > STATS_KEEP) arr.splice(0, arr.length - STATS_KEEP);
};

/**
 * The header takes two rows (body.hdr2, dashboard.css) where one would clip a group: below
 * 1200 px, or 1500 px on a real rig (its address and the rig link's figures are wider); 240 px
 * more with the control lock's group shown.
 */
function headerRows() {
  // The control lock's group (control.js), when shown, takes about 240 px more.
  const lock = document.getElementById("lock-box");
  const extra = lock && !lock.hidden ? 240 : 0;
  document.body.classList.toggle("hdr2", innerWidth < (state.simulated ? 1200 : 1500) + extra);
}
addEventListener("resize", headerRows);
headerRows();

// ---------------------------------------------------------------- charts
const charts = new ChartGroup({
  windowS: () => windowS(),
  live: () => state.live,
  frozenRange: () => (state.frozen ? frozenRange() : null),
  // A recorded run on the charts (runs.js) brings its own events.
  events: () => (state.frozen && state.frozen.events) || state.events,
  // The stretches where the loop was not driving (x in s), hatched; none on a recorded run.
  idle: (xmin, xmax) => {
    if (state.frozen && state.frozen.run) return [];
    const ts = state.ts;
    return spans.idle(Math.floor(xmin / ts), Math.ceil(xmax / ts)).map(([a, b]) => [a * ts, b * ts]);
  },
  band: () => bandInfo(),
  limits: () => ({ uMax: commandLimit() }),
  onZoom: (min, max) => {
    if (state.live) pause();
    state.frozen.zoom = [min, max];
    state.viewDirty = true;
  },
  onResetZoom: () => {
    if (!state.live && state.frozen) {
      state.frozen.zoom = null;
      state.viewDirty = true;
    }
  },
  onYRange: () => {
    state.viewDirty = true;
  },
  onDraw: () => {
    // Runs inside the last chart's draw: every frame ingested so far is now on the canvas.
    const now = Date.now();
    for (const sent of stats.pendingSent) keep(stats.latencies, now - sent);
    stats.pendingSent.length = 0;
  },
});

/**
 * The two chart overlays that read a controller setting: the band on the s chart and the command
 * limits on the u chart; and the ASMC's adaptation rate for the analysis panel's Lyapunov function.
 * These are the only controller field names the page uses; the form, its labels and checks come
 * from /api/controller/kinds (ctlpanel.js).
 */
const OVERLAY_FIELDS = { layer: "boundary_layer", switching: "k_sw", uMax: "u_max", adaptation: "phi" };

function commandLimit() {
  const c = state.controller;
  const m = c && c[OVERLAY_FIELDS.uMax];
  return typeof m === "number" && m > 0 ? m : 2.0;
}

/** The s chart's band: the law's boundary layer outside paper mode, else ±K_sw; else none. */
function bandInfo() {
  const c = state.controller;
  if (!c) return { half: 0, label: "" };
  const layer = c[OVERLAY_FIELDS.layer];
  if (!state.controllerPaper && typeof layer === "number" && layer > 0) {
    return { half: layer, label: `±Φ boundary layer ${layer}` };
  }
  const ksw = c[OVERLAY_FIELDS.switching];
  if (typeof ksw === "number" && ksw > 0) return { half: ksw, label: `±K_sw ${ksw}` };
  return { half: 0, label: "" };
}

/** The ASMC's adaptation rate φ for the analysis panel's Lyapunov function (eq. 18); else NaN. */
function adaptationRate() {
  const c = state.controller;
  const g = c && c.type === "asmc" ? c[OVERLAY_FIELDS.adaptation] : NaN;
  return typeof g === "number" && g > 0 ? g : NaN;
}

const analysis = initAnalysis({ ring, state, band: () => bandInfo(), adaptationRate });
const scope = initScope({ ring, state });

function frozenRange() {
  const f = state.frozen;
  return f.zoom || [f.end - windowS(), f.end];
}

// ---------------------------------------------------------------- ingest
function addEvent(k, kind, text, note) {
  // The same event can come twice: from /api/samples' history and from the stream.
  if (state.events.some((e) => e.k === k && e.kind === kind && e.text === text)) return;
  state.events.push(note === undefined ? { k, t: k * state.ts, kind, text } : { k, t: k * state.ts, kind, text, note });
  state.events.sort((a, b) => a.k - b.k);
  // Markers older than the ring are never shown again.
  const oldest = ring.length ? ring.views(ring.length).x[0] : -Infinity;
  while (state.events.length && state.events[0].t < oldest - 1) state.events.shift();
  if (kind !== "annotation") restartSince(k); // a note changes nothing: the figures go on
  state.viewDirty = true;
}

/** Restart the "since last change" figures at tick k, from the ring where it still has them. */
function restartSince(k) {
  since.restart(k);
  const v = ring.views();
  if (!v.e) return; // before the hello: the ring holds no e yet
  const [a, b] = runSpan(v.k, lowerBound(v.k, k), v.e.length, state.run);
  since.add(v.e, a, b);
}

/** A run started at tick k (running) or ended there; from the stream's run events and status. */
function setRunning(running, k) {
  if (running && (state.run.from === null || state.run.to !== null)) {
    state.run = { from: k, to: null };
  } else if (running && k < state.run.from) {
    state.run = { from: k, to: null }; // the history's start of the run the status found running
  } else if (!running && state.run.from !== null && state.run.to === null) {
    state.run = { from: state.run.from, to: k };
  }
}

function clearData() {
  ring.clear();
  spans.clear();
  state.events = [];
  since.restart(null);
  state.runEventK = -Infinity;
  if (state.run.to !== null) state.run = { from: null, to: null };
}

/**
 * Put one samples frame into the ring.
 * @param {object} m the frame (columns)
 * @param {number|null} sentAt server send stamp (epoch s) or null
 * @param {boolean} dedupe skip samples already held (backfill after a reconnect)
 */
function ingest(m, sentAt, dedupe) {
  const k = m.k;
  if (!Array.isArray(k) || k.length === 0) return;
  const n = k.length;
  let from = 0;
  const last = ring.lastK;
  if (dedupe) {
    while (from < n && k[from] <= last) from++;
    if (from === n) return;
  } else if (k[0] <= last) {
    // k went backwards: the loop was reset or the server restarted. Start the view afresh.
    clearData();
    state.events.push({ k: k[0], t: k[0] * state.ts, kind: "run", text: "reset" });
  }
  ring.pushColumns(m, from, n, { load_kg: state.loadKg });
  if (since.k === null || k[from] >= since.k) {
    const [a, b] = runSpan(k, from, n, state.run);
    since.add(m.e, a, b);
  }
  stats.framesIn += 1;
  stats.samplesIn += n - from;
  if (sentAt !== null && state.live) stats.pendingSent.push(sentAt * 1000);
  state.dataDirty = true;
}

async function backfill(helloK) {
  state.syncing = true;
  state.pending = [];
  if (typeof helloK === "number" && helloK < ring.lastK) clearData();
  try {
    const r = await api.samples(RING_CAPACITY);
    if (r.ok && r.data && Array.isArray(r.data.k)) {
      ingest(r.data, null, true);
      for (const ev of r.data.events || []) onEvent(ev, true);
    }
  } catch (err) {
    if (err instanceof AuthError) askToken();
  }
  for (const m of state.pending) ingest(m, m.sent_at ?? null, true);
  state.pending = [];
  state.syncing = false;
}

const stream = new Stream(() => wsUrl("/ws"), {
  hello: (status, columns) => {
    // The trace columns, in the server's order (pam_control.loop.TRACE_COLUMNS): the ring's.
    if (Array.isArray(columns) && ring.setColumns(columns)) {
      state.events = [];
      since.restart(null);
    }
    showStatus(status);
    backfill(status.k);
    refreshSettings();
    control.refresh(); // the lock may have changed hands while the stream was down
  },
  samples: (m) => {
    if (state.syncing) state.pending.push(m);
    else ingest(m, m.sent_at ?? null, false);
  },
  event: (ev) => onEvent(ev),
  gap: (m) => {
    // This client fell behind and the server dropped ticks from_k..to_k for it: mark where.
    state.gaps += 1;
    const k = typeof m.from_k === "number" ? m.from_k : ring.lastK;
    if (Number.isFinite(k)) {
      state.events.push({ k, t: k * state.ts, kind: "gap", text: `gap: ${m.dropped ?? "?"} ticks lost` });
    }
  },
  state: (s, attempt) => {
    state.connected = s === "connected";
    const el = $("conn-state");
    el.className = `pill conn-${s}`;
    el.textContent = s === "reconnecting" && attempt > 0 ? `reconnecting (${attempt})` : s;
  },
});

function describeEvent(ev) {
  const parts = [];
  for (const [key, v] of Object.entries(ev)) {
    if (["type", "k", "t", "kind", "sent_at", "wall_time"].includes(key)) continue;
    if (v !== null && typeof v === "object") continue;
    parts.push(`${key}=${v}`);
  }
  return parts.join(" ");
}

/** An event: a marker on every chart, and the panel and header follow the change. */
function onEvent(ev, fromHistory = false) {
  runs.onEvent(ev);
  scope.onEvent(ev, fromHistory);
  if (!fromHistory) experiment.onEvent(ev);
  if (!fromHistory) commission?.onEvent(ev);
  const k = typeof ev.k === "number" ? ev.k : ring.lastK;
  if (ev.kind === "run" && (ev.ends_run || ev.starts_run)) state.runEventK = Math.max(state.runEventK, k);
  if (ev.kind === "run" && ev.ends_run) {
    setRunning(false, k);
    spans.end(k);
  }
  if (ev.kind === "run" && ev.starts_run) {
    setRunning(true, k);
    spans.start(k, !ev.open_loop);
  }
  addEvent(k, ev.kind, describeEvent(ev), ev.kind === "annotation" ? String(ev.text ?? "") : undefined);
  control.onEvent(ev);
  if (fromHistory) return;
  if (ev.kind === "controller") {
    const c = ev.controller || ev.config || ev.settings;
    if (c && typeof c === "object" && "type" in c) ctl.setApplied(c);
    else refreshSettings();
    pollStatus(); // the preset's name and the signals' meaning come with the status
  } else if (ev.kind === "reference") {
    const r = ev.reference || ev.config;
    if (r && typeof r === "object" && "kind" in r) controls.setApplied("reference", r);
    else refreshSettings();
  } else if (ev.kind === "load") {
    const m = ev.mass_kg ?? ev.load_kg;
    if (typeof m === "number") setLoad(m);
  }
  if (ev.kind === "loop" && ev.alive === false) {
    // The loop process died: say so at once (the status poll brings the rest).
    const alarm = { source: "loop", reason: ev.reason, k: ev.k };
    showStatus({ loop: { alive: false, reason: ev.reason }, alarms: [alarm] });
  }
  if (["run", "alarm", "load", "safety", "loop"].includes(ev.kind)) pollStatus();
}

// ---------------------------------------------------------------- drawing (rAF only)
let lastMetrics = 0;

function viewCols() {
  // A past run's overlay columns (runs.js) join whatever is drawn.
  if (!state.live) return runs.withOverlay(state.frozen.drawCols || state.frozen.cols);
  if (windowS() > MAX_WINDOW_S) return longCols();
  // Hand uPlot only the window (plus a margin), not the whole 60 s ring.
  const n = Math.ceil(windowS() / state.ts) + 2;
  return runs.withOverlay(ring.views(n));
}

/** The samples held for the window (the ring's, never decimated): metrics, CSV, readouts. */
function heldCols() {
  if (!state.live) return runs.withOverlay(state.frozen.cols);
  const n = Math.ceil(Math.min(windowS(), MAX_WINDOW_S) / state.ts) + 2;
  return runs.withOverlay(ring.views(n));
}

// ---------------------------------------------------------------- long windows
/** The run tick the whole-run window starts at: the run in progress, else the ring's oldest. */
function runStartK() {
  if (history.source) return history.source.k_first + history.source.k_shift;
  if (state.run.from !== null && state.run.to === null) return state.run.from;
  return ring.length ? ring.views(ring.length).k[0] : 0;
}

/** The window now (s): the chosen one, or the whole run so far (at least 10 s). */
function windowS() {
  if (!state.windowRun) return state.windowS;
  const end = ring.length ? ring.lastK : 0;
  return Math.max(10, (end - runStartK() + 1) * state.ts);
}

// A long window's buckets (longtrace.js): the record's older part fetched once per set-up, every
// live sample folded in as it comes. `history` says what was asked and got (tests, benchmarks);
// `source` (benchmarks only, window.__pam.layout.historySource): take the older part from
// recorded run `run_id` instead, its ticks shifted by `k_shift`.
const long = new LongTrace();
const history = { n: 0, busy: false, source: null, runId: null, error: "", query: "", key: "" };

/** The columns the charts draw, as the ring holds them. */
function drawnColumns() {
  const out = new Set(["ref", "e"]);
  for (const spec of charts.specs) for (const s of spec.series) out.add(s.col);
  return [...out].filter((c) => ring.columns.includes(c));
}

async function currentRunId() {
  if (history.source) return history.source.run_id;
  const r = await request("GET", "/api/runs?limit=1");
  const run = r.ok && r.data && r.data.runs && r.data.runs[0];
  return run && run.recording ? run.id : null;
}

/** Fetch the record's buckets for ticks [kFrom, long.kJoin) on the long trace's grid. */
async function fetchHistory(kFrom) {
  const gen = long.gen;
  const B = long.B;
  const kTo = long.kJoin;
  history.n = 0;
  if (!(kTo > kFrom)) return;
  history.busy = true;
  try {
    const runId = await currentRunId();
    history.runId = runId;
    if (runId === null) {
      history.error = "no run being recorded: the window holds what this page has seen";
      return;
    }
    const shift = history.source ? history.source.k_shift : 0;
    // whole buckets on the grid (kTo is a multiple of B), none before kFrom
    const buckets = Math.min(10000, Math.floor((kTo - kFrom) / B));
    if (buckets < 1) return;
    const from = kTo - buckets * B;
    const cols = long.columns.join(",");
    history.query = `/api/runs/${runId}/envelope?columns=${cols}&buckets=${buckets}&k_from=${from - shift}&k_to=${kTo - shift}`;
    const t0 = performance.now();
    const r = await request("GET", history.query);
    if (history.fetchMs) history.fetchMs.push(performance.now() - t0); // benchmarks
    if (!r.ok) {
      history.error = r.message;
      return;
    }
    if (gen !== long.gen) return; // set up again meanwhile: this reply is for another grid
    long.setHistory(r.data, shift);
    history.n = 2 * r.data.k.length;
    history.env = r.data; // the last reply (tests)
    history.error = "";
    state.viewDirty = true;
  } catch (err) {
    history.error = String(err && err.message ? err.message : err);
  } finally {
    history.busy = false;
  }
}

/**
 * A long window's columns: a min/max bucket per pixel column across it (two points each), the part
 * before the ring from the record, the rest folded from the live samples; set up again when the
 * columns drawn change or the bucket width the window wants is off by more than 2x (a whole
 * run that has grown).
 */
function longCols() {
  const v = ring.views(ring.length);
  const n = v.k.length;
  if (!n) return v;
  const W = windowS();
  // one bucket per pixel column of the plotting area (LONG_BUCKETS before the charts are sized)
  // (uPlot's own plotting box, in canvas pixels: reading it forces no layout)
  const px = charts.charts.length ? charts.charts[0].bbox.width / (window.devicePixelRatio || 1) : 0;
  const B = Math.max(1, Math.round(W / state.ts / (px > 100 ? px : LONG_BUCKETS)));
  const cols = drawnColumns();
  const key = `${cols.join(",")}|${history.source ? history.source.run_id + ":" + history.source.k_shift : ""}`;
  if (!long.B || key !== history.key || B > 2 * long.B || 2 * B < long.B) {
    history.key = key;
    const kJoin = (Math.floor(v.k[0] / B) + 1) * B; // the first whole bucket in the ring
    long.setup(B, state.ts, cols, kJoin);
    fetchHistory(Math.max(runStartK(), Math.floor(ring.lastK - W / state.ts)));
  }
  long.fold(v);
  const out = long.view((ring.lastK + 1) * state.ts - W);
  out.bucketed = true; // drawn as the buckets they are (charts.js envelopePaths)
  return out;
}

/**
 * What the charts draw: the view's columns with r and e null (a gap) where the loop was not
 * driving -- stopped, safe state, open loop -- so neither is drawn as if tracked and the
 * autoscale sees only the tracked part. A recorded run is all run ticks: drawn as it is. The
 * data stay whole everywhere else (CSV, metrics, scope, analysis).
 */
function honest(cols) {
  if ((state.frozen && state.frozen.run) || !cols.k) return cols;
  const out = { ...cols };
  if (cols.ref) out.ref = spans.mask(cols.k, cols.ref, honestBuf.ref);
  if (cols.e) out.e = spans.mask(cols.k, cols.e, honestBuf.e);
  return out;
}

function frame(ts) {
  keep(stats.rafTimes, ts);
  if (spans.version !== spansDrawn) {
    if (ring.length) spans.prune(ring.views(ring.length).k[0]);
    spansDrawn = spans.version;
    state.viewDirty = true;
  }
  const redraw = state.redrawEveryFrame || state.viewDirty || (state.live && state.dataDirty);
  if (redraw) {
    const t0 = performance.now();
    state.dataDirty = false;
    state.viewDirty = false;
    charts.draw(honest(viewCols()), state.live ? null : frozenRange());
    stats.draws += 1;
    keep(stats.drawMs, performance.now() - t0);
  }
  if (ts - lastMetrics > METRICS_EVERY_MS) {
    lastMetrics = ts;
    showMetrics();
    if (charts.readouts) charts.showReadouts(state.live ? ring.views(400) : heldCols());
  }
  analysis.frame(ts);
  scope.frame(ts);
  requestAnimationFrame(frame);
}

const fmt = (v, d = 3) => (v === null || v === undefined || v !== v ? "–" : Number(v).toFixed(d));

function visibleSlice() {
  const cols = heldCols();
  const [xmin, xmax] = charts.xRange();
  const x = cols.x || cols.t;
  const i0 = lowerBound(x, xmin);
  const i1 = lowerBound(x, xmax + 1e-9);
  return { cols, i0, i1 };
}

function showMetrics() {
  $("m-since-k").textContent = since.k === null ? "start" : `k=${since.k}`;
  $("m-since-rmse").textContent = fmt(since.rmse);
  $("m-since-max").textContent = fmt(since.max);
  const { cols, i0, i1 } = visibleSlice();
  // A recorded run on the charts is all run ticks; the live view, only the last run's.
  const recorded = !!(state.frozen && state.frozen.run);
  const [a, b] = recorded ? [i0, i1] : cols.k ? runSpan(cols.k, i0, i1, state.run) : [i0, i0];
  const s = errorStats(cols.e, a, b);
  $("m-view-rmse").textContent = fmt(s.rmse);
  $("m-view-max").textContent = fmt(s.maxAbs);
}

// ---------------------------------------------------------------- view controls
function pause() {
  state.live = false;
  state.frozen = { cols: ring.snapshot(), end: ring.lastX, zoom: null };
  if (windowS() > MAX_WINDOW_S && ring.length) {
    // A long window freezes its buckets as drawn (the samples held stay for CSV and metrics).
    const v = longCols();
    const copy = { bucketed: true };
    for (const [c, a] of Object.entries(v)) if (a instanceof Float64Array) copy[c] = a.slice();
    state.frozen.drawCols = copy;
  }
  if (!(state.frozen.end === state.frozen.end)) state.frozen.end = state.windowS;
  stats.pendingSent.length = 0;
  state.viewDirty = true;
  const b = $("btn-pause");
  b.textContent = "Resume live";
  b.setAttribute("aria-pressed", "true");
  const v = $("view-state");
  v.textContent = "PAUSED";
  v.className = "view-state paused";
  runs.viewChanged();
}

function resume() {
  state.live = true;
  state.frozen = null;
  state.viewDirty = true;
  // The live controller's signals again (a recorded run's view named its own).
  const sig = state.status && state.status.controller_signals;
  if (sig) charts.setSignals(sig);
  const b = $("btn-pause");
  b.textContent = "Pause";
  b.setAttribute("aria-pressed", "false");
  const v = $("view-state");
  v.textContent = "LIVE";
  v.className = "view-state live";
  runs.viewChanged();
}

$("btn-pause").addEventListener("click", () => (state.live ? pause() : resume()));
/** Show `w` seconds, or the whole run ("run"). */
function setWindow(w) {
  state.windowRun = w === "run";
  if (!state.windowRun) state.windowS = Number(w);
  long.B = 0; // a long window sets up (and fetches its older part) at the next frame
  const sel = $("sel-window");
  if (![...sel.options].some((o) => o.value === String(w))) {
    sel.append(Object.assign(document.createElement("option"), { value: String(w), textContent: `${w} s` }));
  }
  sel.value = String(w);
  if (state.frozen) state.frozen.zoom = null;
  state.viewDirty = true;
}
$("sel-window").addEventListener("change", (e) => setWindow(e.target.value === "run" ? "run" : Number(e.target.value)));
$("btn-csv").addEventListener("click", () => {
  const { cols, i0, i1 } = visibleSlice();
  const text = traceCsv(cols, i0, i1, ring.columns);
  const k0 = i1 > i0 ? cols.k[i0] : 0;
  const k1 = i1 > i0 ? cols.k[i1 - 1] : 0;
  download(text, `pam-trace-k${k0}-k${k1}.csv`);
});

// ---------------------------------------------------------------- header
/** Plant name and whether it is simulated; /api/status has "plant" (name) and "simulated". */
function plantInfo(st) {
  const p = st.plant;
  const kind = typeof p === "string" ? p : (p && (p.kind || p.name)) || "?";
  const simulated = typeof st.simulated === "boolean" ? st.simulated : kind !== "udp";
  const link = st.link && typeof st.link === "object" ? st.link : {};
  const detail = link.rig || link.address || (st.settings && st.settings.rig) || "";
  return { kind, simulated, detail };
}

const pick = (obj, key) => {
  if (!obj) return undefined;
  if (key in obj) return obj[key];
  for (const sub of ["loop", "timing", "loop_timing"]) {
    if (obj[sub] && typeof obj[sub] === "object" && key in obj[sub]) return obj[sub][key];
  }
  return undefined;
};

function showStatus(st) {
  if (!st || typeof st !== "object") return;
  state.status = st;
  if (typeof st.running === "boolean" && typeof st.k === "number") {
    // The status is authoritative at the hello and after a missed event; the run's own start
    // tick comes with its event (the history's, at backfill), else from here.
    const was = state.run.from !== null && state.run.to === null;
    // A run in progress started at t_origin_k; a status taken before the newest run event the
    // stream brought is older news than that event.
    const from = st.running && typeof st.t_origin_k === "number" ? st.t_origin_k : st.k;
    if (st.running !== was && st.k >= state.runEventK) setRunning(st.running, from);
    // The run in progress started at t_origin_k (t = 0 there); a missed end ends it here.
    if (st.running && typeof st.t_origin_k === "number") spans.start(st.t_origin_k, !st.open_loop);
    else if (!st.running && spans.open) spans.end(st.k);
  }
  // The tick period the model (and so the loop) runs at; t = k Ts.
  if (st.model && typeof st.model.Ts === "number") state.ts = ring.ts = st.model.Ts;
  if ("plant" in st) {
    const p = plantInfo(st);
    state.simulated = p.simulated;
    charts.setSimulated(p.simulated);
    headerRows();
    const b = $("plant-badge");
    // Two lines: what it is, large; which one, small (a rig's address is long).
    const main = document.createElement("span");
    const sub = document.createElement("span");
    main.className = "badge-main";
    sub.className = "badge-sub";
    if (p.simulated) {
      b.className = "badge plant-sim";
      main.textContent = "SIMULATED";
      sub.textContent = String(p.kind).toUpperCase();
    } else {
      b.className = "badge plant-real";
      main.textContent = "REAL RIG";
      sub.textContent = p.detail || "";
    }
    b.replaceChildren(main, sub);
    const which = sub.textContent ? ` · ${sub.textContent}` : "";
    b.title = `Which plant the loop drives: ${main.textContent}${which}`;
  }
  if (st.controller && typeof st.controller === "object" && "type" in st.controller) {
    // The form follows the status only when it differs from what the page holds (the event
    // normally brought it already).
    const a = ctl.applied;
    const same = a && Object.keys(a).every((key) => a[key] === st.controller[key]);
    if (!same) ctl.setApplied(st.controller, { preset: st.preset });
  }
  if ("preset" in st) ctl.setPreset(st.preset);
  // (a recorded run on the charts keeps its own controller's signals: runSignals)
  const viewingRun = !!(state.frozen && state.frozen.run);
  if (st.controller_signals && !viewingRun && charts.setSignals(st.controller_signals)) state.viewDirty = true;
  if (st.command_health) showCommandHealth(st.command_health);
  // The rig link's state (or "simulated"); a partial status (a dead loop's) leaves it as it was.
  if ("plant" in st || "link" in st) showLink(st);
  if (st.safety) safety.show(st.safety);
  const rs = $("run-state");
  // The loop runs in its own process; /api/status (503) and the stream say when it is down.
  const loopDown = !!st.loop && typeof st.loop === "object" && st.loop.alive === false;
  rs.title = loopDown ? `control loop down: ${st.loop.reason || "?"} (POST /api/loop/restart)` : "";
  $("btn-loop-restart").hidden = !loopDown;
  if (loopDown) {
    rs.className = "pill run-safe";
    rs.textContent = "LOOP DOWN";
  } else if (st.safe_state || st.state === "safe") {
    rs.className = "pill run-safe";
    rs.textContent = "SAFE STATE";
  } else if (st.running) {
    rs.className = "pill run-running";
    rs.textContent = "RUNNING";
  } else if ("running" in st) {
    rs.className = "pill run-stopped";
    rs.textContent = "STOPPED";
  }
  $("h-period").textContent = fmt(pick(st, "period_ms"), 2);
  $("h-late99").textContent = fmt(pick(st, "lateness_p99_ms"), 2);
  const ov = pick(st, "overruns");
  $("h-overruns").textContent = ov === undefined ? "–" : String(ov);
  if (typeof st.k === "number") $("h-k").textContent = String(st.k);
  const alarms = Array.isArray(st.alarms) ? st.alarms : [];
  const al = $("alarms");
  if (alarms.length) {
    al.className = "alarms active";
    al.textContent = alarms
      .map((a) =>
        typeof a === "string"
          ? a
          : `${a.source ? a.source + ": " : ""}${a.reason || a.message || ""}${typeof a.k === "number" ? ` (k=${a.k})` : ""}`,
      )
      .join(" · ");
    al.title = al.textContent;
  } else {
    al.className = "alarms none";
    al.textContent = "none";
    al.title = "";
  }
  alarmsFull?.update();
  const lk = st.load_kg ?? (st.load && st.load.mass_kg);
  if (typeof lk === "number") setLoad(lk);
}

function setLoad(m) {
  state.loadKg = m;
  $("load-now").textContent = `${fmt(m, 2)} kg`;
}

let polling = false;
async function pollStatus() {
  // While the stream is down the server is too: the reconnecting stream brings a fresh hello.
  if (polling || !state.connected) return;
  polling = true;
  try {
    const r = await api.status();
    if (r.ok || (r.status === 503 && r.data && r.data.loop)) showStatus(r.data);
  } catch (err) {
    if (err instanceof AuthError) askToken();
  } finally {
    polling = false;
  }
}

// ---------------------------------------------------------------- controls
function askToken() {
  const dlg = $("dlg-token");
  if (dlg.open) return;
  stream.stop();
  // Not modal: a modal dialog would make the rest of the page, E-STOP with it, inert.
  dlg.show();
  $("token-input").focus();
}

$("form-token").addEventListener("submit", () => {
  setToken($("token-input").value.trim());
  location.reload();
});

const controls = initControls({
  onApplied: () => {},
  onRun: () => pollStatus(),
  onAuth: () => askToken(),
  beforeStart: () => ctl.confirmStart(),
});

const ctl = initControllerPanel({
  onApplied: (body, kind) => {
    state.controller = body;
    state.controllerPaper = isPaper(kind, body);
    // The kind's own description of its signals, until the status confirms it.
    if (kind && kind.signals && !(state.frozen && state.frozen.run)) charts.setSignals(kind.signals);
    state.viewDirty = true;
  },
  simulated: () => state.simulated,
  onAuth: () => askToken(),
});

const alarmsFull = initAlarms();
const safety = initSafety({ onAuth: () => askToken(), onChange: () => pollStatus() });

async function refreshSettings() {
  try {
    await Promise.all([controls.refresh(), ctl.refresh()]);
  } catch (err) {
    if (err instanceof AuthError) askToken();
  }
}

$("btn-estop").addEventListener("click", () => controls.run("estop"));
// Ctrl+Shift+S from anywhere on the page, whatever has the focus (estop.js).
initEstopKey(() => controls.run("estop"));

/** Where the loop runs; its e-stop port (used by E-STOP when there is one). */
async function refreshLoop() {
  const r = await api.loop();
  if (r.ok && r.data) {
    const port = r.data.estop_port;
    setEstopPort(port ? port.port : null, Boolean(port && port.tls));
  }
}

$("btn-loop-restart").addEventListener("click", async () => {
  // Asked in the page, not with window.confirm (which blocks the page, E-STOP included).
  const ok = await askInPage({
    title: "Restart the control loop",
    text: "Start a new control loop process? It starts in the safe state (valves at P0); only Start drives the valves again.",
    okText: "Restart loop",
  });
  if (!ok) return;
  const btn = $("btn-loop-restart");
  btn.disabled = true;
  try {
    const r = await api.restartLoop();
    const msg = $("run-msg");
    msg.textContent = r.ok ? "loop restarted (safe state)" : `restart: ${r.message}`;
    msg.classList.toggle("bad", !r.ok);
    await refreshLoop();
  } catch (err) {
    if (err instanceof AuthError) askToken();
  } finally {
    btn.disabled = false;
    pollStatus();
  }
});

const experiment = initExperiment({ onAuth: () => askToken() });
const control = initControl({ onAuth: () => askToken(), onLayout: () => headerRows() });
// Apply profile changes the sign setting, model and controller: the header and the controller
// panel follow through the normal status and settings refresh.
const commission = initCommission({
  onAuth: () => askToken(),
  onApplied: () => {
    pollStatus();
    refreshSettings();
  },
});

let kindsCache = null;
/**
 * A recorded run on the charts: its legends name s and p̂ as its own controller's kind defines
 * them (GET /api/controller/kinds `signals`), not the live controller's.
 */
async function runSignals(run) {
  const type = run && (run.controller_type || (run.controller && run.controller.type));
  if (!type) return;
  try {
    if (!kindsCache) {
      const r = await api.kinds();
      if (r.ok && r.data && Array.isArray(r.data.kinds)) kindsCache = r.data.kinds;
    }
  } catch (err) {
    if (err instanceof AuthError) askToken();
  }
  const kind = (kindsCache || []).find((x) => x.type === type);
  if (kind && kind.signals && state.frozen && state.frozen.run && charts.setSignals(kind.signals)) {
    state.viewDirty = true;
  }
}

const runs = initRuns({
  state,
  charts,
  runSignals,
  pause,
  onAuth: () => askToken(),
  columns: () => ring.columns,
});

const annotate = initAnnotate({ state, charts, onAuth: () => askToken() });

// Layouts of your own (layout.js): the charts, their signals and y ranges, the window, readouts.
const layout = initLayout({
  api: async (path, opts = {}) => {
    const r = await request(opts.method || "GET", path, opts.body);
    if (!r.ok) throw new Error(r.message);
    return r.data;
  },
  apply: (lay, specs) => {
    charts.setLayout(specs, lay.readouts);
    runs.viewChanged();
    setWindow(lay.window_s);
    state.viewDirty = true;
  },
});
layout.history = history;
layout.long = long;
/** Benchmarks only: draw recorded run `run_id` (its ticks shifted by k_shift) as a long window's older part. */
layout.historySource = (src) => {
  history.source = src;
  long.B = 0;
};

// ---------------------------------------------------------------- start
async function start() {
  takeTokenFromUrl();
  try {
    await Promise.all([controls.loadBounds(), ctl.load()]);
    // One status call up front: it shows the header at once and finds out about a token.
    const r = await api.status();
    if (r.ok) showStatus(r.data);
    await refreshLoop();
    control.refresh(); // who drives (the header's lock pill), not awaited
    layout.load(); // the signals the server lists, then the layout kept (not awaited)
  } catch (err) {
    if (err instanceof AuthError) {
      askToken();
      return;
    }
  }
  stream.start();
  setInterval(pollStatus, STATUS_POLL_MS);
  requestAnimationFrame(frame);
}

window.__pam = { ring, stats, state, charts, stream, since, spans, pause, resume, runs, ctl, safety, analysis, scope, experiment, commission, control, annotate, layout };
start();
