// The Tune dialog (issue 15): the auto-tuner over REST. Start sends POST /api/tune (a built-in
// or user preset, or a kind; plant, seed, budget, variants, optional rows and run length); the
// dialog then polls GET /api/tune/{id} and shows the evaluations out of the budget as a progress
// bar, the optimiser's iteration and the best cost so far; Cancel is DELETE /api/tune/{id}. Once
// done it shows the tuned gains beside the start's and both costs, and Apply sends the result's
// `controller` unchanged with PUT /api/controller and shows the loop's reply (the tick it took
// effect at and the settings in force). The tune itself runs offline on the twin's variants, in
// a process of the server's own; only Apply touches the loop. The dialog reads the presets each
// time it opens (a user preset saved meanwhile is offered).
//
// Self-contained: the button #btn-tune sits in the controller panel's button row; the dialog is
// built here (its elements' ids start with "tune-"). It is non-modal (show(), not showModal():
// a modal dialog makes the rest of the page inert, E-STOP with it), placed by dashboard.css under
// the header, and closed by Close or Esc, which give the focus back to Tune…. window.__pamTune exposes the last job view
// and the last Apply reply for the browser test.

import { authedRequest } from "./api.js";
import { wirePanelClose } from "./panel.js";

const POLL_MS = 400;

function el(tag, props = {}, children = []) {
  const x = document.createElement(tag);
  Object.assign(x, props);
  x.append(...children);
  return x;
}

function field(id, label, input) {
  input.id = id;
  return el("div", { className: "field" }, [el("label", { htmlFor: id, textContent: label }), input]);
}

const num = (v, digits = 4) => (typeof v === "number" && Number.isFinite(v) ? v.toPrecision(digits) : "–");

const call = authedRequest(null);

function build() {
  const preset = el("select", { title: "The built-in preset the search starts from" });
  const kind = el("select", { title: "The controller kind tuned (with no preset: from the kind's defaults)" });
  const plant = el("select", { title: "The twin whose variants score a candidate" });
  const method = el("select", { title: "Nelder-Mead from the start, or differential evolution over the box" });
  const seed = el("input", { type: "number", step: "1", min: "0", value: "1", inputMode: "numeric",
    title: "Seeds the variants' draw (and their noise) and differential evolution" });
  const budget = el("input", { type: "number", step: "1", min: "1", value: "40", inputMode: "numeric",
    title: "Candidates scored at most, the start included" });
  const variants = el("input", { type: "number", step: "1", min: "0", value: "4", inputMode: "numeric",
    title: "Variants drawn beside the nominal plant at 0 and 5 kg" });
  const cells = el("input", { type: "text", placeholder: "all six", maxLength: 200,
    title: "Table III rows, e.g. pure:0.8,mixed:0.4 (empty: all six)" });
  const duration = el("input", { type: "number", step: "any", min: "0", placeholder: "Table III's", inputMode: "decimal",
    title: "Run length per cell in s (empty: Table III's, 3 periods and at least 20 s)" });
  const model = el("select", { title: "The design model every candidate is built on: Table I, or the one the law uses now (GET /api/model, e.g. identified)" }, [
    el("option", { value: "paper", textContent: "Table I (paper)", selected: true }),
    el("option", { value: "current", textContent: "the law's now" }),
  ]);
  const start = el("button", { id: "tune-start", type: "submit", textContent: "Start tune" });
  const cancel = el("button", { id: "tune-cancel", type: "button", textContent: "Cancel tune", disabled: true });
  const close = el("button", { id: "tune-close", type: "button", textContent: "Close" });
  const bar = el("progress", { id: "tune-progress", max: 1, value: 0 });
  const status = el("p", { id: "tune-status", className: "msg", role: "status" });
  status.setAttribute("aria-live", "polite");
  const result = el("div", { id: "tune-result", className: "tune-result" });
  const apply = el("button", { id: "tune-apply", type: "button", textContent: "Apply", hidden: true,
    title: "PUT /api/controller with the tuned settings, unchanged: they take effect at the next tick" });
  const applyMsg = el("p", { id: "tune-apply-msg", className: "msg", role: "status" });
  const stale = el("p", { id: "tune-stale", className: "msg bad", role: "note", hidden: true });
  applyMsg.setAttribute("aria-live", "polite");
  const form = el("form", { id: "tune-form", method: "dialog", noValidate: true }, [
    el("h2", { id: "tune-title", textContent: "Auto-tune" }),
    el("p", { className: "tune-note", textContent: "Offline on seeded variants of the twin (the worst variant's " +
      "Table III cost); the live loop is untouched until Apply." }),
    el("div", { className: "grid3" }, [
      field("tune-preset", "Start from", preset),
      field("tune-kind", "Kind", kind),
      field("tune-plant", "Plant", plant),
      field("tune-seed", "Seed", seed),
      field("tune-budget", "Budget", budget),
      field("tune-variants", "Variants", variants),
      field("tune-cells", "Rows", cells),
      field("tune-duration", "Run (s)", duration),
      field("tune-method", "Method", method),
      field("tune-model", "Design model", model),
    ]),
    el("div", { className: "btnrow" }, [start, cancel, close]),
    el("div", { className: "tune-bar" }, [bar]),
    status,
    stale,
    result,
    el("div", { className: "btnrow" }, [apply, applyMsg]),
  ]);
  const dlg = el("dialog", { id: "dlg-tune", className: "dlg-tune" }, [form]);
  dlg.setAttribute("aria-labelledby", "tune-title");
  document.body.append(dlg);
  return { dlg, form, preset, kind, plant, method, model, seed, budget, variants, cells, duration, start, cancel,
    close, bar, status, stale, result, apply, applyMsg };
}

/** The dialog's choices from GET /api/tune/options; on a later open only the presets are
 * refreshed (`keep`: the preset chosen before), the other inputs keep what the user typed. */
function fillOptions(ui, opts, keep = null, livePlant = null) {
  const option = (value, text, selected) => el("option", { value, textContent: text, selected });
  // The plant the loop drives, when the tuner has a twin of that name; else the server's default.
  const plant = opts.plants.includes(livePlant) ? livePlant : opts.defaults.plant;
  const want = keep !== null && (keep === "" || keep in opts.presets) ? keep : opts.defaults.preset;
  const users = new Set(opts.user_presets || []);
  ui.preset.replaceChildren(
    option("", "(the kind's defaults)", want === ""),
    ...Object.entries(opts.presets).map(([n, k]) =>
      option(n, `${n} (${k}${users.has(n) ? ", yours" : ""})`, n === want)),
  );
  if (keep !== null) return;
  ui.kind.replaceChildren(option("", "(the preset's)", true), ...Object.keys(opts.kinds).map((k) => option(k, k, false)));
  ui.plant.replaceChildren(
    ...opts.plants.map((p) => option(p, p === livePlant ? `${p} (the live plant)` : p, p === plant)),
  );
  ui.method.replaceChildren(...opts.methods.map((m) => option(m, m, m === opts.defaults.method)));
  ui.seed.value = String(opts.defaults.seed);
  ui.budget.value = String(opts.defaults.budget);
  ui.budget.max = String(opts.max_budget);
  ui.variants.value = String(opts.defaults.variants);
  ui.variants.max = String(opts.max_variants);
}

/** The POST body from the form; empty optional inputs are left out (the server's defaults). */
function bodyOf(ui) {
  const b = { plant: ui.plant.value, method: ui.method.value, model: ui.model.value };
  b.preset = ui.preset.value || null;
  if (ui.kind.value) b.kind = ui.kind.value;
  const int = (s) => (s.trim() === "" ? undefined : Number(s));
  for (const [k, inp] of [["seed", ui.seed], ["budget", ui.budget], ["variants", ui.variants]]) {
    const v = int(inp.value);
    if (v !== undefined) b[k] = v;
  }
  if (ui.cells.value.trim()) b.cells = ui.cells.value.trim();
  if (ui.duration.value.trim()) b.duration_s = Number(ui.duration.value);
  return b;
}

function showProgress(ui, view) {
  const p = view.progress || {};
  ui.bar.max = Math.max(1, p.budget || 1);
  ui.bar.value = view.state === "done" ? ui.bar.max : p.evaluations || 0;
  const head = {
    running: view.phase === "starting" ? "starting the tuner…" : view.phase === "table3" ? "Table III of both…" : "tuning",
    done: "done",
    failed: "failed",
    cancelled: "cancelled",
  }[view.state] || view.state;
  const parts = [`tune ${view.id}: ${head}`, `${p.evaluations ?? 0}/${p.budget ?? "?"} evaluations`,
    `iteration ${p.iteration ?? 0}`, `best cost ${num(p.best_cost)}`, `start ${num(p.start_cost)}`];
  if (typeof view.elapsed_s === "number") parts.push(`${view.elapsed_s.toFixed(0)} s`);
  ui.status.textContent = parts.join(" · ") + (view.error && view.state === "failed" ? ` — ${view.error}` : "");
  ui.status.classList.toggle("bad", view.state === "failed");
}

function showResult(ui, res) {
  const rows = res.fields.map((f) => el("tr", {}, [
    el("th", { scope: "row", textContent: f.name }),
    el("td", { textContent: num(res.start_controller[f.name]) }),
    el("td", { textContent: num(res.controller[f.name]), className: "tune-new" }),
    el("td", { className: "tune-range", textContent: `[${f.lo}, ${f.hi}]${f.log ? " log" : ""}` }),
  ]));
  rows.push(el("tr", { className: "tune-cost" }, [
    el("th", { scope: "row", textContent: "cost" }),
    el("td", { id: "tune-start-cost", textContent: num(res.start_cost) }),
    el("td", { id: "tune-cost", textContent: num(res.cost), className: "tune-new" }),
    el("td", { className: "tune-range", textContent: res.quantile === 1 ? `worst of ${res.variants.length} variants`
      : `quantile ${res.quantile} of ${res.variants.length} variants` }),
  ]));
  const head = el("tr", {}, ["", "start", "tuned", "range"].map((t) => el("th", { scope: "col", textContent: t })));
  ui.result.replaceChildren(el("table", { id: "tune-table", className: "tune-table" }, [
    el("caption", { textContent: `${res.kind} from ${res.preset || "defaults"} on ${res.plant}, seed ${res.seed}, ` +
      `${res.n_evaluations} evaluations` }),
    el("thead", {}, [head]),
    el("tbody", {}, rows),
  ]));
}

export function initTune() {
  const btn = document.getElementById("btn-tune");
  if (!btn) return null;
  const ui = build();
  // last: the newest job view; seen: what the dialog showed of each (state, evaluations, the
  // bar); applied: the last PUT /api/controller reply.
  const me = { last: null, seen: [], applied: null, options: null, stale: false, livePlant: null };
  let timer = null;
  let jobId = null;

  const running = (on) => {
    ui.start.disabled = on;
    ui.cancel.disabled = !on;
  };

  const show = (view) => {
    me.last = view;
    showProgress(ui, view);
    me.seen.push({ id: view.id, state: view.state, evaluations: view.progress?.evaluations ?? 0,
      best_cost: view.progress?.best_cost ?? null, bar: ui.bar.value, max: ui.bar.max,
      text: ui.status.textContent });
    if (me.seen.length > 2000) me.seen.shift();
    if (view.state === "running") {
      running(true);
      return;
    }
    running(false);
    stop();
    if (view.state === "done" && view.result) {
      fresh();
      showResult(ui, view.result);
      ui.apply.hidden = false;
      ui.apply.disabled = false;
    }
  };

  const stop = () => {
    if (timer !== null) clearTimeout(timer);
    timer = null;
  };

  const poll = async () => {
    timer = null;
    if (jobId === null) return;
    const r = await call("GET", `/api/tune/${jobId}`);
    if (!r.ok) {
      ui.status.textContent = `tune ${jobId}: ${r.message}`;
      ui.status.classList.add("bad");
      running(false);
      return;
    }
    show(r.data);
    if (r.data.state === "running" && ui.dlg.open) timer = setTimeout(poll, POLL_MS);
  };

  /**
   * A finished tune's result shown again (the dialog reopened, or a page that found it on the
   * server) is stale: the loop's settings, plant or model may have changed since. Its table
   * stays for reading, Apply is disabled; a new Start tune gives a result to apply.
   */
  const markStale = () => {
    const v = me.last;
    if (!v || v.state === "running") return;
    me.stale = true;
    ui.apply.disabled = true;
    ui.result.classList.add("stale");
    ui.stale.hidden = !(v.state === "done" && v.result);
    ui.stale.textContent =
      `This is an earlier tune's result (tune ${v.id}); the loop may have changed since, so it ` +
      "cannot be applied from here. Start tune again for a result to apply.";
  };
  const fresh = () => {
    me.stale = false;
    ui.stale.hidden = true;
    ui.result.classList.remove("stale");
  };

  const open = async () => {
    const reopened = !ui.dlg.open;
    if (!ui.dlg.open) {
      ui.dlg.show();
      btn.setAttribute("aria-expanded", "true");
      ui.preset.focus();
    }
    if (reopened) markStale();
    if (!ui.start.disabled || me.options === null) {
      const first = me.options === null;
      const [r, st] = await Promise.all([
        call("GET", "/api/tune/options"),
        first ? call("GET", "/api/status") : Promise.resolve(null),
      ]);
      if (r.ok) {
        const keep = first ? null : ui.preset.value;
        me.options = r.data;
        me.livePlant = st && st.ok ? st.data.plant : me.livePlant ?? null;
        fillOptions(ui, r.data, keep, me.livePlant);
      }
    }
    // A tune may be running already (started before a reload, or by another client): follow it.
    const cur = await call("GET", "/api/tune/current");
    if (cur.ok && cur.data.id !== null && (cur.data.state === "running" || jobId === null)) {
      jobId = cur.data.id;
      show(cur.data);
      if (cur.data.state === "running") poll();
      else markStale(); // finished before this page saw it run
    }
  };

  ui.form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    fresh();
    ui.apply.hidden = true;
    ui.applyMsg.textContent = "";
    ui.result.replaceChildren();
    ui.status.classList.remove("bad");
    running(true);
    const r = await call("POST", "/api/tune", bodyOf(ui));
    if (!r.ok) {
      running(r.status === 409); // another tune runs: follow it below
      ui.status.textContent = r.message;
      ui.status.classList.add("bad");
      if (r.status === 409) open();
      return;
    }
    jobId = r.data.id;
    show(r.data);
    poll();
  });

  ui.cancel.addEventListener("click", async () => {
    if (jobId === null) return;
    ui.cancel.disabled = true;
    const r = await call("DELETE", `/api/tune/${jobId}`);
    if (r.ok) show(r.data);
    else poll();
  });

  ui.apply.addEventListener("click", async () => {
    const res = me.last && me.last.result;
    if (!res) return;
    ui.apply.disabled = true;
    const r = await call("PUT", "/api/controller", res.controller);
    me.applied = r.data;
    if (r.ok) {
      const c = r.data; // the settings in force, k (the first tick with them) and preset
      const shown = res.fields.map((f) => `${f.name} ${num(c[f.name])}`).join(", ");
      ui.applyMsg.textContent = `applied at k = ${r.data.k}: ${c.type} ${shown}`;
      ui.applyMsg.classList.remove("bad");
    } else {
      ui.applyMsg.textContent = `not applied: ${r.message}`;
      ui.applyMsg.classList.add("bad");
    }
    ui.apply.disabled = false;
  });

  wirePanelClose(ui.dlg, ui.close, btn, stop);
  btn.addEventListener("click", open);

  window.__pamTune = me; // not window.__pam: main.js sets that object whole, maybe after this
  return me;
}

initTune();
