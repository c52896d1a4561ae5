// The header's command health gauges and the safe state (armed for E-STOP, and active).
//
// Both come from /api/status (and the WebSocket hello's status): "command_health" -- what the
// valves see over the server's sliding window, with the server's own level (ok / amber / red
// against its thresholds) -- and "safety", the safe state each cause leads to and the one in
// force. The E-STOP safe state is switched with PUT /api/safety.

import { AuthError, api } from "./api.js";

const $ = (id) => document.getElementById(id);

const LEVELS = ["ok", "amber", "red"];

const num = (v) => typeof v === "number" && Number.isFinite(v);

/**
 * The gauges' texts, as the page shows them.
 * @param {{saturated_fraction?: number, mean_abs_du_v?: number, du_flips_per_s?: number}} ch
 * @returns {{sat: string, du: string, flips: string}}
 */
export function healthTexts(ch) {
  const c = ch || {};
  return {
    sat: num(c.saturated_fraction) ? (100 * c.saturated_fraction).toFixed(1) : "–",
    du: num(c.mean_abs_du_v) ? c.mean_abs_du_v.toFixed(3) : "–",
    flips: num(c.du_flips_per_s) ? c.du_flips_per_s.toFixed(1) : "–",
  };
}

/** The level's class on the gauges' box: health-ok, health-amber, health-red, health-unknown. */
export function levelClass(ch) {
  const level = ch && ch.level;
  return `health-${LEVELS.includes(level) ? level : "unknown"}`;
}

/** Show the command health of a status (nothing happens without one). */
export function showCommandHealth(ch) {
  if (!ch || typeof ch !== "object") return;
  const t = healthTexts(ch);
  $("h-sat").textContent = t.sat;
  $("h-du").textContent = t.du;
  $("h-flips").textContent = t.flips;
  const box = $("cmd-health");
  const cls = levelClass(ch);
  for (const c of [...box.classList]) if (c.startsWith("health-") && c !== cls) box.classList.remove(c);
  box.classList.add(cls);
  const level = cls.slice("health-".length);
  $("h-level").textContent = level === "unknown" ? "" : level;
  const win = num(ch.window_s) ? ` over the last ${ch.window_s} s` : "";
  box.title =
    `What the valves see${win}: saturated ${t.sat} % of ticks, mean |du| ${t.du} V per tick, ` +
    `${t.flips} command reversals per second; level ${level} (the server's thresholds).`;
}

/** "hold · estop" for an active safe state {mode, cause}. */
export function activeText(active) {
  if (!active || typeof active !== "object") return "";
  return [active.mode, active.cause].filter((x) => typeof x === "string" && x).join(" · ");
}

/**
 * Wire the E-STOP safe-state selector.
 * @param {{onAuth: () => void, onChange: () => void}} hooks
 */
export function initSafety(hooks) {
  const sel = $("sel-estop");
  let safety = null; // the last /api/safety (or status.safety) body
  let sending = false;

  function fillModes(modes) {
    const have = [...sel.options].map((o) => o.value);
    if (have.length === modes.length && have.every((m, i) => m === modes[i])) return;
    sel.replaceChildren();
    for (const m of modes) {
      const o = document.createElement("option");
      o.value = m;
      o.textContent = m;
      sel.append(o);
    }
  }

  /** Show a safety body: the armed E-STOP mode and, while in force, the active safe state. */
  function show(s) {
    if (!s || typeof s !== "object") return;
    safety = s;
    const modes = Array.isArray(s.modes) && s.modes.length ? s.modes : [s.estop].filter(Boolean);
    fillModes(modes);
    if (!sending && typeof s.estop === "string") sel.value = s.estop;
    const causes = s.per_cause && typeof s.per_cause === "object" ? s.per_cause : {};
    const per = Object.entries(causes)
      .map(([c, m]) => `${c}: ${m}`)
      .join(", ");
    sel.title =
      "The safe state E-STOP leads to (PUT /api/safety)" +
      (num(s.ramp_s) ? `; ramp ${s.ramp_s} s` : "") +
      (per ? `; per cause: ${per}` : "");
    const act = $("safe-active");
    const text = activeText(s.active);
    act.textContent = text ? `SAFE: ${text}` : "";
    act.hidden = !text;
    act.title = text && num(s.active.k_start) ? `in force since k=${s.active.k_start}` : "";
  }

  sel.addEventListener("change", async () => {
    const mode = sel.value;
    const msg = $("run-msg");
    const body = { estop: mode };
    sending = true;
    try {
      const r = await api.putSafety(body);
      if (r.ok) {
        show(r.data && r.data.safety ? r.data.safety : r.data);
        msg.textContent = `E-STOP safe state: ${mode}`;
        msg.classList.remove("bad");
      } else {
        msg.textContent = `safe state: ${r.message}`;
        msg.classList.add("bad");
        if (safety && typeof safety.estop === "string") sel.value = safety.estop;
      }
    } catch (err) {
      if (err instanceof AuthError) hooks.onAuth();
    } finally {
      sending = false;
      hooks.onChange();
    }
  });

  async function refresh() {
    const r = await api.safety();
    if (r.ok) show(r.data);
  }

  return { show, refresh, get safety() { return safety; } };
}

// ------------------------------------------------------------------ the rig link
/**
 * The rig link's state, as the header shows it, from /api/status: "simulated" for a simulated
 * plant (no link); else the link's own figures ("link": lost / sent, the round trip's p50 and
 * p99) and its condition: red `TRIP` once the loop tripped on it (an alarm whose source is
 * "trip" and whose reason names the rig link), amber `FAULT` while the link is unhealthy
 * without a trip yet (`link.fault`, or the plant's `plant_fault`), green `ok` otherwise.
 * @param {object} st a status body
 * @returns {{cls: string, text: string, figs: string, title: string}}
 */
export function linkView(st, recent = null) {
  const link = st && st.link && typeof st.link === "object" ? st.link : null;
  const simulated = st && (st.simulated === true || (st.simulated === undefined && !link));
  if (simulated || !link) {
    return { cls: "rig-sim", text: "simulated", figs: "", title: "The plant is simulated: no rig link" };
  }
  if (typeof link.error === "string") {
    return { cls: "rig-bad", text: "?", figs: "", title: `rig link figures unavailable: ${link.error}` };
  }
  const alarms = Array.isArray(st.alarms) ? st.alarms : [];
  const trip = alarms.find(
    (a) => a && typeof a === "object" && a.source === "trip" && /rig|link/i.test(String(a.reason || "")),
  );
  const fault = link.fault || st.plant_fault || null;
  const sent = num(link.sent) ? link.sent : 0;
  const lost = num(link.lost) ? link.lost : 0;
  const pc = (l, n) => (n > 0 ? `${((100 * l) / n).toFixed(l && l / n < 0.001 ? 3 : 1)} %` : "–");
  // The pill's loss is the recent window's (LinkLoss) once there is one; since start otherwise.
  const windowed = recent && num(recent.sent) && recent.sent > 0;
  const loss = windowed ? pc(recent.lost, recent.sent) : pc(lost, sent);
  const lossText = windowed
    ? `loss ${loss} over the last ${recent.span_s.toFixed(0)} s (${recent.lost} of ${recent.sent}), ${pc(lost, sent)} since the server started`
    : `loss ${loss} since the server started`;
  const ms = (v) => (num(v) ? v.toFixed(v < 10 ? 2 : 1) : "–");
  const figs = `loss ${loss} · rtt ${ms(link.rtt_p50_ms)}/${ms(link.rtt_p99_ms)} ms`;
  const counts =
    `${lossText}; sent ${sent}, lost ${lost}` +
    (num(link.late) ? `, late ${link.late}` : "") +
    (num(link.stale_reads) ? `, stale reads ${link.stale_reads}` : "") +
    (num(link.outages) ? `, outages ${link.outages}` : "");
  const where = link.rig ? ` ${link.rig}` : "";
  const rtt = `round trip p50 ${ms(link.rtt_p50_ms)} ms, p99 ${ms(link.rtt_p99_ms)} ms, max ${ms(link.rtt_max_ms)} ms`;
  if (trip) {
    return {
      cls: "rig-trip", text: "TRIP", figs,
      title: `Rig link${where} tripped the loop: ${trip.reason}${num(trip.k) ? ` (k=${trip.k})` : ""}. ${counts}; ${rtt}.`,
    };
  }
  if (fault) {
    return { cls: "rig-fault", text: "FAULT", figs, title: `Rig link${where}: ${fault}. ${counts}; ${rtt}.` };
  }
  const armed = link.armed === false ? " (watchdog disarmed)" : "";
  return { cls: "rig-ok", text: "ok", figs, title: `Rig link${where} healthy${armed}: ${counts}; ${rtt}.` };
}

/**
 * The rig link's loss over a recent window (default 10 s) from the status polls' counters (sent,
 * lost since the server started): the difference between the newest poll and the last one at
 * least the window old. Counters that go back (a restarted server) start it over.
 */
export class LinkLoss {
  constructor(windowMs = 10000) {
    this.windowMs = windowMs;
    this.pts = [];
  }

  /** One poll's counters at time tMs (ms). */
  add(tMs, sent, lost) {
    if (!num(sent) || !num(lost)) return;
    const last = this.pts[this.pts.length - 1];
    if (last && (sent < last.sent || lost < last.lost)) this.pts = [];
    this.pts.push({ t: tMs, sent, lost });
    while (this.pts.length > 2 && this.pts[1].t <= tMs - this.windowMs) this.pts.shift();
  }

  /** {sent, lost, span_s} over the window, or null before two polls. */
  recent() {
    if (this.pts.length < 2) return null;
    const a = this.pts[0];
    const b = this.pts[this.pts.length - 1];
    return { sent: b.sent - a.sent, lost: b.lost - a.lost, span_s: (b.t - a.t) / 1000 };
  }
}

const linkLoss = new LinkLoss();

/** Show the rig link of a status in the header's Rig group. */
export function showLink(st) {
  const link = st && st.link && typeof st.link === "object" ? st.link : null;
  if (link) linkLoss.add(performance.now(), link.sent, link.lost);
  const v = linkView(st, linkLoss.recent());
  const pill = $("rig-state");
  const box = $("rig-link");
  if (!pill || !box) return;
  pill.className = `pill ${v.cls}`;
  pill.textContent = v.text;
  $("rig-figs").textContent = v.figs;
  $("rig-figs").hidden = !v.figs;
  box.title = v.title;
}

/**
 * The alarms' whole text on a tap (or Enter / Space): the header cuts a long alarm with an
 * ellipsis; its title has the whole text for a mouse, and a tap opens it under the header (below
 * E-STOP's layer), a second tap or Esc closes it.
 */
export function initAlarms() {
  const al = $("alarms");
  const full = $("alarms-full");
  if (!al || !full) return;
  const place = () => {
    const r = al.getBoundingClientRect();
    const w = Math.min(640, innerWidth - 16);
    full.style.top = `${Math.round(r.bottom + 4)}px`;
    full.style.left = `${Math.round(Math.max(8, Math.min(r.left, innerWidth - w - 8)))}px`;
    full.style.maxWidth = `${w}px`;
  };
  const toggle = (open) => {
    const on = open === undefined ? full.hidden : open;
    if (on) {
      full.textContent = al.textContent;
      place();
    }
    full.hidden = !on;
    al.setAttribute("aria-expanded", String(on));
  };
  al.addEventListener("click", () => toggle());
  al.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") {
      e.preventDefault();
      toggle();
    } else if (e.key === "Escape") toggle(false);
  });
  full.addEventListener("click", () => toggle(false));
  return {
    /** The alarm text changed: an open panel follows it. */
    update() {
      if (!full.hidden) full.textContent = al.textContent;
    },
  };
}
