// The runs drawer: recorded runs and what the page does with them -- their metrics
// (GET /api/runs, /api/runs/{id}), their trace CSV (/api/runs/{id}/samples.csv), a past run's
// θ and e overlaid on the charts, a recorded run viewed on the charts (paused) so that two runs
// can be compared, and an identification experiment (POST /api/identify) whose fitted model,
// with its ±, can be switched into the controller (PUT /api/model).
//
// Cost to the live drawing: none until an overlay is chosen. The past run's samples are loaded
// once (column-wise, /api/runs/{id}/samples, decimated by the server when the run is long) and
// aligned to the samples in view by run-relative tick: one merge walk per redraw over the
// window, into reused buffers; the dense-trace path builder (charts.js) then decimates for
// drawing, one min/max bar per pixel column. Importing this module does nothing by itself.
//
// The parts: runs/list.js (the list), runs/detail.js (a run's details, overlay and view on the
// charts), runs/compare.js (up to four runs side by side and on the charts), runs/identify.js
// (identification), runs/model.js (the design model), runs/format.js (what they share). This entry holds the drawer's state and wires them.

import { authedRequest } from "./api.js";
import { initCompare } from "./runs/compare.js";
import { initDetail } from "./runs/detail.js";
import { $, IDENTIFY_BOUNDS, PAGE_ROWS, decimationStep, joinPages } from "./runs/format.js";
import { initIdentify } from "./runs/identify.js";
import { initList } from "./runs/list.js";
import { initModel } from "./runs/model.js";

export {
  LIST_LIMIT,
  OVERLAY_MAX_POINTS,
  VIEW_MAX_POINTS,
  alignOverlay,
  decimationStep,
  joinPages,
  plusMinus,
} from "./runs/format.js";

/**
 * Wire the drawer.
 * @param {{
 *   state: object,
 *   charts: import("./charts.js").ChartGroup,
 *   pause: () => void,
 *   onAuth: () => void,
 *   columns: () => string[],
 * }} ctx `state` is the dashboard's (live, frozen, ts, viewDirty)
 */
export function initRuns(ctx) {
  const { state, charts } = ctx;
  const rs = {
    open: false,
    runs: [],
    detailId: null,
    overlay: null, // {id, run, rel, step, theta, e, version}
    version: 0,
    liveAnchorK: null, // tick at which the live run started
    identifyBounds: { ...IDENTIFY_BOUNDS },
    boundsLoaded: false,
    model: null,
    listTimer: null,
    identifyTimer: null,
    lastIdentify: null,
  };
  const live = { theta: new Float64Array(0), e: new Float64Array(0) };

  // ------------------------------------------------------------------ calls
  const call = authedRequest(() => ctx.onAuth());

  function setMsg(id, text, bad = false) {
    const m = $(id);
    if (!m) return;
    m.textContent = text;
    m.classList.toggle("bad", bad);
  }

  /** A run's samples, every `step`-th tick, in pages; columns as Float64Arrays. */
  async function loadSamples(id, columns, ticks, maxPoints) {
    const step = decimationStep(ticks, maxPoints);
    const pages = [];
    let offset = 0;
    while (offset !== null && offset !== undefined && pages.length < 100) {
      const q = `offset=${offset}&limit=${PAGE_ROWS}&step=${step}&columns=${columns.join(",")}`;
      const r = await call("GET", `/api/runs/${id}/samples?${q}`);
      if (!r.ok) throw new Error(r.message);
      pages.push(r.data);
      offset = r.data.next_offset;
    }
    return { cols: joinPages(pages, columns), step };
  }

  // Each part gets this object and finds the others' functions on it (bound when called).
  const drawer = { ctx, state, charts, rs, live, call, setMsg, loadSamples };
  Object.assign(drawer, initList(drawer), initDetail(drawer), initIdentify(drawer), initModel(drawer));
  Object.assign(drawer, initCompare(drawer));

  // ------------------------------------------------------------------ drawer
  function setOpen(open) {
    rs.open = open;
    $("runs-drawer").hidden = !open;
    const btn = $("btn-runs");
    btn.setAttribute("aria-expanded", String(open));
    // The drawer covers the control panel: keep the keyboard out of what cannot be seen.
    const panel = document.querySelector(".panel");
    if (panel) panel.inert = open;
    if (open) {
      drawer.refresh();
      drawer.refreshModel();
      drawer.loadIdentifyBounds();
      // An experiment started before this page was (re)opened: follow it, or show its result.
      if (!rs.lastIdentify) drawer.pollIdentify(true);
      drawer.renderView();
      $("btn-runs-refresh").focus();
    } else {
      clearTimeout(rs.listTimer);
      btn.focus();
    }
  }

  $("btn-runs").addEventListener("click", () => setOpen(true));
  $("btn-runs-close").addEventListener("click", () => setOpen(false));
  $("btn-runs-refresh").addEventListener("click", drawer.refresh);
  $("btn-overlay-clear").addEventListener("click", drawer.clearOverlay);
  document.addEventListener("keydown", (e) => {
    if (e.key === "Escape" && rs.open && !document.querySelector("dialog[open]")) setOpen(false);
  });
  $("form-identify").addEventListener("submit", (e) => {
    e.preventDefault();
    drawer.startIdentify();
  });

  /** Every event from the stream (and the back-filled history). */
  function onEvent(ev) {
    if (!ev || typeof ev !== "object") return;
    if (ev.kind === "run" && ev.action === "start" && typeof ev.k === "number") {
      if (rs.liveAnchorK === null || ev.k >= rs.liveAnchorK) rs.liveAnchorK = ev.k;
      if (rs.overlay) state.viewDirty = true;
    }
    if (ev.kind === "run" || (ev.kind === "identify" && ev.action === "done")) drawer.refreshSoon();
    if (ev.kind === "model" && rs.open) {
      if (ev.model && typeof ev.model === "object") drawer.refreshModel();
    }
    if (rs.open) drawer.renderView();
  }

  /** The view changed (pause / resume): the drawer's words follow. */
  function viewChanged() {
    drawer.compareViewChanged();
    if (rs.open) {
      drawer.renderView();
      drawer.renderList();
    }
  }

  return {
    onEvent,
    withOverlay: drawer.withOverlay,
    viewChanged,
    refresh: drawer.refresh,
    clearOverlay: drawer.clearOverlay,
    get overlay() {
      return rs.overlay;
    },
    get liveAnchorK() {
      return rs.liveAnchorK;
    },
    get runs() {
      return rs.runs;
    },
    get open() {
      return rs.open;
    },
    get compare() {
      return rs.compare.slice();
    },
  };
}
