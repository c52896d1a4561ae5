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
