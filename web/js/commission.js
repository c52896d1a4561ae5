// The Commission panel (issue 21): the commissioning stages run through the live loop by the
// server's job (POST /api/commission), followed from the page. Start posts the form (window,
// command limit, the verification reference, profile name, save); the panel then asks
// GET /api/commission/{id} about twice a second and again on each stream event of kind
// `commission`, and lists the seven stages with their state, message, figures (every figure the
// stage carries, with its unit; the key ones first) and a chart of the stage's trace (θ and u over
// the stage's time, θ with the window's band). Cancel is POST .../cancel; the page's own E-STOP
// ends the job on the server (shown as `failed` with its message). At the end: the result, the
// fix text of a failed polarity stage shown prominently, and Apply profile (POST .../apply),
// enabled only for the job shown when it is `done` and ok. Opening the panel asks
// GET /api/commission/current (404: none yet), so it never offers a stale job's actions.
//
// Non-modal (show(), not showModal()): E-STOP stays in reach above it (dashboard.css). Elements'
// ids start with "cm-". window.__pam.commission (main.js) exposes `view`, `applied`, `open()`.

import uPlot from "../vendor/uPlot.esm.js";
import { authedRequest } from "./api.js";
import { wirePanelClose } from "./panel.js";
import { DEFAULT_BOUNDS, boundsFromOpenApi, checkNumber, describeBound } from "./bounds.js";

/** The stages, in order (the server's `stages_planned` replaces this when it comes). */
export const STAGES = ["link", "sensor", "polarity", "dead_time", "identification", "design", "verification"];

export const STAGE_TITLES = {
  link: "Link",
  sensor: "Sensor",
  polarity: "Polarity",
  dead_time: "Dead time",
  identification: "Identification",
  design: "Design",
  verification: "Verification",
};

/** The form's own bounds (the server's: POST /api/commission). */
export const FORM_BOUNDS = {
  window_deg: { min: 0.5, max: 45 },
  du_limit_v: { min: 0.01, max: 2 },
};
const FORM_LABELS = {
  window_deg: "Window ±",
  du_limit_v: "|u − bias| limit",
  amplitude_deg: "Verification amplitude",
  freq_hz: "Verification frequency",
  profile: "Profile",
};
const PROFILE_RE = /^[A-Za-z0-9][A-Za-z0-9_.-]{0,39}$/;

const POLL_MS = 500;

/**
 * The key figures of each stage, shown first (then every other figure the stage carries).
 * `path` is a figure's path in the stage's `figures` ("designed.rmse_deg"); `std` its ± and
 * `beside` a figure shown beside it (the preset's) when the stage has them.
 */
export const KEY_FIGURES = {
  link: [
    { path: "rate_hz", label: "rate" },
    { path: "loss_fraction", label: "loss" },
    { path: "jitter_ms", label: "jitter" },
    { path: "rtt_p50_ms", label: "round trip p50" },
    { path: "rtt_p99_ms", label: "round trip p99" },
  ],
  sensor: [
    { path: "noise_sigma_deg", label: "noise σ" },
    { path: "quant_step_deg", label: "quantisation step" },
    { path: "drift_deg_per_s", label: "drift" },
  ],
  polarity: [
    { path: "sign", label: "sign" },
    { path: "static_gain_deg_per_v", label: "gain" },
    { path: "bias_v", label: "bias" },
  ],
  dead_time: [
    { path: "dead_time_ms", label: "dead time" },
    { path: "dead_ticks", label: "dead time (ticks)" },
    { path: "static_gain_deg_per_v", label: "static gain" },
  ],
  identification: [
    { path: "K", label: "K", std: "K_std", unit: "deg/V" },
    { path: "wn", label: "ωn", std: "wn_std", unit: "rad/s" },
    { path: "zeta", label: "ζ", std: "zeta_std" },
    { path: "fit_percent", label: "fit" },
    { path: "sigma_deg", label: "residual σ" },
    { path: "delay_lag.delay_ms", label: "transport delay" },
    { path: "delay_lag.lag_ms", label: "lag" },
  ],
  design: [
    // the law's own fields are listed under "all figures" with their kind's units (no field
    // name of a controller is written into the page)
    { path: "controller.type", label: "law" },
    { path: "designed.rmse_deg", label: "predicted RMSE", beside: "preset.rmse_deg" },
  ],
  verification: [
    { path: "rmse_deg", label: "RMSE", beside: "preset.rmse_deg" },
    { path: "saturated_fraction", label: "saturated", beside: "preset.saturated_fraction" },
    { path: "mean_abs_du_v", label: "mean |Δu|", beside: "preset.mean_abs_du_v" },
    { path: "controller_used", label: "controller" },
  ],
};

/** Unit suffixes of figure names, longest first: [suffix, unit shown]. */
const UNIT_SUFFIXES = [
  ["_deg_per_s", "deg/s"],
  ["_deg_per_v", "deg/V"],
  ["_v_per_s", "V/s"],
  ["_rad_s", "rad/s"],
  ["_percent", "%"],
  ["_fraction", "%"],
  ["_deg", "deg"],
  ["_ms", "ms"],
  ["_hz", "Hz"],
  ["_v", "V"],
  ["_s", "s"],
];
/** Units of figures whose names carry none. */
const NAMED_UNITS = { Ts: "s", K: "deg/V", K_std: "deg/V", wn: "rad/s", wn_std: "rad/s", rate: "Hz" };

/**
 * A figure's unit from its name (the last part of its path): "noise_sigma_deg" → "deg",
 * "loss_fraction" → "%" (shown ×100), "dead_ticks" → "ticks"; "" when it has none.
 */
export function figureUnit(path, over = {}) {
  if (path in over) return over[path];
  const name = String(path).split(".").pop();
  if (name in NAMED_UNITS) return NAMED_UNITS[name];
  if (/_ticks$/.test(name) || name === "nk") return "ticks";
  for (const [suf, unit] of UNIT_SUFFIXES) if (name.endsWith(suf)) return unit;
  return "";
}

/** A number as shown: 4 significant digits, small ones in exponent form. */
export function fmtNumber(v) {
  if (typeof v !== "number") return String(v);
  if (!Number.isFinite(v)) return String(v);
  if (Number.isInteger(v) && Math.abs(v) < 1e6) return String(v);
  const a = Math.abs(v);
  if (a !== 0 && (a < 1e-3 || a >= 1e6)) return v.toExponential(2);
  return String(Number(v.toPrecision(4)));
}

/** A figure's value with its unit: fractions as %, lists joined, null as "–". */
export function fmtFigure(path, v, over = {}) {
  const unit = figureUnit(path, over);
  const one = (x) => {
    if (x === null || x === undefined) return "–";
    if (typeof x === "number" && String(path).endsWith("_fraction")) return fmtNumber(100 * x);
    if (typeof x === "number") return fmtNumber(x);
    if (typeof x === "boolean") return x ? "yes" : "no";
    return String(x);
  };
  if (Array.isArray(v)) {
    const shown = v.slice(0, 6).map(one).join(", ");
    const more = v.length > 6 ? `, … (${v.length} values)` : "";
    return `[${shown}${more}]${unit ? ` ${unit}` : ""}`;
  }
  if (v === null || v === undefined) return "–";
  return unit && typeof v === "number" ? `${one(v)} ${unit}` : one(v);
}

/** Every leaf of a figures object as [path, value] (objects flattened with "."). */
export function flattenFigures(obj, prefix = "") {
  const out = [];
  if (!obj || typeof obj !== "object") return out;
  for (const [k, v] of Object.entries(obj)) {
    const p = prefix ? `${prefix}.${k}` : k;
    if (v && typeof v === "object" && !Array.isArray(v)) out.push(...flattenFigures(v, p));
    else out.push([p, v]);
  }
  return out;
}

const at = (obj, path) => String(path).split(".").reduce((o, k) => (o && typeof o === "object" ? o[k] : undefined), obj);

function el(tag, props = {}, children = []) {
  const x = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (v === undefined || v === null) continue;
    if (k === "text") x.textContent = v;
    else if (k === "class") x.className = v;
    else if (k.startsWith("data-") || k.startsWith("aria-") || k === "role" || k === "for") x.setAttribute(k, v);
    else x[k] = v;
  }
  x.append(...children);
  return x;
}

function field(id, label, input, hint) {
  input.id = id;
  const err = el("span", { class: "err", id: `${id}-err`, "aria-live": "polite" });
  input.setAttribute("aria-describedby", err.id);
  const hintEl = el("span", { class: "cm-hint", id: `${id}-hint`, text: hint || "" });
  return el("div", { class: "field" }, [el("label", { for: id, text: label }), input, hintEl, err]);
}

function build() {
  const num = (value, step, title) => el("input", { type: "number", step, value, inputMode: "decimal", title });
  const window_ = num("10", "0.5", "θ stays within ± this of where the joint rests, until the loop is verified [0.5, 45] deg");
  const du = num("0.3", "0.01", "|u − bias| stays within this until the loop is verified [0.01, 2] V");
  const kind = el("select", { title: "The reference of the last verification (the operator's), as the Reference controls take it" });
  for (const [v, t] of [["pure_sine", "pure sine"], ["mixed_sine", "mixed sine"], ["step", "step"], ["square", "square"],
    ["triangle", "triangle"], ["chirp", "chirp"], ["constant", "constant"]]) kind.append(el("option", { value: v, text: t }));
  const amp = num("10", "1", "The verification reference's amplitude (deg)");
  const freq = num("0.25", "0.01", "The verification reference's frequency (Hz)");
  const profile = el("input", { type: "text", value: "rig", maxLength: 40,
    title: "The rig profile's name (1-40 characters: a letter or digit, then letters, digits, _ - .)" });
  const save = el("input", { type: "checkbox", checked: true, title: "Save the profile (and its controller as a user preset) when the rig is ready" });
  save.id = "cm-save";
  const start = el("button", { id: "cm-start", type: "submit", text: "Start commissioning", class: "cm-primary" });
  const cancel = el("button", { id: "cm-cancel", type: "button", text: "Cancel commissioning", disabled: true });
  const close = el("button", { id: "cm-close", type: "button", text: "Close" });
  const msg = el("p", { id: "cm-msg", class: "msg", role: "status", "aria-live": "polite" });
  const status = el("p", { id: "cm-status", class: "cm-status", role: "status", "aria-live": "polite", text: "no commissioning job yet" });
  const bar = el("progress", { id: "cm-progress", max: 1, value: 0 });
  const stages = el("ol", { id: "cm-stages", class: "cm-stages", "aria-label": "Commissioning stages" });
  const result = el("div", { id: "cm-result", class: "cm-result", role: "status", "aria-live": "polite", hidden: true });
  const fix = el("p", { id: "cm-fix", class: "cm-fix", role: "alert", hidden: true });
  const apply = el("button", { id: "cm-apply", type: "button", text: "Apply profile", disabled: true,
    title: "POST /api/commission/{id}/apply: the sign setting, model, controller and window of this job's result, on the live loop" });
  const applied = el("p", { id: "cm-applied", class: "msg", role: "status", "aria-live": "polite" });
  const form = el("form", { id: "cm-form", method: "dialog", noValidate: true }, [
    el("div", { class: "cm-head" }, [el("h2", { id: "cm-title", text: "Commission the rig" }), close]),
    el("p", { class: "cm-note", text: "The seven stages on the live loop (stop the run first). θ stays in the window and the " +
      "command near the holding one until the designed loop is verified." }),
    el("div", { class: "grid3 cm-fields" }, [
      field("cm-window_deg", "Window ± (deg)", window_, describeBound(FORM_BOUNDS.window_deg).replace(/^in /, "")),
      field("cm-du_limit_v", "|u − bias| limit (V)", du, describeBound(FORM_BOUNDS.du_limit_v).replace(/^in /, "")),
      field("cm-profile", "Profile", profile),
      field("cm-ref-kind", "Verification reference kind", kind),
      field("cm-ref-amplitude_deg", "Verification amplitude (deg)", amp),
      field("cm-ref-freq_hz", "Verification frequency (Hz)", freq),
    ]),
    el("label", { class: "cm-check", for: "cm-save" }, [save, " save the profile when ready"]),
    el("div", { class: "btnrow" }, [start, cancel]),
    msg,
  ]);
  const dlg = el("dialog", { id: "dlg-commission", class: "dlg-commission", "aria-labelledby": "cm-title" }, [
    form,
    status,
    bar,
    result,
    fix,
    el("div", { class: "btnrow" }, [apply]),
    applied,
    stages,
  ]);
  document.body.append(dlg);
  return { dlg, form, window_, du, kind, amp, freq, profile, save, start, cancel, close, msg, status, bar, stages,
    result, fix, apply, applied };
}

/** The θ/u chart of one stage's trace, with the window's band on θ. */
function stageChart(box, trace, win) {
  const t = Float64Array.from(trace.t);
  const th = trace.theta.map((v) => (v === null ? null : v));
  const u = trace.u.map((v) => (v === null ? null : v));
  const band = win && typeof win.center_deg === "number" && typeof win.half_width_deg === "number"
    ? [win.center_deg - win.half_width_deg, win.center_deg + win.half_width_deg] : null;
  const width = Math.max(220, Math.floor(box.clientWidth || 300));
  box.dataset.band = JSON.stringify(band);
  const opts = {
    width,
    height: 150,
    scales: {
      x: { time: false },
      deg: {
        auto: true,
        // the band stays in view when θ keeps well inside it
        range: (_u, lo, hi) => {
          const a = band ? Math.min(lo, band[0]) : lo;
          const b = band ? Math.max(hi, band[1]) : hi;
          return uPlot.rangeNum(a, b, 0.08, true);
        },
      },
      // a constant command (holding) gets a span of its own, not uPlot's 0..100
      V: {
        auto: true,
        range: (_u, lo, hi) => (hi - lo > 1e-6 ? uPlot.rangeNum(lo, hi, 0.1, true) : [lo - 0.1, hi + 0.1]),
      },
    },
    series: [
      { label: "t (s)", value: (_u, v) => (v === null ? "–" : v.toFixed(3)) },
      { label: "θ (deg)", scale: "deg", stroke: "#1f5fbf", width: 1.25, value: (_u, v) => (v === null ? "–" : v.toFixed(2)) },
      { label: "u (V)", scale: "V", stroke: "#1b1f24", width: 1, value: (_u, v) => (v === null ? "–" : v.toFixed(3)) },
    ],
    axes: [
      { size: 26, font: "10px system-ui, sans-serif" },
      { scale: "deg", label: "θ (deg)", size: 44, labelSize: 12, font: "10px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif" },
      { scale: "V", label: "u (V)", side: 1, size: 44, labelSize: 12, grid: { show: false }, font: "10px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif" },
    ],
    legend: { live: true },
    cursor: { drag: { x: false, y: false } },
    hooks: {
      drawClear: [
        (pl) => {
          if (!band) return;
          const c = pl.ctx;
          const { left, width: w } = pl.bbox;
          const y0 = pl.valToPos(band[1], "deg", true);
          const y1 = pl.valToPos(band[0], "deg", true);
          const yc = pl.valToPos(win.center_deg, "deg", true);
          c.save();
          c.fillStyle = "rgba(28, 124, 58, 0.08)";
          c.fillRect(left, y0, w, y1 - y0);
          c.strokeStyle = "rgba(28, 124, 58, 0.7)";
          c.lineWidth = uPlot.pxRatio;
          c.setLineDash([5 * uPlot.pxRatio, 4 * uPlot.pxRatio]);
          for (const y of [y0, y1]) {
            c.beginPath();
            c.moveTo(left, y);
            c.lineTo(left + w, y);
            c.stroke();
          }
          c.setLineDash([2 * uPlot.pxRatio, 3 * uPlot.pxRatio]);
          c.beginPath();
          c.moveTo(left, yc);
          c.lineTo(left + w, yc);
          c.stroke();
          c.restore();
        },
      ],
    },
  };
  const plot = new uPlot(opts, [t, th, u], box);
  plot.root.dataset.band = box.dataset.band; // the chart moves to a new box at each render
  return plot;
}

/**
 * The panel. `hooks.onAuth()` asks for a token; `hooks.onApplied(reply)` after Apply profile
 * (main.js refreshes the status and the settings, so the controller display follows).
 */
export function initCommission(hooks = {}) {
  const btn = document.getElementById("btn-commission");
  if (!btn) return null;
  const ui = build();
  const call = authedRequest(() => hooks.onAuth && hooks.onAuth());
  const refBounds = JSON.parse(JSON.stringify(DEFAULT_BOUNDS.reference));
  let boundsLoaded = false;
  // view: the job shown; charts: stage name -> uPlot of the job shown; applied: the last apply reply
  const me = { view: null, applied: null, polls: 0, renders: 0, kindUnits: null, charts: new Map(), chartJob: null, events: 0 };
  let timer = null;
  let polling = false;
  let defaultsFromPage = false;

  const setMsg = (t, bad = false) => {
    ui.msg.textContent = t;
    ui.msg.classList.toggle("bad", bad);
  };

  function setFieldError(id, text) {
    const inp = document.getElementById(id);
    const err = document.getElementById(`${id}-err`);
    if (err) err.textContent = text || "";
    if (inp) {
      if (text) inp.setAttribute("aria-invalid", "true");
      else inp.removeAttribute("aria-invalid");
    }
  }
  const FIELD_IDS = {
    window_deg: "cm-window_deg",
    du_limit_v: "cm-du_limit_v",
    profile: "cm-profile",
    kind: "cm-ref-kind",
    amplitude_deg: "cm-ref-amplitude_deg",
    freq_hz: "cm-ref-freq_hz",
  };
  const clearErrors = () => Object.values(FIELD_IDS).forEach((id) => setFieldError(id, ""));

  /** The POST body, checked in the page; null (errors shown beside their fields) if bad. */
  function collect() {
    clearErrors();
    let ok = true;
    const body = {};
    const check = (key, inp, bound, into = body) => {
      const { value, error } = checkNumber(FORM_LABELS[key], inp.value, bound);
      if (error) {
        setFieldError(inp.id, error);
        ok = false;
      } else into[key] = value;
    };
    check("window_deg", ui.window_, FORM_BOUNDS.window_deg);
    check("du_limit_v", ui.du, FORM_BOUNDS.du_limit_v);
    const ref = { kind: ui.kind.value };
    check("amplitude_deg", ui.amp, refBounds.amplitude_deg || {}, ref);
    check("freq_hz", ui.freq, refBounds.freq_hz || {}, ref);
    body.reference = ref;
    const name = ui.profile.value.trim();
    if (!PROFILE_RE.test(name)) {
      setFieldError(ui.profile.id, "Profile must be 1-40 characters: a letter or digit, then letters, digits, _ - .");
      ok = false;
    } else body.profile = name;
    body.save = ui.save.checked;
    return ok ? body : null;
  }

  async function loadBounds() {
    if (boundsLoaded) return;
    const r = await call("GET", "/openapi.json");
    if (!r.ok || !r.data) return;
    boundsLoaded = true;
    const b = boundsFromOpenApi(r.data, "/api/reference", "put", ["amplitude_deg", "freq_hz"]);
    if (b) for (const f of ["amplitude_deg", "freq_hz"]) if (b[f]) refBounds[f] = { ...b[f], nullable: false };
    for (const [inp, f] of [[ui.amp, "amplitude_deg"], [ui.freq, "freq_hz"]]) {
      const text = describeBound(refBounds[f]);
      inp.title += ` ${text}`;
      document.getElementById(`${inp.id}-hint`).textContent = text.replace(/^in /, "");
    }
  }

  /** The controller kinds' field units, once (GET /api/controller/kinds). */
  async function loadKinds() {
    if (me.kindUnits) return;
    const r = await call("GET", "/api/controller/kinds");
    if (!r.ok || !r.data || !Array.isArray(r.data.kinds)) return;
    me.kindUnits = {};
    for (const k of r.data.kinds) {
      me.kindUnits[k.type] = Object.fromEntries((k.fields || []).map((f) => [f.name, f.unit || ""]));
    }
  }

  /** The first time: the verification reference from the page's Reference form. */
  function defaultsFromReference() {
    if (defaultsFromPage) return;
    defaultsFromPage = true;
    const k = document.getElementById("ref-kind");
    const a = document.getElementById("ref-amplitude_deg");
    const f = document.getElementById("ref-freq_hz");
    if (k && [...ui.kind.options].some((o) => o.value === k.value)) ui.kind.value = k.value;
    if (a && a.value !== "") ui.amp.value = a.value;
    if (f && f.value !== "") ui.freq.value = f.value;
  }

  // ------------------------------------------------------------------ following the job
  const stop = () => {
    if (timer !== null) clearTimeout(timer);
    timer = null;
  };

  const schedule = () => {
    stop();
    if (me.view && me.view.state === "running" && ui.dlg.open) timer = setTimeout(poll, POLL_MS);
  };

  async function poll() {
    timer = null;
    const id = me.view && me.view.id;
    if (!id || polling) return;
    polling = true;
    let r;
    try {
      r = await call("GET", `/api/commission/${encodeURIComponent(id)}`);
    } finally {
      polling = false;
    }
    me.polls += 1;
    if (!me.view || me.view.id !== id) return; // another job meanwhile
    if (r.ok && r.data) show(r.data);
    else if (r.status === 404) {
      ui.status.textContent = `commissioning ${id}: the server no longer has it (404)`;
      me.view = { ...me.view, state: "unknown" };
      renderActions();
    } else {
      ui.status.textContent = `commissioning ${id}: ${r.status ? `${r.status}: ` : ""}${r.message}`;
    }
    schedule();
  }

  /** The newest job (GET /api/commission/current); 404: none yet. */
  async function loadCurrent() {
    const r = await call("GET", "/api/commission/current");
    if (r.ok && r.data) show(r.data);
    else if (r.status === 404) {
      if (!me.view) showNone();
    } else {
      ui.status.textContent = `commissioning: ${r.status ? `${r.status}: ` : ""}${r.message}`;
    }
    schedule();
  }

  function showNone() {
    me.view = null;
    dropCharts();
    ui.status.textContent = "no commissioning job yet";
    ui.bar.value = 0;
    ui.stages.replaceChildren();
    ui.result.hidden = true;
    ui.fix.hidden = true;
    renderActions();
  }

  function dropCharts() {
    for (const u of me.charts.values()) u.destroy();
    me.charts.clear();
    me.chartJob = null;
  }

  // ------------------------------------------------------------------ rendering
  function show(view) {
    if (!view || typeof view !== "object") return;
    const other = !me.view || me.view.id !== view.id;
    if (other) {
      dropCharts();
      ui.applied.textContent = "";
      ui.applied.classList.remove("bad");
      me.applied = null;
    }
    me.view = view;
    me.renders += 1;
    renderStatus(view);
    renderStages(view);
    renderResult(view);
    renderActions();
  }

  function renderStatus(v) {
    const planned = Array.isArray(v.stages_planned) && v.stages_planned.length ? v.stages_planned : STAGES;
    const done = Array.isArray(v.stages) ? v.stages.length : 0;
    const prog = typeof v.progress === "number" ? v.progress : done / planned.length;
    ui.bar.max = 1;
    ui.bar.value = v.state === "done" ? 1 : Math.max(0, Math.min(1, prog));
    const parts = [`commissioning ${v.id}: ${v.state}`];
    if (v.state === "running" && v.stage) parts.push(`stage ${v.stage} (${planned.indexOf(v.stage) + 1} of ${planned.length})`);
    parts.push(`${done} of ${planned.length} stages finished`);
    if (typeof v.started_at === "number") {
      const end = typeof v.ended_at === "number" ? v.ended_at : Date.now() / 1000;
      parts.push(`${Math.max(0, end - v.started_at).toFixed(0)} s`);
    }
    let text = parts.join(" · ");
    if (v.error) text += ` — ${v.error}`;
    ui.status.textContent = text;
    ui.status.dataset.state = v.state;
    ui.status.classList.toggle("bad", v.state === "failed");
  }

  function stageState(v, name, finished) {
    if (finished) return finished.ok ? "pass" : "FAIL";
    if (v.state === "running") return v.stage === name ? "running" : "pending";
    if (v.stage === name && (v.state === "failed" || v.state === "cancelled")) return v.state === "failed" ? "stopped" : "cancelled";
    return v.state === "done" ? "not reported" : "not run";
  }

  /**
   * The units of a controller's fields inside a stage's figures (the design's `controller`):
   * its kind's own, from GET /api/controller/kinds, not guessed from the names.
   */
  function controllerUnits(figs) {
    const over = {};
    if (!me.kindUnits) return over;
    for (const [p, val] of flattenFigures(figs)) {
      if (!(p === "type" || p.endsWith(".type")) || typeof val !== "string" || !me.kindUnits[val]) continue;
      const prefix = p.slice(0, -"type".length);
      for (const [f, unit] of Object.entries(me.kindUnits[val])) over[prefix + f] = unit;
    }
    return over;
  }

  function figureRow(path, value, label, extra = {}) {
    const attr = extra.key ? "data-key" : "data-fig";
    const row = el("tr", { [attr]: path, "data-value": JSON.stringify(value ?? null) }, [
      el("th", { scope: "row", text: label || path.replaceAll("_", " ") }),
      el("td", { text: extra.text ?? fmtFigure(path, value, extra.over) }),
    ]);
    return row;
  }

  function keyRows(name, figs, over) {
    const rows = [];
    for (const kf of KEY_FIGURES[name] || []) {
      const v = at(figs, kf.path);
      if (v === undefined) continue;
      let text = fmtFigure(kf.path, v, over);
      if (kf.unit && typeof v === "number" && !figureUnit(kf.path, over)) text = `${fmtNumber(v)} ${kf.unit}`;
      const sd = kf.std ? at(figs, kf.std) : undefined;
      if (typeof sd === "number" && typeof v === "number") text = `${fmtNumber(v)} ± ${fmtNumber(sd)}${kf.unit ? ` ${kf.unit}` : ""}`;
      const bv = kf.beside ? at(figs, kf.beside) : undefined;
      if (bv !== undefined) text += ` (preset ${fmtFigure(kf.beside, bv, over)})`;
      if (name === "polarity" && kf.path === "sign" && typeof v === "number") text = v > 0 ? "+1 (normal)" : v < 0 ? "−1 (inverted)" : "0 (no response)";
      rows.push(figureRow(kf.path, v, kf.label, { text, key: true }));
    }
    return rows;
  }

  function stageItem(v, name, i) {
    const finished = (v.stages || []).find((s) => s && s.name === name) || null;
    const state = stageState(v, name, finished);
    const li = el("li", { class: `cm-stage cm-${state.replace(" ", "-").toLowerCase()}`, "data-stage": name, "data-state": state });
    const head = el("div", { class: "cm-stage-head" }, [
      el("span", { class: "cm-stage-n", text: `${i + 1}` }),
      el("b", { class: "cm-stage-name", text: STAGE_TITLES[name] || name }),
      el("span", { class: "cm-badge", text: state }),
    ]);
    li.append(head);
    if (finished) {
      li.append(el("p", { class: "cm-stage-msg", text: finished.message || "" }));
      const figs = finished.figures && typeof finished.figures === "object" ? finished.figures : {};
      const over = controllerUnits(figs);
      const keys = keyRows(name, figs, over);
      // every figure the stage carries, the key ones included, with its unit
      const all = flattenFigures(figs);
      const rest = all.map(([p, val]) => figureRow(p, val, null, { over }));
      if (keys.length) li.append(el("table", { class: "cm-figs cm-key" }, [el("tbody", {}, keys)]));
      if (rest.length) {
        li.append(el("details", { class: "cm-more" }, [
          el("summary", { text: `all figures (${all.length})` }),
          el("table", { class: "cm-figs" }, [el("tbody", {}, rest)]),
        ]));
      }
      if (typeof finished.run_id === "number") li.append(el("p", { class: "cm-run", text: `recorded as run ${finished.run_id}` }));
      const tr = finished.trace;
      const box = el("div", { class: "cm-chart", "data-chart": name, role: "img",
        "aria-label": `${STAGE_TITLES[name] || name}: θ (deg) and u (V) over the stage's time, with the window's band` });
      if (tr && Array.isArray(tr.t) && tr.t.length > 1 && Array.isArray(tr.theta) && Array.isArray(tr.u)) {
        li.append(box);
      } else {
        li.append(el("p", { class: "cm-nochart", text: "no trace: this stage computes, it does not move the joint" }));
      }
    } else if (state === "running") {
      li.append(el("p", { class: "cm-stage-msg", text: "running…" }));
    }
    return li;
  }

  function renderStages(v) {
    const planned = Array.isArray(v.stages_planned) && v.stages_planned.length ? v.stages_planned : STAGES;
    // a stage the plan does not name (a server's extra) is listed after the planned ones
    const extra = (v.stages || []).map((s) => s.name).filter((n) => !planned.includes(n));
    const names = [...planned, ...extra];
    // keep the charts already drawn (their canvases move with them)
    const kept = new Map();
    for (const [name, u] of me.charts) kept.set(name, u);
    ui.stages.replaceChildren(...names.map((n, i) => stageItem(v, n, i)));
    me.chartJob = v.id;
    for (const name of names) {
      const box = ui.stages.querySelector(`.cm-chart[data-chart="${name}"]`);
      if (!box) continue;
      const finished = (v.stages || []).find((s) => s && s.name === name);
      const u = kept.get(name);
      if (u) {
        box.dataset.band = u.root.dataset.band;
        box.append(u.root);
        continue;
      }
      try {
        me.charts.set(name, stageChart(box, finished.trace, v.window || (v.result && v.result.window)));
      } catch (err) {
        box.textContent = `chart: ${err.message}`;
      }
    }
  }

  function renderResult(v) {
    const res = v.result;
    ui.fix.hidden = true;
    if (v.state === "running" || (!res && !v.error)) {
      ui.result.hidden = true;
      return;
    }
    ui.result.hidden = false;
    const stages = (res && res.stages) || v.stages || [];
    let cls = "cm-result bad";
    let text;
    if (v.state === "done" && res && res.ok) {
      cls = "cm-result ok";
      const saved = res.profile_saved ?? res.saved;
      text = `Ready: profile “${res.profile}”${saved === true ? " saved" : saved === false ? " (not saved)" : ""}. ` +
        `Dead time ${fmtFigure("dead_time_ms", res.dead_time_ms)}, sign ${res.sign}.`;
      if (res.verification) {
        text += ` Verification RMSE ${fmtFigure("rmse_deg", res.verification.rmse_deg)}, saturated ` +
          `${fmtFigure("saturated_fraction", res.verification.saturated_fraction)}, mean |Δu| ` +
          `${fmtFigure("mean_abs_du_v", res.verification.mean_abs_du_v)}.`;
      }
    } else if (v.state === "cancelled") {
      text = `Cancelled${v.stage ? ` during stage ${v.stage}` : ""}${v.error ? `: ${v.error}` : ""}. Nothing was applied.`;
    } else {
      const failed = (res && res.failed_stage) || v.stage || "?";
      const st = stages.find((s) => s.name === failed);
      const why = (st && st.message) || v.error || "";
      text = `Not ready: stopped at stage ${failed}${why ? `: ${why}` : ""}`;
      if (v.error && st && st.message && v.error !== st.message) text += ` (${v.error})`;
      if (failed === "polarity" && res && res.sign === "inverted") {
        // the stage's message is the fix: shown once, prominently, under the short result
        text = "Not ready: stopped at stage polarity: the sign is inverted; the loop was not closed.";
        ui.fix.hidden = false;
        ui.fix.textContent = `Inverted sign — the fix: ${(st && st.message) || ""}`;
      }
    }
    ui.result.className = cls;
    ui.result.textContent = text;
  }

  function renderActions() {
    const v = me.view;
    const running = !!v && v.state === "running";
    ui.start.disabled = running;
    ui.cancel.disabled = !running;
    // only the job shown, finished and ready, can be applied
    ui.apply.disabled = !(v && v.state === "done" && v.result && v.result.ok === true);
    ui.apply.hidden = !!v && v.state === "done" && v.result && v.result.ok === false;
  }

  // ------------------------------------------------------------------ actions
  ui.form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const body = collect();
    if (!body) {
      setMsg("not sent: fix the marked fields", true);
      return;
    }
    ui.start.disabled = true;
    setMsg("sending…");
    const r = await call("POST", "/api/commission", body);
    if (!r.ok) {
      ui.start.disabled = !!me.view && me.view.state === "running";
      // the server's words, verbatim; fields it names are marked too
      for (const [f, m] of Object.entries(r.fields || {})) if (FIELD_IDS[f]) setFieldError(FIELD_IDS[f], m);
      setMsg(`${r.status}: ${r.message}`, true);
      if (r.status === 409) loadCurrent(); // another job may be running: follow it
      return;
    }
    setMsg(`started: commissioning ${r.data.id}`);
    show(r.data);
    schedule();
  });

  ui.cancel.addEventListener("click", async () => {
    const v = me.view;
    if (!v) return;
    ui.cancel.disabled = true;
    const r = await call("POST", `/api/commission/${encodeURIComponent(v.id)}/cancel`);
    if (r.ok && r.data) show(r.data);
    else setMsg(`cancel: ${r.status}: ${r.message}`, true);
    schedule();
  });

  ui.apply.addEventListener("click", async () => {
    const v = me.view;
    if (!v || ui.apply.disabled) return;
    ui.apply.disabled = true;
    const r = await call("POST", `/api/commission/${encodeURIComponent(v.id)}/apply`);
    me.applied = r.ok ? r.data : null;
    if (r.ok && r.data) {
      ui.applied.textContent = appliedText(r.data);
      ui.applied.classList.remove("bad");
      if (hooks.onApplied) hooks.onApplied(r.data);
    } else {
      ui.applied.textContent = `not applied: ${r.status}: ${r.message}`;
      ui.applied.classList.add("bad");
    }
    renderActions();
  });

  function appliedText(d) {
    const a = d.applied || {};
    const parts = [`applied profile “${d.profile}”`];
    if (typeof a.invert_theta === "boolean") parts.push(`sign setting: ${a.invert_theta ? "θ inverted" : "θ as measured"}`);
    if (a.preset) parts.push(`preset ${a.preset}`);
    const c = a.controller;
    if (c && typeof c === "object") {
      const gains = Object.entries(c).filter(([k, x]) => k !== "type" && typeof x === "number").slice(0, 5)
        .map(([k, x]) => `${k} ${fmtNumber(x)}`);
      parts.push(`controller ${c.type || "?"}${gains.length ? ` (${gains.join(", ")})` : ""}`);
    }
    const m = a.model;
    if (m && typeof m === "object") parts.push(`model K ${fmtNumber(m.K)} deg/V, ωn ${fmtNumber(m.wn)} rad/s, ζ ${fmtNumber(m.zeta)}`);
    const w = a.window;
    if (w && typeof w === "object") parts.push(`window ${fmtNumber(w.center_deg)} ± ${fmtNumber(w.half_width_deg)} deg`);
    return parts.join(" · ");
  }

  async function open() {
    if (!ui.dlg.open) {
      ui.dlg.show();
      btn.setAttribute("aria-expanded", "true");
      defaultsFromReference();
      ui.window_.focus();
    }
    await Promise.all([loadBounds(), loadKinds()]);
    await loadCurrent();
  }

  const close = wirePanelClose(ui.dlg, ui.close, btn, stop);
  btn.addEventListener("click", open);

  /** A stream event: a `commission` event brings the job's state now, not at the next poll. */
  function onEvent(ev) {
    if (!ev || ev.kind !== "commission") return;
    me.events += 1;
    if (!ui.dlg.open) return;
    const mine = me.view && (ev.id === undefined || ev.id === null || ev.id === me.view.id);
    if (ev.action === "start" || !mine) loadCurrent();
    else poll();
  }

  return Object.assign(me, { open, close, onEvent });
}
