// The controller's design model: shown (GET /api/model) and switched to a fitted one
// (PUT /api/model; a refusal is shown word for word, it names the field and why).

import { $, MODEL_FIELDS, fmtNum, plusMinus } from "./format.js";

/** The design-model part; `drawer` is the runs drawer (runs.js). */
export function initModel(drawer) {
  const { rs } = drawer;

  async function useModel(cand, msgEl) {
    const m = cand.model || {};
    const body = {};
    for (const f of MODEL_FIELDS) if (m[f] !== null && m[f] !== undefined) body[f] = m[f];
    const r = await drawer.call("PUT", "/api/model", body);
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
    const r = await drawer.call("GET", "/api/model");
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

  return { useModel, refreshModel, showModel };
}
