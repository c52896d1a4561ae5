// The runs drawer: recorded runs and what the page does with them -- their metrics
// (GET /api/runs, /api/runs/{id}), their trace CSV (/api/runs/{id}/samples.csv), a past run's
// θ and e overlaid on the charts, a recorded run viewed on the charts (paused) so that two runs
// can be compared, and an identification experiment (POST /api/identify) whose fitted model,
// with its ±, can be switched into the controller (PUT /api/model).
//
// Cost to the live drawing: none until an overlay is chosen. The past run's samples are loaded
// once (column-wise, /api/runs/{id}/samples, decimated by the server when the run is long) and
// aligned to the samples in view by run-relative tick: one merge walk per redraw over the
// window, into reused buffers; the dense-trace path builder (charts.js) then decimates for
// drawing, one min/max bar per pixel column. Importing this module does nothing by itself.

import { AuthError, getToken, request } from "./api.js";
import { boundsFromOpenApi, checkNumber } from "./bounds.js";
import { lowerBound } from "./ring.js";

/** Runs listed in the drawer (newest first). */
export const LIST_LIMIT = 30;
/** Most samples of a past run kept for an overlay (10 min at 200 Hz); longer runs are decimated. */
export const OVERLAY_MAX_POINTS = 120_000;
/** Most samples of a run viewed on the charts (all trace columns). */
export const VIEW_MAX_POINTS = 60_000;
/** Rows per request to /api/runs/{id}/samples (the server allows up to 100,000). */
const PAGE_ROWS = 50_000;
const IDENTIFY_POLL_MS = 400;
const RECORDING_REFRESH_MS = 2000;

/** Bounds of the identification fields when /openapi.json cannot be read (IdentifyRequest). */
const IDENTIFY_BOUNDS = {
  duration_s: { min: 2, max: 600 },
  amplitude_v: { min: 0, max: 1, exclusiveMin: true },
};
const IDENTIFY_LABELS = { duration_s: "Duration", amplitude_v: "Amplitude" };
/** The fields PUT /api/model takes (it refuses any other). */
const MODEL_FIELDS = ["a", "b", "Ts", "source", "a_std", "b_std", "run_id"];
const MODEL_NAMES = { fit: "fit", second_order: "second-order" };

const $ = (id) => document.getElementById(id);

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

function fmtNum(v, sig = 5) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  return Number(v.toPrecision(sig)).toString();
}

const fix = (v, d = 3) => (typeof v === "number" && Number.isFinite(v) ? v.toFixed(d) : "–");

function el(tag, attrs = {}, ...children) {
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

function when(iso) {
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
function controllerText(c) {
  if (!c || typeof c !== "object") return "";
  const skip = ["type", "k", "preset"];
  const entries = Object.entries(c).filter(([key, v]) => !skip.includes(key) && v !== null);
  const choices = entries.filter(([, v]) => typeof v === "string").map(([, v]) => v);
  const head = [String(c.type || "?").toUpperCase(), ...choices].join(" ");
  const parts = [head];
  for (const [key, v] of entries) if (typeof v === "number") parts.push(`${key} ${v}`);
  return parts.join(" · ");
}

function referenceText(r) {
  if (!r || typeof r !== "object") return "";
  const kind = String(r.kind || "?").replace("_", " ");
  return `${kind} ${fix(r.amplitude_deg, 1)}° ${fix(r.freq_hz, 2)} Hz offset ${fix(r.offset_deg, 1)}°`;
}

/** The controller's kind and choices, e.g. "ASMC safe". */
const ctlName = (c) => controllerText(c).split(" · ")[0];

const SEGMENT_HEADS = ["from–to (s)", "opened by", "RMSE °", "max|e| °"];

/** Event fields that are not worth a marker's text. */
const SKIP_EVENT_KEYS = ["k", "t", "kind", "wall_time", "sent_at"];

function endedText(run) {
  const ended = run.ended || "?";
  return run.incomplete ? `${ended}, incomplete` : ended;
}

/**
 * Wire the drawer.
 * @param {{
 *   state: object,
 *   charts: import("./charts.js").ChartGroup,
 *   pause: () => void,
 *   onAuth: () => void,
 *   columns: () => string[],
 * }} ctx `state` is the dashboard's (live, frozen, ts, viewDirty)
 */
export function initRuns(ctx) {
  const { state, charts } = ctx;
  const rs = {
    open: false,
    runs: [],
    detailId: null,
    overlay: null, // {id, run, rel, step, theta, e, version}
    version: 0,
    liveAnchorK: null, // tick at which the live run started
    identifyBounds: { ...IDENTIFY_BOUNDS },
    boundsLoaded: false,
    model: null,
    listTimer: null,
    identifyTimer: null,
    lastIdentify: null,
  };
  const live = { theta: new Float64Array(0), e: new Float64Array(0) };

  // ------------------------------------------------------------------ calls
  async function call(method, path, body) {
    try {
      return await request(method, path, body);
    } catch (err) {
      if (err instanceof AuthError) ctx.onAuth();
      return { ok: false, status: 401, data: null, fields: {}, message: "token required" };
    }
  }

  function setMsg(id, text, bad = false) {
    const m = $(id);
    if (!m) return;
    m.textContent = text;
    m.classList.toggle("bad", bad);
  }

  /** A run's samples, every `step`-th tick, in pages; columns as Float64Arrays. */
  async function loadSamples(id, columns, ticks, maxPoints) {
    const step = decimationStep(ticks, maxPoints);
    const pages = [];
    let offset = 0;
    while (offset !== null && offset !== undefined && pages.length < 100) {
      const q = `offset=${offset}&limit=${PAGE_ROWS}&step=${step}&columns=${columns.join(",")}`;
      const r = await call("GET", `/api/runs/${id}/samples?${q}`);
      if (!r.ok) throw new Error(r.message);
      pages.push(r.data);
      offset = r.data.next_offset;
    }
    return { cols: joinPages(pages, columns), step };
  }

  // ------------------------------------------------------------------ the list
  async function refresh() {
    const r = await call("GET", `/api/runs?limit=${LIST_LIMIT}`);
    if (!r.ok) {
      setMsg("runs-msg", `runs: ${r.message}`, true);
      return;
    }
    rs.runs = Array.isArray(r.data.runs) ? r.data.runs : [];
    const rec = rs.runs.find((x) => x.recording);
    if (rec && typeof rec.k_first === "number" && rs.liveAnchorK === null) rs.liveAnchorK = rec.k_first;
    const total = typeof r.data.total === "number" ? r.data.total : rs.runs.length;
    const more = total > rs.runs.length ? `, newest ${rs.runs.length} listed` : "";
    const plural = total === 1 ? "" : "s";
    setMsg("runs-msg", rs.runs.length ? `${total} run${plural} recorded${more}` : "no runs recorded yet: Start one");
    renderList();
    // A run being recorded grows: its ticks and metrics are fetched again every 2 s while shown.
    clearTimeout(rs.listTimer);
    if (rs.open && rs.runs.some((x) => x.recording)) rs.listTimer = setTimeout(refresh, RECORDING_REFRESH_MS);
  }

  function refreshSoon() {
    if (!rs.open) return;
    clearTimeout(rs.listTimer);
    rs.listTimer = setTimeout(refresh, 300);
  }

  function csvHref(id) {
    const t = getToken();
    // A link streams the file to disk (a fetch would hold an hour's run in memory); it cannot
    // carry a header, so a token goes in the query as for the WebSocket.
    return `/api/runs/${id}/samples.csv${t ? `?token=${encodeURIComponent(t)}` : ""}`;
  }

  function renderList() {
    const ul = $("runs-list");
    // The list is rebuilt: keep the keyboard focus on the same control.
    const active = document.activeElement;
    const focused = active && ul.contains(active) ? active.getAttribute("aria-label") : null;
    ul.replaceChildren();
    for (const run of rs.runs) {
      const id = run.id;
      const isId = run.kind === "identify";
      const line1 = el(
        "div",
        { class: "run-l1" },
        el("b", { text: `#${id}` }),
        ` ${run.kind || "?"} · ${run.plant || "?"} · ${isId ? "open loop" : ctlName(run.controller)}`,
        el("span", { class: `run-ended ended-${run.recording ? "recording" : run.ended}`, text: endedText(run) }),
      );
      const dur = typeof run.duration_s === "number" ? `${run.duration_s.toFixed(2)} s` : "–";
      const metrics = isId
        ? "excitation, no reference"
        : `RMSE ${fix(run.rmse_deg)}° · max|e| ${fix(run.max_abs_e_deg)}°`;
      const title = `started ${run.started_at}, ${run.ticks ?? "?"} ticks`;
      const line2 = el(
        "div",
        { class: "run-l2", title },
        `${when(run.started_at)} · ${dur} · `,
        el("span", { class: "run-metrics", text: metrics }),
      );
      const isOv = rs.overlay && rs.overlay.id === id;
      const isShown = !!(state.frozen && state.frozen.run && state.frozen.run.id === id);
      const actions = el(
        "div",
        { class: "run-actions" },
        button("Details", `Show details of run ${id}`, () => showDetail(id), rs.detailId === id),
        button("View", `View run ${id} on the charts`, () => viewRun(id), isShown),
        button("Overlay", `Overlay run ${id} on the charts`, () => toggleOverlay(id), !!isOv),
        el("a", {
          class: "run-csv",
          href: csvHref(id),
          download: `run-${id}.csv`,
          "aria-label": `Download CSV of run ${id}`,
          text: "Download CSV",
        }),
      );
      ul.append(el("li", { class: "run-row", "data-run": id }, line1, line2, actions));
    }
    if (focused) {
      const labelled = Array.from(ul.querySelectorAll("[aria-label]"));
      const again = labelled.find((x) => x.getAttribute("aria-label") === focused);
      if (again) again.focus();
    }
  }

  /** A toggle-like row button: its visible text is the action, its name says which run. */
  function button(text, label, onClick, pressed) {
    const b = el("button", { type: "button", "aria-label": label, title: label, text });
    b.setAttribute("aria-pressed", String(pressed));
    b.addEventListener("click", onClick);
    return b;
  }

  // ------------------------------------------------------------------ details
  async function showDetail(id) {
    const box = $("run-detail");
    if (rs.detailId === id && !box.hidden) {
      rs.detailId = null;
      box.hidden = true;
      renderList();
      return;
    }
    rs.detailId = id;
    const r = await call("GET", `/api/runs/${id}`);
    if (!r.ok) {
      setMsg("runs-msg", `run ${id}: ${r.message}`, true);
      return;
    }
    renderDetail(r.data);
    box.hidden = false;
    renderList();
  }

  function renderDetail(run) {
    $("h-run-detail").textContent = `Run ${run.id} · ${run.kind} · ${endedText(run)}`;
    const body = $("run-detail-body");
    body.replaceChildren();
    const lines = [
      `${when(run.started_at)} · ${fix(run.duration_s, 2)} s · ${run.ticks ?? "?"} ticks ` +
        `(k ${run.k_first ?? "?"}–${run.k_last ?? "?"})`,
    ];
    if (run.kind !== "identify") lines.push(controllerText(run.controller), referenceText(run.reference));
    const model = run.model || (run.settings && run.settings.model);
    const nEvents = run.events_total ?? (run.events || []).length;
    lines.push(`model ${model ? model.source || "?" : "?"} · load ${fix(run.load_kg, 2)} kg · ${nEvents} events`);
    if (run.incomplete) {
      lines.push(`incomplete: ${run.incomplete_reason || "?"} (${run.samples_dropped || 0} samples lost)`);
    }
    for (const t of lines) if (t) body.append(el("p", { class: "detail-line", text: t }));
    const segs = Array.isArray(run.segments) ? run.segments : [];
    if (segs.length && run.kind !== "identify") {
      const table = el("table", { class: "seg-table" });
      table.append(el("caption", { text: "Per segment between events" }));
      table.append(
        el(
          "thead",
          {},
          el("tr", {}, ...SEGMENT_HEADS.map((h) => el("th", { scope: "col", text: h }))),
        ),
      );
      const tb = el("tbody");
      for (const s of segs) {
        tb.append(
          el(
            "tr",
            {},
            el("td", { text: `${fix(s.start_s, 2)}–${fix(s.stop_s, 2)}` }),
            el("td", { text: (s.opened_by || []).join(", ") }),
            el("td", { text: fix(s.rmse_deg) }),
            el("td", { text: fix(s.max_abs_e_deg) }),
          ),
        );
      }
      table.append(tb);
      body.append(table);
    }
    const summary = run.summary || {};
    if (summary.identify) {
      body.append(renderFit({ fit: summary.identify, models: summary.models || [] }, "detail"));
    }
  }

  // ------------------------------------------------------------------ overlay
  async function toggleOverlay(id) {
    if (rs.overlay && rs.overlay.id === id) {
      clearOverlay();
      return;
    }
    const run = rs.runs.find((x) => x.id === id) || { id };
    setMsg("runs-msg", `loading run ${id}…`);
    let loaded;
    try {
      loaded = await loadSamples(id, ["theta", "e"], run.ticks, OVERLAY_MAX_POINTS);
    } catch (err) {
      setMsg("runs-msg", `run ${id}: ${err.message}`, true);
      return;
    }
    const { cols, step } = loaded;
    const k0 = typeof run.k_first === "number" ? run.k_first : cols.k.length ? cols.k[0] : 0;
    const rel = new Float64Array(cols.k.length);
    for (let i = 0; i < rel.length; i++) rel[i] = cols.k[i] - k0;
    rs.version += 1;
    rs.overlay = { id, run, rel, step, theta: cols.theta, e: cols.e, version: rs.version };
    charts.setOverlay({ label: `run ${id}` });
    state.viewDirty = true;
    setMsg("runs-msg", `run ${id}: ${rel.length} samples loaded${step > 1 ? ` (every ${step}th tick)` : ""}`);
    renderList();
    renderView();
  }

  function clearOverlay() {
    rs.overlay = null;
    rs.version += 1;
    charts.setOverlay(null);
    state.viewDirty = true;
    renderList();
    renderView();
  }

  /** The tick the runs on screen are aligned at: the viewed run's start, or the live run's. */
  function anchorFor(cols) {
    const f = state.frozen;
    if (f && f.run && cols === f.cols) return f.run.k_first;
    return rs.liveAnchorK;
  }

  /**
   * Add the overlay columns (ov_theta, ov_e) to the columns about to be drawn; called by
   * main.js for every redraw. Live columns are aligned into reused buffers; a frozen view's
   * once per overlay (they do not change while it is frozen).
   * @param {Object<string, ArrayLike<number>>} cols
   */
  function withOverlay(cols) {
    const ov = rs.overlay;
    if (!ov || !cols.k) return cols;
    const anchor = anchorFor(cols);
    if (typeof anchor !== "number") return cols;
    const n = cols.k.length;
    const frozen = state.frozen && cols === state.frozen.cols;
    if (frozen) {
      const tag = `${ov.version}@${anchor}`;
      if (cols._ovTag !== tag) {
        cols.ov_theta = new Float64Array(n);
        cols.ov_e = new Float64Array(n);
        alignOverlay(cols.k, anchor, ov, cols.ov_theta, cols.ov_e, n);
        cols._ovTag = tag;
      }
      return cols;
    }
    if (live.theta.length < n) {
      live.theta = new Float64Array(n);
      live.e = new Float64Array(n);
    }
    alignOverlay(cols.k, anchor, ov, live.theta, live.e, n);
    cols.ov_theta = live.theta.subarray(0, n);
    cols.ov_e = live.e.subarray(0, n);
    return cols;
  }

  // ------------------------------------------------------------------ a run on the charts
  async function viewRun(id) {
    const run = rs.runs.find((x) => x.id === id) || { id };
    setMsg("runs-msg", `loading run ${id}…`);
    const columns = ctx.columns().filter((c) => c !== "k");
    let loaded;
    let detail;
    try {
      const [l, d] = await Promise.all([
        loadSamples(id, columns, run.ticks, VIEW_MAX_POINTS),
        call("GET", `/api/runs/${id}`),
      ]);
      loaded = l;
      detail = d.ok ? d.data : run;
    } catch (err) {
      setMsg("runs-msg", `run ${id}: ${err.message}`, true);
      return;
    }
    const { cols, step } = loaded;
    const n = cols.k.length;
    if (!n) {
      setMsg("runs-msg", `run ${id} holds no samples`, true);
      return;
    }
    const ts = typeof detail.Ts === "number" ? detail.Ts : state.ts;
    // On the charts' axis, the loop's clock k·Ts, as the live view (the run's t is run time).
    cols.x = Float64Array.from(cols.k, (k) => k * ts);
    const events = [];
    for (const ev of detail.events || []) {
      if (typeof ev.k !== "number") continue;
      const text = Object.entries(ev)
        .filter(([key, v]) => !SKIP_EVENT_KEYS.includes(key) && (v === null || typeof v !== "object"))
        .map(([key, v]) => `${key}=${v}`)
        .join(" ");
      events.push({ k: ev.k, t: ev.k * ts, kind: ev.kind, text });
    }
    if (state.live) ctx.pause();
    const t0 = cols.x[0];
    const t1 = cols.x[n - 1];
    const k0 = typeof detail.k_first === "number" ? detail.k_first : cols.k[0];
    // Frozen like a pause, with the whole run in view and its own events as markers.
    const zoom = [t0, t1 > t0 ? t1 : t0 + 1];
    state.frozen = { cols, end: t1, zoom, events, run: { id, k_first: k0, step } };
    state.viewDirty = true;
    const v = $("view-state");
    v.textContent = `RUN ${id}`;
    v.className = "view-state paused";
    const every = step > 1 ? ` (every ${step}th tick)` : "";
    setMsg("runs-msg", `run ${id} on the charts${every}; Resume live returns`);
    renderList();
    renderView();
  }

  /** What the charts show, and the overlay, in words. */
  function renderView() {
    const f = state.frozen;
    const shown = f && f.run ? runById(f.run.id) : null;
    const figures = (r) => (r ? ` (RMSE ${fix(r.rmse_deg)}°, max|e| ${fix(r.max_abs_e_deg)}°)` : "");
    let text = f && f.run ? `Charts: run ${f.run.id}${figures(shown)}` : `Charts: ${state.live ? "live" : "paused"}`;
    const ov = rs.overlay;
    if (ov) {
      const r = runById(ov.id) || ov.run;
      text += ` · overlay: run ${ov.id} θ, e${figures(r)}`;
      if (!(f && f.run) && rs.liveAnchorK === null) text += ", shown from the next Start";
      else text += ", aligned at run start";
    } else {
      text += " · no overlay";
    }
    $("runs-view-text").textContent = text;
    $("btn-overlay-clear").hidden = !ov;
  }

  const runById = (id) => rs.runs.find((x) => x.id === id) || null;

  // ------------------------------------------------------------------ identification
  async function loadIdentifyBounds() {
    if (rs.boundsLoaded) return;
    rs.boundsLoaded = true;
    const r = await call("GET", "/openapi.json");
    if (!r.ok || !r.data) return;
    const b = boundsFromOpenApi(r.data, "/api/identify", "post", ["duration_s", "amplitude_v"]);
    if (!b) return;
    for (const f of ["duration_s", "amplitude_v"]) {
      if (b[f] && (typeof b[f].min === "number" || typeof b[f].max === "number")) rs.identifyBounds[f] = b[f];
      const inp = $(`ident-${f}`);
      const bf = rs.identifyBounds[f];
      if (typeof bf.min === "number") inp.min = String(bf.min);
      if (typeof bf.max === "number") inp.max = String(bf.max);
    }
  }

  function identifyBody() {
    const body = { excitation: $("ident-excitation").value, wait: false };
    let ok = true;
    for (const f of ["duration_s", "amplitude_v"]) {
      const { value, error } = checkNumber(IDENTIFY_LABELS[f], $(`ident-${f}`).value, rs.identifyBounds[f]);
      fieldError(f, error);
      if (error) ok = false;
      else body[f] = value;
    }
    return ok ? body : null;
  }

  function fieldError(f, text) {
    $(`err-ident-${f}`).textContent = text || "";
    const inp = $(`ident-${f}`);
    if (text) inp.setAttribute("aria-invalid", "true");
    else inp.removeAttribute("aria-invalid");
  }

  async function startIdentify() {
    for (const f of ["duration_s", "amplitude_v"]) fieldError(f, "");
    const body = identifyBody();
    if (!body) {
      setMsg("ident-msg", "not sent: fix the marked fields", true);
      return;
    }
    $("btn-identify").disabled = true;
    const r = await call("POST", "/api/identify", body);
    if (!r.ok) {
      $("btn-identify").disabled = false;
      for (const [f, m] of Object.entries(r.fields)) if (f in IDENTIFY_LABELS) fieldError(f, m);
      // The server's own words: e.g. "a run is in progress: stop it before identifying".
      setMsg("ident-msg", r.message, true);
      return;
    }
    onIdentify(r.data);
  }

  function onIdentify(job) {
    rs.lastIdentify = job;
    clearTimeout(rs.identifyTimer);
    if (!job || job.state === "running") {
      const n = job && job.n;
      const exc = job?.request?.excitation ?? "excitation";
      const what = n ? `${n} ticks (${fix(n * state.ts, 1)} s) of ${exc}` : "running";
      setMsg("ident-msg", `identifying: ${what} from k=${job?.k_start ?? "?"}…`);
      $("btn-identify").disabled = true;
      rs.identifyTimer = setTimeout(() => pollIdentify(), IDENTIFY_POLL_MS);
      return;
    }
    $("btn-identify").disabled = false;
    if (job.state === "failed") {
      setMsg("ident-msg", `identification failed: ${job.error || "?"}`, true);
    } else if (job.state === "done" && job.result) {
      const res = job.result;
      const rec = res.recommended
        ? `recommended: ${MODEL_NAMES[res.recommended] || res.recommended}`
        : "no model passes the checks";
      setMsg("ident-msg", `done: run ${res.run_id ?? "?"} · fit ${fix(res.fit?.fit_percent, 1)} % · ${rec}`);
      const box = $("ident-result");
      box.replaceChildren(renderFit(res, "ident"));
      refreshSoon();
    }
  }

  async function pollIdentify(quiet = false) {
    const r = await call("GET", "/api/identify");
    if (quiet && (!r.ok || !r.data || r.data.state === "idle")) return;
    if (!r.ok) {
      setMsg("ident-msg", `identify: ${r.message}`, true);
      $("btn-identify").disabled = false;
      return;
    }
    onIdentify(r.data);
  }

  /** The fit with its ±, and each model it offers the law with a button to switch to it. */
  function renderFit(res, where) {
    const fit = res.fit || {};
    const box = el("div", { class: "fit", "data-where": where });
    box.append(
      el(
        "p",
        { class: "fit-line" },
        `fit ${fix(fit.fit_percent, 1)} % · K ${plusMinus(fit.K, fit.K_std)} deg/V · ` +
          `ωn ${plusMinus(fit.wn, fit.wn_std)} rad/s · ζ ${plusMinus(fit.zeta, fit.zeta_std)}`,
      ),
    );
    for (const cand of res.models || []) {
      const m = cand.model || {};
      const a = m.a || [];
      const b = m.b || [];
      const as = m.a_std || [];
      const bs = m.b_std || [];
      const name = MODEL_NAMES[cand.name] || cand.name;
      const msgEl = el("p", { class: "msg model-msg", role: "status", "aria-live": "polite" });
      let verdict = cand.valid ? "passes the checks" : "refused by the checks";
      if (cand.valid && res.recommended === cand.name) verdict += " · recommended";
      const btn = el("button", {
        type: "button",
        class: "btn-use-model",
        title: "Switch the controller to this model (PUT /api/model)",
        text: `Use ${name} model`,
      });
      btn.addEventListener("click", () => useModel(cand, msgEl));
      const notes = [...(cand.problems || []), ...(cand.warnings || [])];
      box.append(
        el(
          "div",
          { class: `cand ${cand.valid ? "ok" : "bad"}`, "data-model": cand.name },
          el("p", { class: "cand-head" }, el("b", { text: `${name} model` }), ` · ${verdict}`),
          el("p", { class: "coef", text: `a1 ${plusMinus(a[0], as[0])}  a2 ${plusMinus(a[1], as[1])}` }),
          el("p", { class: "coef", text: `b1 ${plusMinus(b[0], bs[0])}  b2 ${plusMinus(b[1], bs[1])} deg/V` }),
          notes.length ? el("p", { class: "cand-notes", text: notes.join(" · "), title: notes.join("\n") }) : null,
          btn,
          msgEl,
        ),
      );
    }
    return box;
  }

  async function useModel(cand, msgEl) {
    const m = cand.model || {};
    const body = {};
    for (const f of MODEL_FIELDS) if (m[f] !== null && m[f] !== undefined) body[f] = m[f];
    const r = await call("PUT", "/api/model", body);
    msgEl.classList.toggle("bad", !r.ok);
    if (!r.ok) {
      // The server's refusal, word for word (it names the field and why).
      msgEl.textContent = r.message;
      return;
    }
    // Its warnings are already on the line above the button; the tooltip repeats them.
    msgEl.textContent = `the controller uses it from k=${r.data.k}`;
    msgEl.title = Array.isArray(r.data.warnings) ? r.data.warnings.join("\n") : "";
    showModel(r.data.model);
  }

  async function refreshModel() {
    const r = await call("GET", "/api/model");
    if (r.ok) showModel(r.data);
  }

  function showModel(m) {
    if (!m || typeof m !== "object") return;
    rs.model = m;
    const bs = m.b_std || [];
    $("model-now").textContent =
      `${m.source || "?"} · K ${fmtNum(m.K, 4)} · ωn ${fmtNum(m.wn, 4)} · ζ ${fmtNum(m.zeta, 4)} · ` +
      `b1 ${plusMinus((m.b || [])[0], bs[0])}`;
  }

  // ------------------------------------------------------------------ drawer
  function setOpen(open) {
    rs.open = open;
    const drawer = $("runs-drawer");
    drawer.hidden = !open;
    const btn = $("btn-runs");
    btn.setAttribute("aria-expanded", String(open));
    // The drawer covers the control panel: keep the keyboard out of what cannot be seen.
    const panel = document.querySelector(".panel");
    if (panel) panel.inert = open;
    if (open) {
      refresh();
      refreshModel();
      loadIdentifyBounds();
      // An experiment started before this page was (re)opened: follow it, or show its result.
      if (!rs.lastIdentify) pollIdentify(true);
      renderView();
      $("btn-runs-refresh").focus();
    } else {
      clearTimeout(rs.listTimer);
      btn.focus();
    }
  }

  $("btn-runs").addEventListener("click", () => setOpen(true));
  $("btn-runs-close").addEventListener("click", () => setOpen(false));
  $("btn-runs-refresh").addEventListener("click", refresh);
  $("btn-overlay-clear").addEventListener("click", clearOverlay);
  document.addEventListener("keydown", (e) => {
    if (e.key === "Escape" && rs.open && !document.querySelector("dialog[open]")) setOpen(false);
  });
  $("form-identify").addEventListener("submit", (e) => {
    e.preventDefault();
    startIdentify();
  });

  /** Every event from the stream (and the back-filled history). */
  function onEvent(ev) {
    if (!ev || typeof ev !== "object") return;
    if (ev.kind === "run" && ev.action === "start" && typeof ev.k === "number") {
      if (rs.liveAnchorK === null || ev.k >= rs.liveAnchorK) rs.liveAnchorK = ev.k;
      if (rs.overlay) state.viewDirty = true;
    }
    if (ev.kind === "run" || (ev.kind === "identify" && ev.action === "done")) refreshSoon();
    if (ev.kind === "model" && rs.open) {
      if (ev.model && typeof ev.model === "object") refreshModel();
    }
    if (rs.open) renderView();
  }

  /** The view changed (pause / resume): the drawer's words follow. */
  function viewChanged() {
    if (rs.open) {
      renderView();
      renderList();
    }
  }

  return {
    onEvent,
    withOverlay,
    viewChanged,
    refresh,
    clearOverlay,
    get overlay() {
      return rs.overlay;
    },
    get liveAnchorK() {
      return rs.liveAnchorK;
    },
    get runs() {
      return rs.runs;
    },
    get open() {
      return rs.open;
    },
  };
}
