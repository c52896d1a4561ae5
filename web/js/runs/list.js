// The runs drawer's list: the recorded runs (GET /api/runs), each with its metrics, buttons for
// its details, viewing it and overlaying it on the charts, and its CSV link.

import { getToken } from "../api.js";
import { $, LIST_LIMIT, RECORDING_REFRESH_MS, ctlName, el, endedText, fix, when } from "./format.js";
import { metaBlock } from "./meta.js";

/** The list; `drawer` is the runs drawer (runs.js): its state and the other parts' functions. */
export function initList(drawer) {
  const { rs, state } = drawer;

  async function refresh() {
    const r = await drawer.call("GET", `/api/runs?limit=${LIST_LIMIT}`);
    if (!r.ok) {
      drawer.setMsg("runs-msg", `runs: ${r.message}`, true);
      return;
    }
    rs.runs = Array.isArray(r.data.runs) ? r.data.runs : [];
    const rec = rs.runs.find((x) => x.recording);
    if (rec && typeof rec.k_first === "number" && rs.liveAnchorK === null) rs.liveAnchorK = rec.k_first;
    const total = typeof r.data.total === "number" ? r.data.total : rs.runs.length;
    const more = total > rs.runs.length ? `, newest ${rs.runs.length} listed` : "";
    const plural = total === 1 ? "" : "s";
    drawer.setMsg("runs-msg", rs.runs.length ? `${total} run${plural} recorded${more}` : "no runs recorded yet: Start one");
    renderList();
    // A run being recorded grows: its ticks and metrics are fetched again every 2 s while shown.
    clearTimeout(rs.listTimer);
    if (rs.open && rs.runs.some((x) => x.recording)) rs.listTimer = setTimeout(refresh, RECORDING_REFRESH_MS);
  }

  function refreshSoon() {
    if (!rs.open) return;
    clearTimeout(rs.listTimer);
    rs.listTimer = setTimeout(refresh, 300);
  }

  function csvHref(id) {
    const t = getToken();
    // A link streams the file to disk (a fetch would hold an hour's run in memory); it cannot
    // carry a header, so a token goes in the query as for the WebSocket.
    return `/api/runs/${id}/samples.csv${t ? `?token=${encodeURIComponent(t)}` : ""}`;
  }

  function renderList() {
    const ul = $("runs-list");
    // A label being edited is not thrown away by the 2 s refresh of a recording run.
    if (ul.querySelector(".run-meta-form")) return;
    // The list is rebuilt: keep the keyboard focus on the same control.
    const active = document.activeElement;
    const focused = active && ul.contains(active) ? active.getAttribute("aria-label") : null;
    ul.replaceChildren();
    for (const run of rs.runs) {
      const id = run.id;
      const isId = run.kind === "identify";
      const line1 = el(
        "div",
        { class: "run-l1" },
        el("b", { text: `#${id}` }),
        ` ${run.kind || "?"} · ${run.plant || "?"} · ${isId ? "open loop" : ctlName(run.controller)}`,
        el("span", { class: `run-ended ended-${run.recording ? "recording" : run.ended}`, text: endedText(run) }),
      );
      const dur = typeof run.duration_s === "number" ? `${run.duration_s.toFixed(2)} s` : "–";
      const metrics = isId
        ? "excitation, no reference"
        : `RMSE ${fix(run.rmse_deg)}° · max|e| ${fix(run.max_abs_e_deg)}°`;
      const title = `started ${run.started_at}, ${run.ticks ?? "?"} ticks`;
      const line2 = el(
        "div",
        { class: "run-l2", title },
        `${when(run.started_at)} · ${dur} · `,
        el("span", { class: "run-metrics", text: metrics }),
      );
      const isOv = rs.overlay && rs.overlay.id === id;
      const isShown = !!(state.frozen && state.frozen.run && state.frozen.run.id === id);
      const actions = el(
        "div",
        { class: "run-actions" },
        drawer.compareBox ? drawer.compareBox(run) : null, // runs/compare.js
        button("Details", `Show details of run ${id}`, () => drawer.showDetail(id), rs.detailId === id),
        button("View", `View run ${id} on the charts`, () => drawer.viewRun(id), isShown),
        button("Overlay", `Overlay run ${id} on the charts`, () => drawer.toggleOverlay(id), !!isOv),
        el("a", {
          class: "run-csv",
          href: csvHref(id),
          download: `run-${id}.csv`,
          "aria-label": `Download CSV of run ${id}`,
          text: "Download CSV",
        }),
      );
      const meta = metaBlock(run, { ...drawer, refresh });
      ul.append(el("li", { class: "run-row", "data-run": id }, line1, line2, ...meta, actions));
    }
    if (focused) {
      const labelled = Array.from(ul.querySelectorAll("[aria-label]"));
      const again = labelled.find((x) => x.getAttribute("aria-label") === focused);
      if (again) again.focus();
    }
  }

  /** A toggle-like row button: its visible text is the action, its name says which run. */
  function button(text, label, onClick, pressed) {
    const b = el("button", { type: "button", "aria-label": label, title: label, text });
    b.setAttribute("aria-pressed", String(pressed));
    b.addEventListener("click", onClick);
    return b;
  }

  return { refresh, refreshSoon, renderList };
}
