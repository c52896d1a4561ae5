// The scope (issue 15): a trigger on the live samples -- a level crossing of any trace column or
// a stream event (load step, controller change, reference change, E-STOP) -- that freezes a
// copy of the samples from pre seconds before the trigger to post seconds after it, while the
// stream, the ring and the live charts go on. Single mode stops after one capture, normal mode
// re-arms at the first tick after each capture. Two delta cursors read Δt and Δy on the
// capture; a load-step capture shows its recovery figures, a reference-step capture its step
// figures (analysis/step.js, the definitions of pam_control/stepmetrics.py).
//
// Triggering works on samples, not on frames: every sample from the arming tick on is examined
// once, in order, from main.js's animation frame (the ring holds 60 s, so a frame never misses
// one). The browser test reads everything through window.__pam.scope.

import { loadRecovery, stepMetrics } from "./analysis/step.js";
import { drawCapture } from "./scope/draw.js";
import { EVENT_SOURCES, SLOPES, findCrossing, indexOfK } from "./scope/trigger.js";

/** Bounds of the form's numbers (s, deg): a capture fits well inside the ring's 60 s. */
export const LIMITS = { pre_s: [0, 20], post_s: [0.05, 20], band_deg: [1e-6, 90] };
const AXIS = ["k", "t", "x"];
const HISTORY_KEEP = 50;
const STEADY_TAIL = 0.1; // the steady-state error: mean over the last 10 % (as stepmetrics.py)

function el(tag, props = {}, children = []) {
  const x = document.createElement(tag);
  Object.assign(x, props);
  x.append(...children);
  return x;
}

const opt = (value, text, selected = false) => el("option", { value, textContent: text, selected });
const labelled = (text, control) =>
  el("label", { className: "scope-field" }, [el("span", { textContent: text }), control]);

/** Plain arrays with NaN/±Infinity as null (JSON has no NaN). */
const plain = (a) => Array.from(a, (v) => (Number.isFinite(v) ? v : null));

/**
 * @param {{ring: import("./ring.js").SampleRing, state: object}} deps the ring main.js fills and
 *   its state (``ts``: s per tick)
 */
export function initScope({ ring, state }) {
  // ------------------------------------------------------------------ DOM
  const mode = el("select", { id: "scope-mode", title: "Single: one capture, then stop. Normal: re-arm after each capture" }, [
    opt("single", "single", true),
    opt("normal", "normal"),
  ]);
  const source = el("select", { id: "scope-source", title: "What triggers a capture" }, [
    opt("level", "level crossing", true),
    opt("event", "event"),
  ]);
  const signal = el("select", { id: "scope-signal", title: "The trace column whose crossing triggers" });
  const slope = el("select", { id: "scope-slope" }, SLOPES.map((s) => opt(s, s, s === "rising")));
  const level = el("input", { id: "scope-level", type: "number", step: "any", value: "0", title: "Trigger level (the signal's unit)" });
  const eventSel = el("select", { id: "scope-event", title: "The stream event that triggers" },
    Object.entries(EVENT_SOURCES).map(([k, v]) => opt(k, v.label, k === "load")));
  const pre = el("input", { id: "scope-pre", type: "number", step: "0.1", value: "0.5",
    title: `Seconds kept before the trigger (${LIMITS.pre_s[0]}-${LIMITS.pre_s[1]} s)` });
  const post = el("input", { id: "scope-post", type: "number", step: "0.1", value: "3",
    title: `Seconds captured after the trigger (${LIMITS.post_s[0]}-${LIMITS.post_s[1]} s)` });
  const arm = el("button", { id: "btn-scope-arm", type: "button", textContent: "Arm", title: "Wait for the trigger from the next sample on" });
  const stop = el("button", { id: "btn-scope-stop", type: "button", textContent: "Stop", title: "Stop waiting (the last capture stays)" });
  const statusEl = el("span", { id: "scope-status", className: "scope-status", role: "status", ariaLive: "polite", textContent: "stopped" });
  const close = el("button", { type: "button", textContent: "Close", title: "Hide the scope (a trigger stays armed)" });
  const levelGroup = el("span", { className: "scope-group" }, [labelled("signal", signal), labelled("slope", slope), labelled("level", level)]);
  const eventGroup = el("span", { className: "scope-group", hidden: true }, [labelled("on", eventSel)]);
  const head = el("div", { className: "scope-head" }, [
    el("h2", { textContent: "Scope" }),
    labelled("mode", mode),
    labelled("trigger", source),
    levelGroup,
    eventGroup,
    labelled("pre (s)", pre),
    labelled("post (s)", post),
    arm,
    stop,
    statusEl,
    close,
  ]);
  const view = el("select", { id: "scope-view", title: "The signal drawn and read by the cursors" });
  const band = el("input", { id: "scope-band", type: "number", step: "0.1", value: "0.5",
    title: "Half-width of the band |e| must come back into after a load step (deg)" });
  const cursorsEl = el("div", { id: "scope-cursors", className: "scope-cursors" });
  const metricsEl = el("div", { id: "scope-metrics", className: "scope-metrics" });
  const canvas = el("canvas", { id: "cv-scope", ariaLabel: "Scope capture with delta cursors A and B" });
  const side = el("div", { className: "scope-side" }, [
    labelled("show", view),
    labelled("load band ± (deg)", band),
    cursorsEl,
    metricsEl,
  ]);
  const body = el("div", { className: "scope-body" }, [canvas, side]);
  const panel = el("section", { id: "scope", className: "scope", hidden: true,
    ariaLabel: "Scope: triggered capture with delta cursors" }, [head, body]);
  document.body.append(panel);

  // ------------------------------------------------------------------ state
  const me = {
    config: readForm(),
    status: "stopped", // stopped | waiting | triggered | captured | error
    armK: null, // the first tick a trigger may fall on
    pending: null, // {k, kFrom, kTo, source, event} between the trigger and the capture
    capture: null, // {cols, n, triggerIndex, trigger, kFrom, kTo, armK, config}
    captures: 0,
    history: [], // {armK, k, kFrom, kTo, first, last} per capture, oldest first
    cursors: null, // {a, b, signal, ta, tb, ya, yb, dt, dy}
    metrics: null, // {kind: "load" | "step", ...} of the capture, or null
    draws: 0,
    get isOpen() {
      return !panel.hidden;
    },
    open() {
      panel.hidden = false;
      fillSignals();
      dirty = true;
    },
    close() {
      panel.hidden = true;
    },
    arm: armScope,
    stop: stopScope,
    setCursors,
    setView(name) {
      view.value = name;
      refreshView();
    },
    /** The capture as plain JSON (NaN as null) for tests. */
    dump() {
      const c = me.capture;
      if (!c) return null;
      const cols = {};
      for (const [name, a] of Object.entries(c.cols)) cols[name] = plain(a);
      return { ...c, cols };
    },
    onEvent,
    frame,
  };
  let dirty = true;
  let seenK = -Infinity;
  let scanK = -Infinity;
  let queued = []; // matching events that came while a capture was filling (normal mode)
  let mapping = null;
  let drag = null;

  function readForm() {
    return {
      mode: mode.value,
      source: source.value,
      signal: signal.value || "theta",
      slope: slope.value,
      level: Number(level.value),
      event: eventSel.value,
      pre_s: Number(pre.value),
      post_s: Number(post.value),
      band_deg: Number(band.value),
    };
  }

  function writeForm(c) {
    mode.value = c.mode;
    source.value = c.source;
    fillSignals(c.signal);
    slope.value = c.slope;
    level.value = String(c.level);
    eventSel.value = c.event;
    pre.value = String(c.pre_s);
    post.value = String(c.post_s);
    band.value = String(c.band_deg);
    showSourceGroup();
  }

  /** The check of a configuration: the message naming the field and its bounds, or null. */
  function check(c) {
    if (!["single", "normal"].includes(c.mode)) return "mode must be single or normal";
    if (!["level", "event"].includes(c.source)) return "trigger must be level or event";
    for (const key of ["pre_s", "post_s", "band_deg"]) {
      const [lo, hi] = LIMITS[key];
      if (!(Number.isFinite(c[key]) && c[key] >= lo && c[key] <= hi)) {
        return `${key} must be between ${lo} and ${hi} (got ${c[key]})`;
      }
    }
    if (c.source === "level") {
      if (!ring.columns.includes(c.signal) || AXIS.includes(c.signal)) {
        return `signal must be one of ${signalNames().join(", ")} (got ${c.signal})`;
      }
      if (!SLOPES.includes(c.slope)) return `slope must be one of ${SLOPES.join(", ")}`;
      if (!Number.isFinite(c.level)) return "level must be a number";
    } else if (!(c.event in EVENT_SOURCES)) {
      return `event must be one of ${Object.keys(EVENT_SOURCES).join(", ")} (got ${c.event})`;
    }
    return null;
  }

  function signalNames() {
    return ring.columns.filter((c) => !AXIS.includes(c));
  }

  function fillSignals(want) {
    const names = signalNames();
    const keep = (sel, fallback, extra = []) => {
      const cur = want !== undefined && sel === signal ? want : sel.value || fallback;
      const all = [...extra, ...names];
      if (sel.options.length !== all.length || [...sel.options].some((o, i) => o.value !== all[i])) {
        sel.replaceChildren(...all.map((n) => opt(n, n === "auto" ? "auto" : n)));
      }
      sel.value = all.includes(cur) ? cur : fallback;
    };
    keep(signal, "theta");
    keep(view, "auto", ["auto"]);
  }

  function showSourceGroup() {
    levelGroup.hidden = source.value !== "level";
    eventGroup.hidden = source.value !== "event";
  }

  function setStatus(text, bad = false) {
    statusEl.textContent = text;
    statusEl.classList.toggle("bad", bad);
  }

  function showState() {
    const n = me.captures;
    const c = me.status;
    if (c === "waiting") setStatus(`waiting for trigger (from k=${me.armK}) · captured ${n}`);
    else if (c === "triggered") setStatus(`triggered at k=${me.pending.k}, filling ${me.config.post_s} s · captured ${n}`);
    else if (c === "captured") setStatus(`captured ${n}`);
    else if (c === "stopped") setStatus(n ? `stopped · captured ${n}` : "stopped");
    arm.disabled = c === "waiting" || c === "triggered";
  }

  // ------------------------------------------------------------------ trigger
  /**
   * Arm with the form's settings, or with `opts` laid over them (the form follows).
   * @returns {{ok: boolean, message: string | null}}
   */
  function armScope(opts = {}) {
    fillSignals();
    const c = { ...readForm(), ...opts };
    const bad = check(c);
    if (bad) {
      me.status = "error";
      setStatus(bad, true);
      return { ok: false, message: bad };
    }
    writeForm(c);
    me.config = c;
    me.pending = null;
    queued = [];
    rearm(Number.isFinite(ring.lastK) ? ring.lastK + 1 : -Infinity);
    dirty = true;
    return { ok: true, message: null };
  }

  function rearm(k) {
    me.armK = k;
    scanK = k;
    me.status = "waiting";
    showState();
  }

  function stopScope() {
    me.status = "stopped";
    me.pending = null;
    queued = [];
    showState();
  }

  function trigger(k, src, ev = null) {
    const ts = state.ts;
    const c = me.config;
    me.pending = {
      k,
      kFrom: k - Math.round(c.pre_s / ts),
      kTo: k + Math.round(c.post_s / ts),
      source: src,
      event: ev,
      armK: me.armK,
    };
    me.status = "triggered";
    showState();
  }

  /** A stream event (main.js's onEvent): a trigger when it is the armed kind, at its tick. */
  function onEvent(ev, fromHistory = false) {
    const c = me.config;
    if (fromHistory || c.source !== "event" || typeof ev.k !== "number") return;
    if (!EVENT_SOURCES[c.event].match(ev)) return;
    if (me.status === "waiting" && ev.k >= me.armK) trigger(ev.k, c.event, ev);
    else if (me.status === "triggered" && c.mode === "normal") queued.push(ev);
  }

  /** Examine the samples that came since the last call, in order; capture when one is full. */
  function advance() {
    if (ring.lastK < seenK) {
      // The ring was cleared (the loop's k went back): what was pending refers to lost ticks.
      me.pending = null;
      rearm(-Infinity);
    }
    seenK = ring.lastK;
    const v = ring.views();
    const kc = v.k;
    const n = kc ? kc.length : 0;
    if (n === 0) return;
    const lastK = kc[n - 1];
    for (let guard = 0; guard < 1000; guard++) {
      if (me.status === "triggered") {
        if (lastK < me.pending.kTo) return;
        takeCapture(v);
        if (me.config.mode !== "normal") {
          me.status = "captured";
          showState();
          return;
        }
        rearm(me.pending.kTo + 1);
        me.pending = null;
        continue;
      }
      if (me.status !== "waiting") return;
      if (me.config.source === "event") {
        const j = queued.findIndex((ev) => ev.k >= me.armK);
        if (j < 0) return;
        const ev = queued[j];
        queued = queued.slice(j + 1);
        trigger(ev.k, me.config.event, ev);
        continue;
      }
      const col = v[me.config.signal];
      const from = indexOfK(kc, Math.max(me.armK, scanK));
      const i = col && from >= 0 ? findCrossing(col, from, n, me.config.level, me.config.slope) : -1;
      if (i < 0) {
        scanK = lastK + 1;
        return;
      }
      scanK = kc[i] + 1;
      trigger(kc[i], "level");
    }
  }

  function takeCapture(v) {
    const p = me.pending;
    const kc = v.k;
    const i0 = Math.max(0, indexOfK(kc, p.kFrom));
    const j = indexOfK(kc, p.kTo + 1);
    const i1 = j < 0 ? kc.length : j;
    const cols = {};
    for (const name of [...ring.columns, "x"]) cols[name] = v[name].slice(i0, i1);
    const iT = indexOfK(cols.k, p.k);
    const ev = p.event;
    me.capture = {
      cols,
      n: i1 - i0,
      triggerIndex: iT,
      trigger: { k: p.k, t: cols.t[iT], x: cols.x[iT], source: p.source,
        event: ev ? { kind: ev.kind, k: ev.k, mass_kg: ev.mass_kg, previous_kg: ev.previous_kg } : null },
      kFrom: p.kFrom,
      kTo: p.kTo,
      armK: p.armK,
      config: { ...me.config },
    };
    me.captures += 1;
    me.history.push({ armK: p.armK, k: p.k, kFrom: p.kFrom, kTo: p.kTo, first: cols.k[0], last: cols.k[i1 - i0 - 1] });
    if (me.history.length > HISTORY_KEEP) me.history.shift();
    me.metrics = captureMetrics(me.capture);
    me.cursors = null;
    // A at the trigger, B halfway to the end: both in view, away from the frame.
    setCursors(iT, iT + Math.floor((me.capture.n - 1 - iT) / 2));
    dirty = true;
  }

  // ------------------------------------------------------------------ figures
  /** A load step's recovery on e, or a reference step's figures on theta, about the trigger. */
  function captureMetrics(cap) {
    const { cols, triggerIndex: iT, n } = cap;
    if (iT < 0) return null;
    const x = cols.x;
    const loadStep =
      (cap.trigger.event && cap.trigger.event.kind === "load") ||
      (cols.load_kg && iT > 0 && cols.load_kg[iT] !== cols.load_kg[iT - 1]);
    if (loadStep && cols.e) {
      const bandDeg = cap.config.band_deg;
      const r = loadRecovery(x, cols.e, 0, n, x[iT], bandDeg);
      const m = n - iT;
      const nTail = Math.max(1, Math.ceil(STEADY_TAIL * m));
      let sum = 0;
      for (let i = n - nTail; i < n; i++) sum += cols.e[i];
      const lk = cols.load_kg;
      return {
        kind: "load",
        band_deg: bandDeg,
        t_step: x[iT],
        ...r,
        steady_state_error_deg: sum / nTail,
        from_kg: lk && iT > 0 ? lk[iT - 1] : NaN,
        to_kg: lk ? lk[iT] : NaN,
      };
    }
    const ref = cols.ref;
    if (ref && cols.theta && iT > 0 && Number.isFinite(ref[iT]) && Number.isFinite(ref[iT - 1]) &&
        Math.abs(ref[iT] - ref[iT - 1]) > 1e-9) {
      // The figures run until the reference moves again (a square's next half period).
      let i1 = iT + 1;
      while (i1 < n && ref[i1] === ref[iT]) i1++;
      if (i1 - iT < 2) return null;
      const m = stepMetrics(x, cols.theta, iT, i1, ref[iT], ref[iT - 1], x[iT]);
      return { kind: "step", t_step: x[iT], r_initial: ref[iT - 1], r_final: ref[iT], i1, ...m };
    }
    return null;
  }

  /** Put cursor A at capture index a and B at b (clamped); Δt and Δy on the shown signal. */
  function setCursors(a, b) {
    const cap = me.capture;
    if (!cap) return null;
    const clamp = (i) => Math.max(0, Math.min(cap.n - 1, Math.round(i)));
    const ia = clamp(a);
    const ib = clamp(b);
    const name = viewSignal(cap);
    const y = cap.cols[name];
    const x = cap.cols.x;
    const xT = cap.trigger.x;
    me.cursors = {
      a: ia,
      b: ib,
      signal: name,
      ka: cap.cols.k[ia],
      kb: cap.cols.k[ib],
      ta: x[ia] - xT,
      tb: x[ib] - xT,
      ya: y[ia],
      yb: y[ib],
      dt: x[ib] - x[ia],
      dy: y[ib] - y[ia],
    };
    showSide(); // the numbers at once; the plot at the next frame
    dirty = true;
    return me.cursors;
  }

  function viewSignal(cap) {
    const v = view.value;
    if (v && v !== "auto" && cap.cols[v]) return v;
    // The figures' own signal when there are figures: e for a load step, theta for a step.
    const m = cap === me.capture ? me.metrics : null;
    if (m) return m.kind === "load" ? "e" : "theta";
    const c = cap.config;
    if (c.source === "level") return c.signal;
    return c.event === "load" ? "e" : "theta";
  }

  function refreshView() {
    if (me.cursors) setCursors(me.cursors.a, me.cursors.b);
    dirty = true;
  }

  // ------------------------------------------------------------------ drawing
  const f = (v, d, unit = "") =>
    Number.isFinite(v) ? `${v.toFixed(d)}${unit}` : v === Infinity ? "not yet" : "–";

  function showSide() {
    const cap = me.capture;
    const cur = me.cursors;
    if (!cap || !cur) {
      cursorsEl.textContent = "no capture yet";
      metricsEl.replaceChildren();
      return;
    }
    const row = (k, v, id) => el("div", { className: "scope-row" }, [el("span", { textContent: k }), el("b", { textContent: v, id: id || "" })]);
    cursorsEl.replaceChildren(
      el("h3", { textContent: `Cursors on ${cur.signal}` }),
      row("A", `k=${cur.ka} · ${f(cur.ta, 3, " s")} · ${f(cur.ya, 3)}`, "scope-cur-a"),
      row("B", `k=${cur.kb} · ${f(cur.tb, 3, " s")} · ${f(cur.yb, 3)}`, "scope-cur-b"),
      row("Δt", f(cur.dt, 4, " s"), "scope-dt"),
      row("Δy", f(cur.dy, 4), "scope-dy"),
    );
    const m = me.metrics;
    const t = cap.trigger;
    const what = t.source === "level"
      ? `${cap.config.signal} ${cap.config.slope} through ${cap.config.level}`
      : EVENT_SOURCES[t.source].label;
    const items = [el("h3", { textContent: `Trigger: ${what}` }), row("at", `k=${t.k} · t=${f(t.t, 3, " s")}`, "scope-trig")];
    if (m && m.kind === "load") {
      items.push(
        el("h3", { textContent: `Load step ${f(m.from_kg, 1)} → ${f(m.to_kg, 1)} kg` }),
        row(`recovery (|e| ≤ ${m.band_deg}°)`, f(m.recovery_time_s, 3, " s"), "scope-recovery"),
        row("peak |e|", f(m.peak_dev_deg, 3, "°"), "scope-peak"),
        row("e_ss (last 10 %)", f(m.steady_state_error_deg, 3, "°"), "scope-ess"),
      );
    } else if (m && m.kind === "step") {
      items.push(
        el("h3", { textContent: `Step ${f(m.r_initial, 2)}° → ${f(m.r_final, 2)}°` }),
        row("rise (10–90 %)", f(m.rise_time_s, 3, " s"), "scope-rise"),
        row("overshoot", f(m.overshoot_pct, 1, " %"), "scope-overshoot"),
        row("settling (2 %)", f(m.settling_time_s, 3, " s"), "scope-settling"),
        row("e_ss", f(m.steady_state_error, 3, "°"), "scope-ess"),
        row("peak", `${f(m.peak, 2, "°")} at ${f(m.peak_time_s, 3, " s")}`, "scope-peak"),
      );
    }
    metricsEl.replaceChildren(...items);
  }

  function draw() {
    const cap = me.capture;
    if (!cap) {
      mapping = null;
      drawCapture(canvas, { t: [], series: [], title: "no capture yet: arm the trigger", ylabel: "" });
      showSide();
      return;
    }
    const xT = cap.trigger.x;
    const t = Array.from(cap.cols.x, (v) => v - xT);
    const name = viewSignal(cap);
    const series = [];
    if (name === "theta" && cap.cols.ref) series.push({ y: cap.cols.ref, color: "#1c7c3a", label: "ref", dash: [5, 3] });
    series.push({ y: cap.cols[name], color: "#1f5fbf", label: name });
    const hlines = [];
    const vlines = [{ x: 0, label: `trigger k=${cap.trigger.k}`, color: "#5b6470" }];
    const m = me.metrics;
    if (cap.config.source === "level" && cap.config.signal === name) {
      hlines.push({ y: cap.config.level, label: `level ${cap.config.level}`, color: "#b36b00" });
    }
    if (m && m.kind === "load" && name === "e") {
      hlines.push({ y: m.band_deg, label: `+${m.band_deg}°`, color: "#9aa3ad" });
      hlines.push({ y: -m.band_deg, label: `−${m.band_deg}°`, color: "#9aa3ad" });
      if (Number.isFinite(m.recovery_time_s) && m.recovery_time_s > 0) {
        vlines.push({ x: m.recovery_time_s, label: "recovered", color: "#1c7c3a" });
      }
    }
    if (m && m.kind === "step" && Number.isFinite(m.settling_time_s) && m.settling_time_s > 0) {
      vlines.push({ x: m.settling_time_s, label: "settled (2 %)", color: "#1c7c3a" });
    }
    const cur = me.cursors;
    const cursors = cur ? [
      { x: cur.ta, label: "A", color: "#c0162b" },
      { x: cur.tb, label: "B", color: "#ae3ec9" },
    ] : [];
    const ev = cap.trigger.event;
    const title = `capture ${me.captures}: k ${cap.cols.k[0]}–${cap.cols.k[cap.n - 1]}` +
      (ev ? ` · ${ev.kind}` : "");
    mapping = { ...drawCapture(canvas, { t, series, hlines, vlines, cursors, title, ylabel: name }), t };
    showSide();
  }

  /** The capture index nearest to a pointer position (CSS px from the canvas' left). */
  function indexAt(px) {
    const t = mapping.t;
    const want = mapping.pxToT(px);
    let lo = 0;
    let hi = t.length - 1;
    while (lo < hi) {
      const mid = (lo + hi) >>> 1;
      if (t[mid] < want) lo = mid + 1;
      else hi = mid;
    }
    if (lo > 0 && Math.abs(t[lo - 1] - want) <= Math.abs(t[lo] - want)) lo -= 1;
    return lo;
  }

  canvas.addEventListener("pointerdown", (e) => {
    if (!mapping || !me.cursors) return;
    const px = e.offsetX;
    const c = me.cursors;
    const da = Math.abs(mapping.tToPx(c.ta) - px);
    const db = Math.abs(mapping.tToPx(c.tb) - px);
    drag = da <= db ? "a" : "b";
    canvas.setPointerCapture(e.pointerId);
    moveTo(px);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (drag) moveTo(e.offsetX);
  });
  const endDrag = () => (drag = null);
  canvas.addEventListener("pointerup", endDrag);
  canvas.addEventListener("pointercancel", endDrag);

  function moveTo(px) {
    const i = indexAt(px);
    const c = me.cursors;
    if (drag === "a") setCursors(i, c.b);
    else setCursors(c.a, i);
  }

  // ------------------------------------------------------------------ wiring
  source.addEventListener("change", showSourceGroup);
  view.addEventListener("change", refreshView);
  arm.addEventListener("click", () => armScope());
  stop.addEventListener("click", () => stopScope());
  close.addEventListener("click", () => me.close());
  const btn = document.getElementById("btn-scope");
  if (btn) btn.addEventListener("click", () => (me.isOpen ? me.close() : me.open()));
  window.addEventListener("resize", () => (dirty = true));

  /** From main.js's animation frame: trigger on the new samples; redraw when open and changed. */
  function frame() {
    if (me.status === "waiting" || me.status === "triggered") advance();
    else seenK = ring.lastK;
    if (panel.hidden || !dirty) return;
    dirty = false;
    fillSignals();
    draw();
    me.draws += 1;
  }

  showState();
  return me;
}
