// Notes in the record (POST /api/annotations): a note at the current tick or at a clicked time,
// stored with its run as an `annotation` event, so it shows wherever events show -- a marker N
// with its text on every chart (live and in a recorded run's view), the run's events in the
// runs drawer and the exports that carry events, and events.csv.
//
// **Annotate** (the charts' toolbar) notes the current tick of the run in progress, or, while a
// recorded run is on the charts, the middle of its view. **Alt+click** on a chart notes the time
// clicked: a tick of the live run (live or paused), or a run time of the recorded run shown.
// The input is a small non-modal dialog: E-STOP stays in reach.

import { AuthError, api } from "./api.js";

const $ = (id) => document.getElementById(id);

/**
 * @param {{state: object, charts: object, onAuth: () => void}} ctx
 */
export function initAnnotate(ctx) {
  const { state, charts } = ctx;
  const dlg = $("dlg-note");
  const input = $("note-text");
  const msg = $("note-msg");
  let target = null; // the body's where: {} (now), {k}, or {run_id, t}

  const fix = (v, d = 2) => Number(v).toFixed(d);

  /** A recorded run on the charts (its view, a replay or a comparison): its id, else null. */
  const shownRun = () => (state.frozen && state.frozen.run ? state.frozen.run.id : null);

  /**
   * Open the input for a note at `where`: {} the current tick, {k} a tick of the live run,
   * {run_id, t} a run time (s) of a recorded run.
   */
  function open(where) {
    target = where;
    let text;
    if (where.run_id !== undefined) text = `In run ${where.run_id} at t = ${fix(where.t)} s (run time).`;
    else if (where.k !== undefined) text = `At t = ${fix(where.k * state.ts)} s (k = ${where.k}) of the live run.`;
    else text = "At the current tick of the run in progress.";
    $("note-where").textContent = text;
    msg.textContent = "";
    msg.classList.remove("bad");
    if (!dlg.open) {
      input.value = "";
      dlg.show(); // not modal
    }
    input.focus();
  }

  function close() {
    if (dlg.open) dlg.close();
    target = null;
  }

  $("btn-annotate").addEventListener("click", () => {
    const id = shownRun();
    if (id === null) {
      open({});
      return;
    }
    const [a, b] = charts.xRange();
    open({ run_id: id, t: Math.max(0, (a + b) / 2) });
  });

  // Alt+click on a chart: a note at that time. Capture: before uPlot's own cursor handling.
  $("charts").addEventListener(
    "click",
    (e) => {
      if (!e.altKey) return;
      if (document.body.classList.contains("view-only")) return; // a note is the operator's
      const x = charts.xAt(e);
      if (x === null) return;
      e.preventDefault();
      e.stopPropagation();
      const id = shownRun();
      if (id !== null) open({ run_id: id, t: Math.max(0, x) });
      else open({ k: Math.max(0, Math.round(x / state.ts)) });
    },
    true,
  );

  $("form-note").addEventListener("submit", async (e) => {
    e.preventDefault();
    const text = input.value;
    if (!text.trim()) {
      msg.textContent = "text: 1 to 500 characters";
      msg.classList.add("bad");
      return;
    }
    const where = target || {};
    const btn = $("btn-note-save");
    btn.disabled = true;
    try {
      const r = await api.annotate({ text, ...where });
      if (!r.ok) {
        msg.textContent = `not added: ${r.message}`;
        msg.classList.add("bad");
        return;
      }
      const ev = r.data;
      const note = String(ev.text ?? text);
      const run = $("run-msg");
      run.classList.remove("bad");
      if (ev.live) {
        // The stream brings the event (a marker on every chart); say where it went.
        run.textContent = `note added at k=${ev.k}`;
      } else {
        run.textContent = `note added to run ${ev.run_id} at t=${fix(ev.t)} s`;
        const f = state.frozen;
        if (f && f.run && f.run.id === ev.run_id) {
          // The recorded run on the charts: its marker now (a reload reads it from the run).
          f.events = [...(f.events || []), { k: ev.k, t: ev.t, kind: "annotation", text: `text=${note}`, note }];
          f.events.sort((p, q) => p.t - q.t);
          state.viewDirty = true;
        }
      }
      close();
    } catch (err) {
      if (err instanceof AuthError) ctx.onAuth();
      else {
        msg.textContent = String(err);
        msg.classList.add("bad");
      }
    } finally {
      btn.disabled = false;
    }
  });
  $("btn-note-cancel").addEventListener("click", close);
  dlg.addEventListener("keydown", (e) => {
    if (e.key === "Escape") {
      e.stopPropagation();
      e.preventDefault();
      close();
    }
  });

  return { open, close };
}
