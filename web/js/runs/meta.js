// A run's label and notes in the runs drawer's list: shown under the run's line with what it
// started with (controller kind, mode, preset, key gains: GET /api/runs), and edited in place
// (PATCH /api/runs/{id} {"label", "notes"}). The bounds are the server's; it says what it refuses.

import { el } from "./format.js";

/** The longest label and notes the server takes (server/schemas.py RunMetaIn). */
export const LABEL_MAX = 80;
export const NOTES_MAX = 4000;

/** "asmc paper · preset paper · k_sw=0.5 alpha=0.1" from a listed run. */
export function settingsText(run) {
  const kind = run.controller_type || (run.controller && run.controller.type) || "?";
  const parts = [run.mode ? `${kind} ${run.mode}` : kind];
  parts.push(run.preset ? `preset ${run.preset}` : "custom");
  const gains = Object.entries(run.key_gains || {})
    .map(([k, v]) => `${k}=${v === null ? "–" : v}`)
    .join(" ");
  if (gains) parts.push(gains);
  return parts.join(" · ");
}

/**
 * The run's settings line, its label and notes, and an Edit button opening a small form.
 * @param {object} run a run of GET /api/runs
 * @param {{call: Function, setMsg: Function, refresh: Function}} drawer
 */
export function metaBlock(run, drawer) {
  const id = run.id;
  const settings = el("div", { class: "run-l3", title: "what the run started with", text: settingsText(run) });
  const label = el("span", { class: "run-label", text: run.label || "" });
  const notes = el("div", { class: "run-notes", text: run.notes || "" });
  notes.hidden = !run.notes;
  const edit = el("button", {
    type: "button",
    class: "run-edit",
    "aria-label": `Edit label of run ${id}`,
    title: `Edit the label and notes of run ${id}`,
    text: run.label ? "Edit" : "Label",
  });
  const box = el("div", { class: "run-meta" }, label, edit, notes);
  edit.addEventListener("click", () => {
    const lab = el("input", {
      type: "text",
      maxlength: LABEL_MAX,
      "aria-label": `Label of run ${id}`,
      placeholder: "label (one line)",
    });
    lab.value = run.label || "";
    const txt = el("textarea", { rows: 3, maxlength: NOTES_MAX, "aria-label": `Notes of run ${id}`, placeholder: "notes" });
    txt.value = run.notes || "";
    const save = el("button", { type: "submit", "aria-label": `Save label of run ${id}`, text: "Save" });
    const cancel = el("button", { type: "button", text: "Cancel" });
    const msg = el("span", { class: "msg", role: "status" });
    const form = el("form", { class: "run-meta-form" }, lab, txt, save, cancel, msg);
    cancel.addEventListener("click", () => form.replaceWith(box));
    form.addEventListener("submit", async (e) => {
      e.preventDefault();
      const r = await drawer.call("PATCH", `/api/runs/${id}`, { label: lab.value, notes: txt.value });
      if (!r.ok) {
        msg.textContent = r.message;
        msg.classList.add("bad");
        return;
      }
      run.label = r.data.label;
      run.notes = r.data.notes;
      form.replaceWith(box);
      await drawer.refresh(); // the list as stored; then say so (refresh writes runs-msg too)
      drawer.setMsg("runs-msg", `run ${id}: label and notes saved`);
    });
    box.replaceWith(form);
    lab.focus();
  });
  return [settings, box];
}
