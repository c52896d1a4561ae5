// The identification experiment (POST /api/identify, polled by GET): its form with the bounds
// from the OpenAPI schema, its progress, and the fit with the models it offers the law.

import { boundsFromOpenApi, checkNumber } from "../bounds.js";
import { $, IDENTIFY_LABELS, IDENTIFY_POLL_MS, MODEL_NAMES, el, fix, plusMinus } from "./format.js";

/** The identification part; `drawer` is the runs drawer (runs.js). */
export function initIdentify(drawer) {
  const { rs, state } = drawer;

  async function loadIdentifyBounds() {
    if (rs.boundsLoaded) return;
    rs.boundsLoaded = true;
    const r = await drawer.call("GET", "/openapi.json");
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
      drawer.setMsg("ident-msg", "not sent: fix the marked fields", true);
      return;
    }
    $("btn-identify").disabled = true;
    const r = await drawer.call("POST", "/api/identify", body);
    if (!r.ok) {
      $("btn-identify").disabled = false;
      for (const [f, m] of Object.entries(r.fields)) if (f in IDENTIFY_LABELS) fieldError(f, m);
      // The server's own words: e.g. "a run is in progress: stop it before identifying".
      drawer.setMsg("ident-msg", r.message, true);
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
      drawer.setMsg("ident-msg", `identifying: ${what} from k=${job?.k_start ?? "?"}…`);
      $("btn-identify").disabled = true;
      rs.identifyTimer = setTimeout(() => pollIdentify(), IDENTIFY_POLL_MS);
      return;
    }
    $("btn-identify").disabled = false;
    if (job.state === "failed") {
      drawer.setMsg("ident-msg", `identification failed: ${job.error || "?"}`, true);
    } else if (job.state === "done" && job.result) {
      const res = job.result;
      const rec = res.recommended
        ? `recommended: ${MODEL_NAMES[res.recommended] || res.recommended}`
        : "no model passes the checks";
      drawer.setMsg("ident-msg", `done: run ${res.run_id ?? "?"} · fit ${fix(res.fit?.fit_percent, 1)} % · ${rec}`);
      const box = $("ident-result");
      box.replaceChildren(renderFit(res, "ident"));
      drawer.refreshSoon();
    }
  }

  async function pollIdentify(quiet = false) {
    const r = await drawer.call("GET", "/api/identify");
    if (quiet && (!r.ok || !r.data || r.data.state === "idle")) return;
    if (!r.ok) {
      drawer.setMsg("ident-msg", `identify: ${r.message}`, true);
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
      btn.addEventListener("click", () => drawer.useModel(cand, msgEl));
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

  return { loadIdentifyBounds, startIdentify, onIdentify, pollIdentify, renderFit };
}
