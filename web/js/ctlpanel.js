// The controller panel, generated from the server. GET /api/controller/kinds describes every
// controller kind -- its fields with type, default, unit, bounds and meaning, which the server
// generates from the controllers' own Param records -- and GET /api/controller/presets the named
// bodies. Nothing in this file knows a kind or a field by name: the kind selector, the inputs,
// their labels and checks, and what Apply sends all come from those two answers.
//
// Apply sends PATCH with the fields that differ from the applied set (same kind) or PUT with
// the whole body (another kind); a preset, built-in or the user's own, is PUT {"preset": name}.
// "Save as preset…" saves the settings the loop runs (POST /api/controller/presets {name,
// from_current: true}); "Delete" deletes the selected user preset. A configuration with a choice
// field set to "paper" (the paper's law as printed) is confirmed in the page first on a real rig
// and then sent with ?confirm=paper, as the server requires. "Applied" is always what the
// server last confirmed, never what was typed.

import { AuthError, api } from "./api.js";
import { checkField, shortBound } from "./bounds.js";
import { appliedK } from "./controls.js";

const $ = (id) => document.getElementById(id);

/** Element ids of a field's input and its message line (prefixed: a field may be called "type"). */
export const fieldId = (name) => `ctl-f-${name}`;
export const errId = (name) => `err-ctl-${name}`;

/** The value of a choice field that selects the paper's law as printed (the contract's "paper"). */
export const PAPER = "paper";

/**
 * Whether a body runs the paper's law: one of its kind's choice fields is "paper".
 * @param {{fields: import("./bounds.js").FieldSpec[]}|undefined} kind
 * @param {object|null} body
 */
export function isPaper(kind, body) {
  if (!kind || !body) return false;
  return kind.fields.some((f) => f.type === "choice" && body[f.name] === PAPER);
}

/**
 * The controller body in a reply: "type" and the kind's fields, without the reply's extras
 * ("k", "preset").
 */
export function configOf(data, kind) {
  if (!data || typeof data !== "object") return null;
  const src = data.controller && typeof data.controller === "object" ? data.controller : data;
  if (!kind) {
    const { k, preset, ...rest } = src;
    return rest;
  }
  const out = { type: src.type };
  for (const f of kind.fields) out[f.name] = src[f.name] === undefined ? null : src[f.name];
  return out;
}

/** Two field values are the same setting (numbers by value, null and "" alike). */
export function sameValue(a, b) {
  const na = a === undefined || a === "" ? null : a;
  const nb = b === undefined || b === "" ? null : b;
  if (typeof na === "number" && typeof nb === "number") return na === nb;
  return na === nb;
}

/** What an empty nullable field means, from its doc ("...; null: sign(s)" -> "sign(s)"). */
export function nullMeaning(f) {
  const m = /null:\s*([^;]+)/.exec(f.doc || "");
  return m ? m[1].trim() : "none";
}

/** The fields of `vals` that differ from `applied` (a PATCH body). */
export function changedFields(kind, vals, applied) {
  const out = {};
  for (const f of kind.fields) {
    if (!applied || !sameValue(vals[f.name], applied[f.name])) out[f.name] = vals[f.name];
  }
  return out;
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else e.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}

const START_TEXT =
  "This is a real rig and the controller is armed in PAPER MODE (the paper's law as printed: no " +
  "anti-windup, no projection; under saturation it winds up and the command chatters between " +
  "its limits). Start the run in paper mode?";

const PAPER_TEXT =
  "This is a real rig. Paper mode runs the paper's law as printed: no anti-windup and no " +
  "projection, so under saturation the estimate winds up and the command chatters between its " +
  "limits. Apply it to the rig?";

/**
 * Wire the controller panel.
 * @param {{
 *   onApplied: (body: object, kind: object|undefined) => void,
 *   simulated: () => boolean,
 *   onAuth: () => void,
 * }} hooks
 */
export function initControllerPanel(hooks) {
  /** @type {Map<string, any>} kinds by type, in the server's order */
  const kinds = new Map();
  let presets = [];
  let defaultPreset = null;
  let applied = null; // the body the loop runs (type + fields)
  let appliedPreset = null; // its preset's name, or null
  let shownType = null; // the kind whose fields the form shows
  let pending = null; // an applied body that came before the kinds
  let presetTouched = false; // the preset selector was changed by hand since the last apply

  const form = $("form-controller");
  const typeSel = $("ctl-type");
  const presetSel = $("ctl-preset");
  const grid = $("ctl-fields");

  function setMsg(text, bad = false) {
    const m = $("ctl-msg");
    m.textContent = text;
    m.classList.toggle("bad", bad);
  }

  function setError(name, text) {
    const e = $(errId(name));
    const inp = $(fieldId(name));
    if (!e || !inp) return false;
    e.textContent = text || "";
    e.classList.toggle("bad", !!text);
    if (!text) e.textContent = e.dataset.hint || "";
    if (text) inp.setAttribute("aria-invalid", "true");
    else inp.removeAttribute("aria-invalid");
    return true;
  }

  function clearErrors() {
    const kind = kinds.get(shownType);
    if (kind) for (const f of kind.fields) setError(f.name, "");
    setMsg("");
  }

  const kindOf = (type) => kinds.get(type);

  // ------------------------------------------------------------- the form
  /** Build one input per field of `type`, holding `values`. */
  function build(type, values) {
    const kind = kinds.get(type);
    // Removing an edited input fires its "change" (blur): the old kind's inputs go first.
    grid.replaceChildren();
    shownType = type;
    typeSel.value = type;
    if (!kind) return;
    for (const f of kind.fields) {
      const id = fieldId(f.name);
      const hint = shortBound(f);
      const title = `${f.doc}${f.unit ? ` (${f.unit})` : ""}; ${f.bound}`;
      // The unit is part of the label's accessible name; on screen it sits inside the input.
      const label = el(
        "label",
        { for: id, title },
        f.name,
        f.unit ? el("span", { class: "sr-only", text: ` (${f.unit})` }) : null,
      );
      let input;
      if (f.type === "choice") {
        input = el("select", { id, name: f.name, title });
        if (f.nullable) input.append(el("option", { value: "", text: `– ${nullMeaning(f)}` }));
        for (const c of f.choices || []) input.append(el("option", { value: c, text: c }));
      } else {
        input = el("input", {
          id,
          name: f.name,
          type: "number",
          step: f.type === "int" ? "1" : "any",
          inputmode: f.type === "int" ? "numeric" : "decimal",
          title,
          placeholder: f.nullable ? nullMeaning(f) : null,
          min: typeof f.min === "number" ? f.min : null,
          max: typeof f.max === "number" ? f.max : null,
        });
      }
      input.setAttribute("aria-describedby", errId(f.name));
      input.dataset.field = f.name;
      let box = input;
      if (f.unit && f.type !== "choice") {
        const unit = el("span", { class: "unit-suffix", "aria-hidden": "true", text: f.unit });
        box = el("div", { class: "with-unit" }, input, unit);
        input.style.paddingRight = `${Math.round(6 + 5.6 * f.unit.length)}px`;
      }
      const err = el("span", { class: "err hint", id: errId(f.name), "aria-live": "polite", text: hint });
      err.dataset.hint = hint;
      input.addEventListener("input", () => {
        if (f.type !== "choice") {
          const { error } = checkField(f, input.value, input.validity.badInput);
          setError(f.name, error);
        }
        markDirty();
      });
      input.addEventListener("change", () => markDirty());
      grid.append(el("div", { class: "field", "data-field": f.name }, label, box, err));
    }
    fill(values);
  }

  function fill(values) {
    const kind = kinds.get(shownType);
    if (!kind || !values) return;
    for (const f of kind.fields) {
      const inp = $(fieldId(f.name));
      if (!inp) continue;
      const v = values[f.name];
      inp.value = v === null || v === undefined ? "" : String(v);
      setError(f.name, "");
    }
    markDirty();
  }

  /** The form's values, checked; errors shown beside their fields. */
  function collect() {
    const kind = kinds.get(shownType);
    if (!kind) return null;
    const out = { type: shownType };
    let ok = true;
    for (const f of kind.fields) {
      const inp = $(fieldId(f.name));
      const { value, error } = checkField(f, inp.value, !!(inp.validity && inp.validity.badInput));
      setError(f.name, error);
      if (error) ok = false;
      else out[f.name] = value;
    }
    return ok ? out : null;
  }

  /** Tint what differs from the applied set; every field of another kind is new. */
  function markDirty() {
    const kind = kinds.get(shownType);
    const otherKind = !applied || applied.type !== shownType;
    typeSel.classList.toggle("dirty", !!applied && otherKind);
    if (!kind) return;
    for (const f of kind.fields) {
      const inp = $(fieldId(f.name));
      if (!inp) continue; // being built
      let dirty = otherKind;
      if (!otherKind) {
        const { value, error } = checkField(f, inp.value, !!(inp.validity && inp.validity.badInput));
        dirty = error ? true : !sameValue(value, applied[f.name]);
      }
      inp.classList.toggle("dirty", dirty);
    }
  }

  const isDirty = () =>
    typeSel.classList.contains("dirty") || grid.querySelector(".dirty") !== null;

  // ------------------------------------------------------------- applied set, preset, warning
  function showPreset() {
    const now = $("ctl-now");
    now.textContent = appliedPreset ? `preset ${appliedPreset}` : applied ? "custom" : "";
    now.title = appliedPreset
      ? "The loop runs this preset's body unchanged"
      : "The loop runs settings that are no preset's body";
    if (!presetTouched) presetSel.value = appliedPreset || "";
    showPresetDesc();
  }

  function showPresetDesc() {
    const p = presets.find((x) => x.name === presetSel.value);
    const d = $("ctl-preset-desc");
    let text = p ? p.description || (p.builtin ? "" : "your preset") : "the settings the loop runs are not a preset";
    if (!p && appliedPreset && !presetSel.value) {
      text = `preset ${appliedPreset} is no longer saved; the loop still runs its settings`;
    }
    if (p && p.problem) text = `cannot be applied: ${p.problem}`;
    d.textContent = text;
    d.title = d.textContent;
    $("btn-preset").disabled = !p || !!p.problem;
    $("btn-preset-delete").disabled = !p || p.builtin !== false;
  }

  /** The preset selector: the built-in presets, then the user's own in their group. */
  function renderPresets() {
    presetSel.replaceChildren(el("option", { value: "", text: "(custom)", disabled: true }));
    const mine = el("optgroup", { label: "your presets" });
    for (const x of presets) {
      const text = x.name === defaultPreset ? `${x.name} (default)` : x.name;
      const opt = el("option", { value: x.name, title: x.description || x.name, text });
      if (x.builtin === false) mine.append(opt);
      else presetSel.append(opt);
    }
    if (mine.childElementCount) presetSel.append(mine);
  }

  async function reloadPresets() {
    const p = await api.presets();
    if (p.ok && p.data && Array.isArray(p.data.presets)) {
      presets = p.data.presets;
      defaultPreset = p.data.default ?? null;
      renderPresets();
    }
  }

  function showPaper() {
    const paper = isPaper(kinds.get(applied && applied.type), applied);
    $("paper-warning").hidden = !paper;
    $("paper-flag").hidden = !paper;
    document.body.classList.toggle("paper-mode", paper);
  }

  /**
   * The server's controller (a GET, a reply, an event or the status): the form follows it
   * unless someone is editing (force: a reply to this page's own Apply).
   */
  function setApplied(data, { force = false, preset } = {}) {
    if (!data || typeof data !== "object") return;
    if (!kinds.size) {
      pending = { data, preset };
      return;
    }
    const src = data.controller && typeof data.controller === "object" ? data.controller : data;
    const kind = kinds.get(src.type);
    const body = configOf(src, kind);
    if (preset !== undefined) appliedPreset = preset;
    else if ("preset" in src) appliedPreset = src.preset ?? null;
    // Someone is editing when the form differs from the set applied so far (none yet: the form
    // holds placeholders).
    const editing = applied !== null && isDirty();
    applied = body;
    hooks.onApplied(body, kind);
    if (!force && editing) markDirty();
    // The same kind keeps its inputs (and the focus): only the values change.
    else if (shownType === body.type && grid.childElementCount) fill(body);
    else build(body.type, body);
    showPreset();
    showPaper();
  }

  /** The preset the status reports (it may change without a controller event). */
  function setPreset(name) {
    if (name === undefined || (name ?? null) === appliedPreset) return;
    appliedPreset = name ?? null;
    showPreset();
  }

  // ------------------------------------------------------------- paper-mode confirmation
  let confirmResolve = null;
  let confirmFrom = null; // the element that had the focus, given it back after the answer
  const dlg = $("dlg-paper");

  /** Ask in the page (non-modal: E-STOP stays in reach); resolves true on the OK button. */
  function confirmPaper(text, okText = "Apply paper mode") {
    if (confirmResolve) confirmResolve(false);
    else confirmFrom = document.activeElement;
    $("dlg-paper-text").textContent = text;
    $("btn-paper-ok").textContent = okText;
    return new Promise((resolve) => {
      confirmResolve = resolve;
      dlg.show();
      $("btn-paper-cancel").focus();
    });
  }

  function answer(ok) {
    dlg.close();
    const r = confirmResolve;
    confirmResolve = null;
    if (confirmFrom && confirmFrom.isConnected) confirmFrom.focus();
    confirmFrom = null;
    if (r) r(ok);
  }
  $("btn-paper-ok").addEventListener("click", () => answer(true));
  $("btn-paper-cancel").addEventListener("click", () => answer(false));
  dlg.addEventListener("cancel", (e) => {
    e.preventDefault();
    answer(false);
  });
  dlg.addEventListener("keydown", (e) => {
    if (e.key !== "Escape") return;
    e.stopPropagation(); // Esc answers this question only (not the runs drawer under it)
    answer(false);
  });

  // ------------------------------------------------------------- sending
  function showServerError(r) {
    const other = [];
    let shown = false;
    for (const [f, m] of Object.entries(r.fields)) {
      if (setError(f, m)) shown = true;
      else other.push(`${f}: ${m}`);
    }
    setMsg(other.length ? other.join("; ") : shown ? `rejected (HTTP ${r.status})` : r.message, true);
  }

  /**
   * Send a controller change, with the paper-mode confirmation a real rig needs.
   * @param {(confirm: boolean) => Promise<any>} call
   * @param {boolean} paper the resulting configuration runs the paper's law
   * @param {string} what the message's first words ("applied", "preset hardware applied")
   */
  async function send(call, paper, what) {
    try {
      let confirmed = false;
      if (paper && !hooks.simulated()) {
        confirmed = await confirmPaper(PAPER_TEXT);
        if (!confirmed) {
          setMsg("not sent: paper mode was not confirmed");
          return;
        }
      }
      let r = await call(confirmed);
      if (!r.ok && r.status === 409 && !confirmed && /confirm/i.test(r.message)) {
        // The server asks for the confirmation (a real rig): ask in its own words.
        if (!(await confirmPaper(r.message))) {
          setMsg(`not sent: ${r.message}`, true);
          return;
        }
        r = await call(true);
      }
      if (!r.ok) {
        showServerError(r);
        return;
      }
      presetTouched = false;
      setApplied(r.data, { force: true });
      const k = appliedK(r.data);
      setMsg(k === undefined ? what : `${what} at k=${k}`);
    } catch (err) {
      if (err instanceof AuthError) hooks.onAuth();
      else setMsg(String(err), true);
    }
  }

  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    clearErrors();
    const kind = kinds.get(shownType);
    const vals = collect();
    if (!kind || !vals) {
      setMsg("not sent: fix the marked fields", true);
      return;
    }
    if (!applied || applied.type !== shownType) {
      await send((c) => api.putController(vals, c), isPaper(kind, vals), "applied");
      return;
    }
    const body = changedFields(kind, vals, applied);
    if (!Object.keys(body).length) {
      setMsg("nothing to apply: the fields hold the applied set");
      return;
    }
    await send((c) => api.patchController(body, c), isPaper(kind, { ...applied, ...body }), "applied");
  });

  $("btn-revert").addEventListener("click", () => {
    clearErrors();
    if (!applied) return;
    presetTouched = false;
    build(applied.type, applied);
    showPreset();
    setMsg("fields restored to the applied set");
  });

  typeSel.addEventListener("change", () => {
    const type = typeSel.value;
    const kind = kinds.get(type);
    if (!kind) return;
    setMsg("");
    build(type, applied && applied.type === type ? applied : kind.defaults);
  });

  presetSel.addEventListener("change", () => {
    presetTouched = true;
    showPresetDesc();
  });

  $("btn-preset").addEventListener("click", async () => {
    const p = presets.find((x) => x.name === presetSel.value);
    if (!p) return;
    clearErrors();
    const paper = isPaper(kinds.get(p.body && p.body.type), p.body);
    await send((c) => api.putController({ preset: p.name }, c), paper, `preset ${p.name} applied`);
  });

  // ------------------------------------------------------------- user presets
  // "Save as preset…" opens a small non-modal dialog (E-STOP stays in reach) for the name.
  const dlgPreset = $("dlg-preset");
  const saveMsg = (text, bad = false) => {
    $("preset-save-msg").textContent = text;
    $("preset-save-msg").classList.toggle("bad", bad);
  };
  $("btn-preset-new").addEventListener("click", () => {
    saveMsg("");
    dlgPreset.show();
    $("ctl-preset-name").focus();
  });
  $("btn-preset-save-cancel").addEventListener("click", () => dlgPreset.close());
  dlgPreset.addEventListener("keydown", (e) => {
    if (e.key !== "Escape") return;
    e.stopPropagation(); // Esc closes this dialog only (not the runs drawer under it)
    dlgPreset.close();
  });
  $("form-preset").addEventListener("submit", async (e) => {
    e.preventDefault();
    const name = $("ctl-preset-name").value.trim();
    if (!name) {
      saveMsg("give the preset a name", true);
      return;
    }
    try {
      const r = await api.savePreset({ name, from_current: true });
      if (!r.ok) {
        saveMsg(`not saved: ${r.message}`, true);
        return;
      }
      await reloadPresets();
      $("ctl-preset-name").value = "";
      dlgPreset.close();
      presetSel.value = appliedPreset || "";
      showPresetDesc();
      setMsg(`saved preset ${name} (the settings the loop runs)`);
    } catch (err) {
      if (err instanceof AuthError) hooks.onAuth();
      else saveMsg(String(err), true);
    }
  });

  $("btn-preset-delete").addEventListener("click", async () => {
    const p = presets.find((x) => x.name === presetSel.value);
    if (!p || p.builtin !== false) return;
    try {
      const r = await api.deletePreset(p.name);
      if (!r.ok) {
        setMsg(`not deleted: ${r.message}`, true);
        return;
      }
      presetTouched = false;
      await reloadPresets();
      showPreset();
      setMsg(`deleted preset ${p.name}`);
    } catch (err) {
      if (err instanceof AuthError) hooks.onAuth();
      else setMsg(String(err), true);
    }
  });

  /**
   * Before Start: on a real rig with the paper's mode armed, ask in the page first.
   * @returns {Promise<boolean>} true to start
   */
  async function confirmStart() {
    const paper = isPaper(kinds.get(applied && applied.type), applied);
    if (!paper || hooks.simulated()) return true;
    return confirmPaper(START_TEXT, "Start in paper mode");
  }

  // ------------------------------------------------------------- loading
  /** Fetch the kinds and presets and build the selectors (once, before the stream starts). */
  async function load() {
    const [k, p] = await Promise.all([api.kinds(), api.presets()]);
    if (!k.ok || !k.data || !Array.isArray(k.data.kinds)) {
      setMsg(`the server does not describe its controllers (GET /api/controller/kinds: ${k.message})`, true);
      return;
    }
    kinds.clear();
    typeSel.replaceChildren();
    for (const kind of k.data.kinds) {
      kinds.set(kind.type, kind);
      const text = `${kind.type} · ${kind.title}`;
      typeSel.append(el("option", { value: kind.type, title: kind.title, text }));
    }
    if (p.ok && p.data && Array.isArray(p.data.presets)) {
      presets = p.data.presets;
      defaultPreset = p.data.default ?? null;
    }
    renderPresets();
    const first = k.data.kinds[0];
    if (!shownType && first) build(first.type, first.defaults);
    if (pending) {
      const { data, preset } = pending;
      pending = null;
      setApplied(data, { preset });
    } else {
      showPreset();
    }
  }

  async function refresh() {
    const r = await api.controller();
    if (r.ok) setApplied(r.data);
  }

  return {
    load,
    refresh,
    reloadPresets,
    setApplied,
    setPreset,
    kindOf,
    isDirty,
    confirmStart,
    get applied() {
      return applied;
    },
  };
}
