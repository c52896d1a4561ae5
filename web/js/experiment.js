// The experiment panel: a declarative experiment (the body of POST /api/experiments, the JSON form
// of an experiment file: controller, reference, duration_s, events at t or run tick k) pasted or
// loaded from a .json file, run live, and followed: run time against duration, the next event,
// and each event with the run tick it was applied at (GET /api/experiments/current, polled while
// it runs and again on every event of the stream), then the recorded run's id. A body the server
// refuses shows its 422 message, which names the entry (events[1].load.mass_kg, ...).
//
// The panel is a non-modal dialog made here (the page holds only its button, #btn-experiment), so
// the charts stay in view while the experiment runs.

import { authedRequest } from "./api.js";
import { el, fix } from "./runs/format.js";

/** How often the panel asks for the experiment's progress while it runs (ms). */
export const EXPERIMENT_POLL_MS = 200;

/** Where the text area's starting point comes from: a load at 1 s and a gain change at 2 s (the
 * server's example, so the page names no controller field). */
export const EXPERIMENT_EXAMPLE_PATH = "/api/experiments/example";

/** "load mass_kg=2" from an event of GET /api/experiments/current. */
export function eventText(ev) {
  const v = ev.value && typeof ev.value === "object" ? ev.value : {};
  const parts = Object.entries(v).map(([key, x]) => `${key}=${typeof x === "object" ? JSON.stringify(x) : x}`);
  return [ev.kind, ...parts].join(" ");
}

/**
 * Wire the panel to its button.
 * @param {{onAuth: () => void}} ctx
 */
export function initExperiment(ctx) {
  const st = { body: null, current: null, timer: null, runId: null, polling: false };
  const dlg = el("dialog", { id: "dlg-experiment", class: "dlg-experiment", "aria-labelledby": "dlg-experiment-title" });
  const text = el("textarea", {
    id: "exp-text",
    rows: "10",
    spellcheck: "false",
    "aria-label": "Experiment JSON",
    title: "The experiment as JSON: controller, reference, duration_s, events (each t in s or k in run ticks, and one of load, controller, reference, estop)",
  });
  let exampleAsked = false;
  async function loadExample() {
    if (exampleAsked || text.value) return;
    exampleAsked = true;
    const r = await call("GET", EXPERIMENT_EXAMPLE_PATH);
    if (r.ok && !text.value) text.value = JSON.stringify(r.data, null, 2);
  }
  const file = el("input", { id: "exp-file", type: "file", accept: ".json,application/json", "aria-label": "Load an experiment file (JSON)" });
  const runBtn = el("button", { id: "btn-exp-run", type: "button", text: "Run experiment" });
  const closeBtn = el("button", { id: "btn-exp-close", type: "button", text: "Close" });
  const msg = el("p", { id: "exp-msg", class: "msg", role: "status", "aria-live": "polite" });
  const bar = el("progress", { id: "exp-progress", max: "1", value: "0", "aria-label": "Experiment progress" });
  const progress = el("p", { id: "exp-status", class: "exp-status" });
  const next = el("p", { id: "exp-next", class: "exp-status" });
  const list = el("ol", { id: "exp-events", class: "exp-events", "aria-label": "Experiment events" });
  dlg.append(
    el("h2", { id: "dlg-experiment-title", text: "Experiment" }),
    el("label", { for: "exp-file", class: "label-like", text: "Load a file (JSON), or paste or edit below" }),
    file,
    text,
    el("div", { class: "btnrow" }, runBtn, closeBtn),
    msg,
    bar,
    progress,
    next,
    list,
  );
  document.body.append(dlg);

  const btn = document.getElementById("btn-experiment");
  btn.addEventListener("click", () => {
    if (dlg.open) dlg.close();
    else {
      dlg.show();
      loadExample();
    }
    btn.setAttribute("aria-expanded", String(dlg.open));
  });
  closeBtn.addEventListener("click", () => {
    dlg.close();
    btn.setAttribute("aria-expanded", "false");
  });
  // Non-modal, so the browser does not close it on Esc: the panel does (and only it, not the
  // runs drawer under it), and gives the focus back to its button.
  dlg.addEventListener("keydown", (e) => {
    if (e.key !== "Escape") return;
    e.stopPropagation();
    dlg.close();
    btn.setAttribute("aria-expanded", "false");
    btn.focus();
  });
  file.addEventListener("change", async () => {
    const f = file.files && file.files[0];
    if (!f) return;
    text.value = await f.text();
    setMsg(`loaded ${f.name}`);
  });
  runBtn.addEventListener("click", run);

  function setMsg(t, bad = false) {
    msg.textContent = t;
    msg.classList.toggle("bad", bad);
  }

  const call = authedRequest(() => ctx.onAuth());

  async function run() {
    let body;
    try {
      body = JSON.parse(text.value);
    } catch (err) {
      setMsg(`not JSON: ${err.message}`, true);
      return;
    }
    if (!body || typeof body !== "object" || Array.isArray(body)) {
      setMsg("the experiment must be a JSON object", true);
      return;
    }
    runBtn.disabled = true;
    setMsg("sending…");
    const r = await call("POST", "/api/experiments", body);
    runBtn.disabled = false;
    if (!r.ok) {
      const m = r.data && typeof r.data === "object" && r.data.message ? r.data.message : r.message;
      setMsg(`refused (${r.status}): ${m}`, true);
      return;
    }
    st.body = body;
    st.runId = r.data.run_id;
    setMsg(`running: run ${r.data.run_id} from k=${r.data.k_start}, ${r.data.n_ticks} ticks`);
    render(r.data);
    poll();
  }

  /** Follow the experiment until it has ended and its run is in the database. */
  async function poll() {
    clearTimeout(st.timer);
    if (st.polling) return;
    st.polling = true;
    let cur = null;
    try {
      const r = await call("GET", "/api/experiments/current");
      cur = r.ok && r.data ? r.data.experiment : null;
    } finally {
      st.polling = false;
    }
    if (!cur || cur.run_id !== st.runId) return; // another experiment, or none
    render(cur);
    if (cur.state === "running" || cur.db_run_id === null || cur.db_run_id === undefined) {
      st.timer = setTimeout(poll, EXPERIMENT_POLL_MS);
    }
  }

  function render(cur) {
    st.current = cur;
    const Ts = cur.n_ticks > 0 ? cur.duration_s / cur.n_ticks : 0.005;
    const done = typeof cur.run_ticks_done === "number" ? cur.run_ticks_done : 0;
    bar.max = cur.n_ticks || 1;
    bar.value = done;
    const t = typeof cur.t === "number" ? cur.t : done * Ts;
    let s = `run time ${fix(t, 2)} / ${fix(cur.duration_s, 2)} s (run tick ${done} of ${cur.n_ticks})`;
    if (cur.state === "ended") {
      s += ` · ended: ${cur.ended}${cur.reason ? ` (${cur.reason})` : ""}`;
      if (!msg.classList.contains("bad")) setMsg(`run ${cur.run_id} ended: ${cur.ended}`);
      if (typeof cur.db_run_id === "number") s += ` · recorded as run ${cur.db_run_id}`;
    } else if (cur.state === "running") {
      s += " · running";
    }
    progress.textContent = s;
    const events = Array.isArray(cur.events) ? cur.events : [];
    const pending = events.find((e) => e.applied_k === null || e.applied_k === undefined);
    next.textContent = pending
      ? `next event: ${eventText(pending)} at t=${fix(pending.t)} s (run tick ${pending.k})`
      : events.length
        ? "next event: none (all applied)"
        : "no events";
    // The server shows a window of a long schedule (events_from.., of events_total).
    const from = typeof cur.events_from === "number" ? cur.events_from : 0;
    const total = typeof cur.events_total === "number" ? cur.events_total : events.length;
    if (total > events.length) {
      next.textContent +=
        ` · events ${from + 1}-${from + events.length} of ${total} shown` +
        ` (${cur.events_applied ?? 0} applied)`;
    }
    list.replaceChildren(
      ...events.map((e, i) => {
        const applied = e.applied_k !== null && e.applied_k !== undefined;
        return el("li", {
          class: applied ? "exp-ev applied" : "exp-ev",
          "data-index": typeof e.index === "number" ? e.index : from + i,
          "data-applied-k": applied ? e.applied_k : null,
          text:
            `${eventText(e)} · due at run tick ${e.k} (t=${fix(e.t)} s) · ` +
            (applied ? `applied at run tick ${e.applied_k}` : "pending"),
        });
      }),
    );
  }

  /** Every event of the stream: while an experiment is followed, ask for its progress again. */
  function onEvent(ev) {
    if (!ev || typeof ev !== "object" || st.runId === null) return;
    const cur = st.current;
    if (cur && cur.state === "ended" && typeof cur.db_run_id === "number") return;
    if (["load", "controller", "reference", "run", "safety"].includes(ev.kind)) poll();
  }

  return {
    onEvent,
    get current() {
      return st.current;
    },
  };
}
