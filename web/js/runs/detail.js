// One run: its details (GET /api/runs/{id}: metrics per segment, the fit of an identification),
// its θ and e overlaid on the live or frozen charts, or the whole run viewed on the charts.

import { getToken, request } from "../api.js";
import { bodeBlock } from "./bode.js";
import {
  $,
  OVERLAY_MAX_POINTS,
  SEGMENT_HEADS,
  VIEW_MAX_POINTS,
  alignOverlay,
  chartEvents,
  controllerText,
  el,
  endedText,
  fix,
  referenceText,
  when,
} from "./format.js";
import { initReplay } from "./replay.js";
import { stepsTable } from "./steps.js";

const EXPORT_NAMES = { csv: "CSV", parquet: "Parquet", mat: "MATLAB .mat", mcap: "MCAP" };
let formatsCache = null;

/** The export formats of GET /api/runs/{id}/export, from /openapi.json (["csv"] without it). */
export function exportFormats() {
  if (!formatsCache) {
    formatsCache = request("GET", "/openapi.json")
      .then((r) => {
        const op = r.ok && r.data && r.data.paths && r.data.paths["/api/runs/{run_id}/export"];
        const prm = op && op.get && (op.get.parameters || []).find((x) => x.name === "format");
        const m = prm && /one of ([\w, .-]+)/.exec(prm.description || (prm.schema && prm.schema.description) || "");
        const list = m ? m[1].split(",").map((x) => x.trim()).filter(Boolean) : [];
        return list.length ? list : ["csv"];
      })
      .catch(() => ["csv"]);
  }
  return formatsCache;
}

/** Details, overlay and view of a run; `drawer` is the runs drawer (runs.js). */
export function initDetail(drawer) {
  const { rs, state, charts, live, ctx } = drawer;
  const replay = initReplay(drawer);

  async function showDetail(id) {
    const box = $("run-detail");
    if (rs.detailId === id && !box.hidden) {
      rs.detailId = null;
      box.hidden = true;
      drawer.renderList();
      return;
    }
    rs.detailId = id;
    const r = await drawer.call("GET", `/api/runs/${id}`);
    if (!r.ok) {
      drawer.setMsg("runs-msg", `run ${id}: ${r.message}`, true);
      return;
    }
    renderDetail(r.data);
    box.hidden = false;
    drawer.renderList();
  }

  /**
   * A download link per export format the server offers (GET /api/runs/{id}/export?format=F).
   * The formats are read from the server's own API description (the route's `format`
   * parameter: "one of csv, parquet, mat, mcap"), so a format added there shows here. Links,
   * not fetches: the browser streams the file to disk; a token goes in the query.
   */
  function exportLinks(id) {
    const p = el("p", { class: "detail-line run-exports", id: `run-exports-${id}` }, "Export: ");
    exportFormats().then((formats) => {
      const t = getToken();
      formats.forEach((f, i) => {
        if (i) p.append(" · ");
        const q = `format=${encodeURIComponent(f)}${t ? `&token=${encodeURIComponent(t)}` : ""}`;
        p.append(
          el("a", {
            class: "run-export",
            href: `/api/runs/${id}/export?${q}`,
            download: "",
            "data-format": f,
            "aria-label": `Download run ${id} as ${f}`,
            text: EXPORT_NAMES[f] || f,
          }),
        );
      });
    });
    return p;
  }

  /** The run's events (notes among them) as CSV: GET /api/runs/{id}/events.csv. */
  function eventsLink(id) {
    const t = getToken();
    const href = `/api/runs/${id}/events.csv${t ? `?token=${encodeURIComponent(t)}` : ""}`;
    const a = el("a", { class: "run-events", href, download: "", "aria-label": `Download the events of run ${id} as CSV`, text: "CSV" });
    return el("p", { class: "detail-line", id: `run-events-${id}` }, "Events and notes: ", a);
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
    body.append(exportLinks(run.id), eventsLink(run.id));
    if (run.kind !== "identify" && run.ticks) body.append(replay.replayBox(run));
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
    const steps = run.kind !== "identify" ? stepsTable(run) : null;
    if (steps) body.append(steps);
    const summary = run.summary || {};
    if (summary.identify) {
      body.append(drawer.renderFit({ fit: summary.identify, models: summary.models || [] }, "detail"));
    }
    // The Bode view (runs/bode.js), for a chirp or identification run.
    const bode = bodeBlock(drawer, run);
    if (bode) body.append(bode);
  }

  // ------------------------------------------------------------------ overlay
  async function toggleOverlay(id) {
    if (rs.overlay && rs.overlay.id === id) {
      clearOverlay();
      return;
    }
    const run = rs.runs.find((x) => x.id === id) || { id };
    drawer.setMsg("runs-msg", `loading run ${id}…`);
    let loaded;
    try {
      loaded = await drawer.loadSamples(id, ["theta", "e"], run.ticks, OVERLAY_MAX_POINTS);
    } catch (err) {
      drawer.setMsg("runs-msg", `run ${id}: ${err.message}`, true);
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
    drawer.setMsg("runs-msg", `run ${id}: ${rel.length} samples loaded${step > 1 ? ` (every ${step}th tick)` : ""}`);
    drawer.renderList();
    renderView();
  }

  function clearOverlay() {
    rs.overlay = null;
    rs.version += 1;
    charts.setOverlay(null);
    state.viewDirty = true;
    drawer.renderList();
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
    drawer.setMsg("runs-msg", `loading run ${id}…`);
    const columns = ctx.columns().filter((c) => c !== "k");
    let loaded;
    let detail;
    try {
      const [l, d] = await Promise.all([
        drawer.loadSamples(id, columns, run.ticks, VIEW_MAX_POINTS),
        drawer.call("GET", `/api/runs/${id}`),
      ]);
      loaded = l;
      detail = d.ok ? d.data : run;
    } catch (err) {
      drawer.setMsg("runs-msg", `run ${id}: ${err.message}`, true);
      return;
    }
    const { cols, step } = loaded;
    const n = cols.k.length;
    if (!n) {
      drawer.setMsg("runs-msg", `run ${id} holds no samples`, true);
      return;
    }
    const ts = typeof detail.Ts === "number" ? detail.Ts : state.ts;
    const k0 = typeof detail.k_first === "number" ? detail.k_first : cols.k[0];
    // On the charts' axis: the run's own time (k - k_first)·Ts, 0 at its first tick (not the
    // loop's clock, which says when in the server's life it ran).
    cols.x = Float64Array.from(cols.k, (k) => (k - k0) * ts);
    const events = chartEvents(detail.events, ts, k0);
    if (state.live) ctx.pause();
    const t0 = cols.x[0];
    const t1 = cols.x[n - 1];
    // Frozen like a pause, with the whole run in view and its own events as markers.
    const zoom = [t0, t1 > t0 ? t1 : t0 + 1];
    state.frozen = { cols, end: t1, zoom, events, run: { id, k_first: k0, step } };
    ctx.runSignals(detail); // the legends say what s and p̂ meant for this run's controller
    drawer.compareViewChanged(); // a compare view's extra series leave the charts
    state.viewDirty = true;
    const v = $("view-state");
    v.textContent = `RUN ${id}`;
    v.className = "view-state paused";
    const every = step > 1 ? ` (every ${step}th tick)` : "";
    drawer.setMsg("runs-msg", `run ${id} on the charts${every}; Resume live returns`);
    drawer.renderList();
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

  return { showDetail, toggleOverlay, clearOverlay, withOverlay, viewRun, renderView, runById };
}
