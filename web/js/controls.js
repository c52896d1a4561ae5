// The control panel's run buttons, reference and load. (The controller's form is generated from
// the server's description of every kind: ctlpanel.js.)
//
// Every field is checked in the page against the bounds the server publishes (bounds.js) and
// then by the server; whichever complains, the message appears beside the field it names.
// "Applied" is always what the server last confirmed, never what was typed.

import { AuthError, api } from "./api.js";
import { DEFAULT_BOUNDS, boundsFromOpenApi, checkNumber } from "./bounds.js";

const $ = (id) => document.getElementById(id);

/** The quantity each field sets, as named in messages. */
const LABELS = {
  kind: "Reference kind",
  amplitude_deg: "Amplitude",
  freq_hz: "Frequency",
  offset_deg: "Offset",
  step_time_s: "Step time",
  freq_end_hz: "End frequency",
  chirp_duration_s: "Sweep time",
  mass_kg: "Load mass",
};

const FORMS = {
  reference: {
    prefix: "ref-",
    selects: ["kind"],
    numbers: ["amplitude_deg", "freq_hz", "offset_deg", "step_time_s", "freq_end_hz", "chirp_duration_s"],
    msg: "ref-msg",
  },
  load: { prefix: "load-", selects: [], numbers: ["mass_kg"], msg: "load-msg" },
};

const input = (form, f) => $(FORMS[form].prefix + f);

/** Reference fields of one kind only: shown, checked and sent for that kind alone. */
const KIND_FIELDS = { step: ["step_time_s"], chirp: ["freq_end_hz", "chirp_duration_s"] };
const KIND_ONLY = Object.values(KIND_FIELDS).flat();

/** Whether a field of `form` is in use for the kind chosen now. */
function inUse(form, f) {
  if (form !== "reference" || !KIND_ONLY.includes(f)) return true;
  return (KIND_FIELDS[input("reference", "kind").value] || []).includes(f);
}

/** Show the kind's own fields (and their row only when there are any). */
function showKindFields() {
  let any = false;
  for (const f of KIND_ONLY) {
    const box = input("reference", f).closest(".field");
    box.hidden = !inUse("reference", f);
    any = any || !box.hidden;
  }
  $("ref-kind-fields").hidden = !any;
}

/** The tick at which a change takes effect, from a reply of any of the server's shapes. */
export function appliedK(data) {
  if (!data || typeof data !== "object") return undefined;
  for (const key of ["applied_at_k", "k_applied", "at_k", "effective_k", "k"]) {
    if (typeof data[key] === "number") return data[key];
  }
  return undefined;
}

function unwrap(data, key) {
  if (data && typeof data === "object" && data[key] && typeof data[key] === "object") return data[key];
  return data;
}

/**
 * Wire the run buttons, the reference and the load.
 * @param {{
 *   onApplied: (what: string, data: object) => void,
 *   onRun: () => void,
 *   onAuth: () => void,
 *   beforeStart?: () => Promise<boolean>,
 * }} hooks `beforeStart` may refuse a Start (the paper-mode question on a real rig)
 */
export function initControls(hooks) {
  const bounds = JSON.parse(JSON.stringify(DEFAULT_BOUNDS));
  const applied = { reference: null, load: null };

  function setError(form, field, text) {
    const el = $(`err-${field}`);
    const inp = input(form, field);
    if (el) el.textContent = text || "";
    if (inp) {
      if (text) inp.setAttribute("aria-invalid", "true");
      else inp.removeAttribute("aria-invalid");
    }
  }

  function setMsg(form, text, bad = false) {
    const el = $(FORMS[form].msg);
    el.textContent = text;
    el.classList.toggle("bad", bad);
  }

  function clearErrors(form) {
    const spec = FORMS[form];
    for (const f of [...spec.selects, ...spec.numbers]) setError(form, f, "");
    setMsg(form, "");
  }

  /** Field values of a form, checked; errors shown beside their fields. */
  function collect(form) {
    const spec = FORMS[form];
    const out = {};
    let ok = true;
    for (const f of spec.selects) out[f] = input(form, f).value;
    for (const f of spec.numbers) {
      if (!inUse(form, f)) {
        setError(form, f, "");
        continue;
      }
      const { value, error } = checkNumber(LABELS[f], input(form, f).value, bounds[form][f] || {});
      setError(form, f, error);
      if (error) ok = false;
      else out[f] = value;
    }
    return ok ? out : null;
  }

  function fill(form, data) {
    const spec = FORMS[form];
    for (const f of spec.selects) {
      if (data[f] !== undefined && data[f] !== null) input(form, f).value = String(data[f]).replace("-", "_");
    }
    for (const f of spec.numbers) {
      if (f in data) input(form, f).value = data[f] === null || data[f] === undefined ? "" : String(data[f]);
    }
    if (form === "reference") showKindFields();
    markDirty(form);
  }

  function markDirty(form) {
    const a = applied[form];
    const spec = FORMS[form];
    for (const f of [...spec.selects, ...spec.numbers]) {
      const el = input(form, f);
      let dirty = false;
      if (a && f in a) {
        const cur = a[f] === null || a[f] === undefined ? "" : String(a[f]);
        dirty = spec.numbers.includes(f) ? Number(el.value || NaN) !== Number(cur || NaN) && !(el.value === "" && cur === "") : el.value !== cur;
      }
      el.classList.toggle("dirty", dirty);
    }
  }

  /** Show server field messages beside their fields; the rest in the form's message line. */
  function showServerError(form, r) {
    const spec = FORMS[form];
    const known = [...spec.selects, ...spec.numbers];
    const other = [];
    for (const [f, m] of Object.entries(r.fields)) {
      if (known.includes(f)) setError(form, f, m);
      else other.push(`${f}: ${m}`);
    }
    const shown = Object.keys(r.fields).some((f) => known.includes(f));
    setMsg(form, other.length ? other.join("; ") : shown ? `rejected (HTTP ${r.status})` : r.message, true);
  }

  async function send(form, fn) {
    try {
      return await fn();
    } catch (err) {
      if (err instanceof AuthError) hooks.onAuth();
      else if (form === "run") $("run-msg").textContent = String(err);
      else setMsg(form, String(err), true);
      return null;
    }
  }

  function setApplied(form, data) {
    applied[form] = data;
    hooks.onApplied(form, data);
    const spec = FORMS[form];
    // Fields someone is editing are left alone; the others follow the server.
    const anyDirty = [...spec.selects, ...spec.numbers].some((f) => input(form, f).classList.contains("dirty"));
    if (!anyDirty) fill(form, data);
    else markDirty(form);
  }

  // --- reference
  $("form-reference").addEventListener("submit", async (e) => {
    e.preventDefault();
    clearErrors("reference");
    const body = collect("reference");
    if (!body) {
      setMsg("reference", "not sent: fix the marked fields", true);
      return;
    }
    // PUT replaces the whole reference: keep the other kinds' fields (not shown, not checked)
    // from the applied one.
    const keepFields = {};
    for (const f of KIND_ONLY) {
      if (!(f in body) && applied.reference && typeof applied.reference[f] === "number") keepFields[f] = applied.reference[f];
    }
    // A table reference (set over REST or by an experiment file) keeps its points.
    if (body.kind === "table" && applied.reference && Array.isArray(applied.reference.table)) {
      keepFields.table = applied.reference.table;
    }
    const r = await send("reference", () => api.putReference({ ...keepFields, ...body }));
    if (!r) return;
    if (!r.ok) {
      showServerError("reference", r);
      return;
    }
    const ref = unwrap(r.data, "reference");
    applied.reference = ref;
    fill("reference", ref);
    const k = appliedK(r.data);
    setMsg("reference", k === undefined ? "applied" : `applied at k=${k}`);
  });

  // --- load
  /** On a real rig the load is a label only: say so under the form (the server's note). */
  function showLoadNote(data) {
    const note = $("load-note");
    const text = data && data.simulated === false ? data.note || "real rig: the load is a label only" : "";
    note.textContent = text;
    note.hidden = !text;
  }

  async function postLoad(mass) {
    clearErrors("load");
    const r = await send("load", () => api.postLoad(mass));
    if (!r) return;
    if (!r.ok) {
      showServerError("load", r);
      return;
    }
    const d = r.data || {};
    showLoadNote(d);
    if (d.changed === false) {
      setMsg("load", `${mass} kg already in force: nothing changed`);
      return;
    }
    const k = appliedK(d);
    const label = d.simulated === false ? " recorded as a label (real rig)" : "";
    setMsg("load", `${mass} kg${label}${k === undefined ? "" : ` at k=${k}`}`);
    hooks.onRun();
  }

  $("form-load").addEventListener("submit", async (e) => {
    e.preventDefault();
    const body = collect("load");
    if (!body) return;
    await postLoad(body.mass_kg);
  });
  $("btn-load-remove").addEventListener("click", () => postLoad(0));

  // --- run
  async function run(action) {
    const msg = $("run-msg");
    let body;
    if (action === "start") {
      // A real rig with the paper's mode armed asks first (hooks.beforeStart, ctlpanel.js).
      if (hooks.beforeStart && !(await hooks.beforeStart())) {
        msg.textContent = "not started: paper mode was not confirmed";
        msg.classList.add("bad");
        return;
      }
      const label = $("run-label").value.trim();
      if (label) body = { label };
    }
    const r = await send("run", () => api.run(action, body));
    if (!r) return;
    if (!r.ok) {
      msg.textContent = `${action}: ${r.message}`;
      msg.classList.add("bad");
    } else {
      const k = appliedK(r.data);
      let text = `${action}${k === undefined ? "" : ` at k=${k}`}`;
      if (action === "start" && r.data && r.data.label) {
        text += ` · run labelled “${r.data.label}”`;
        $("run-label").value = "";
      }
      // A reset says what it kept and what it cleared (POST /api/reset's reply).
      let title = "";
      if (action === "reset" && r.data && Array.isArray(r.data.keeps)) {
        // Each line is "short name (details)": the short names here, the whole lines on hover.
        const short = (xs) => xs.map((x) => String(x).split(" (")[0]).join(", ");
        const clears = r.data.clears || [];
        text += ` · kept: ${short(r.data.keeps)} · cleared: ${short(clears)}`;
        title = `A reset kept:\n- ${r.data.keeps.join("\n- ")}\nand cleared:\n- ${clears.join("\n- ")}`;
      }
      msg.textContent = text;
      msg.title = title;
      msg.classList.remove("bad");
    }
    hooks.onRun();
  }
  for (const action of ["start", "stop", "reset"]) {
    $(`btn-${action}`).addEventListener("click", () => run(action));
  }

  // --- live checks while typing
  for (const form of Object.keys(FORMS)) {
    const spec = FORMS[form];
    for (const f of spec.numbers) {
      input(form, f).addEventListener("input", () => {
        if (!inUse(form, f)) return;
        const { error } = checkNumber(LABELS[f], input(form, f).value, bounds[form][f] || {});
        setError(form, f, error);
        markDirty(form);
      });
    }
    for (const f of spec.selects) {
      input(form, f).addEventListener("change", () => {
        if (form === "reference") {
          showKindFields();
          for (const g of KIND_ONLY) if (!inUse(form, g)) setError(form, g, "");
        }
        markDirty(form);
      });
    }
  }

  async function refresh() {
    const [r, l] = await Promise.all([api.reference(), api.load()]);
    if (r.ok) setApplied("reference", unwrap(r.data, "reference"));
    if (l.ok && l.data) {
      const m = l.data.mass_kg ?? l.data.load_kg;
      if (typeof m === "number") $("load-now").textContent = `${m.toFixed(2)} kg`;
      showLoadNote(l.data);
    }
  }

  /** Take the bounds from the server's OpenAPI document (falls back to the built-in table). */
  async function loadBounds() {
    const r = await api.openapi();
    if (!r.ok || !r.data) return;
    const sources = {
      reference: [["/api/reference", "put"]],
      load: [["/api/load", "post"]],
    };
    for (const [form, ops] of Object.entries(sources)) {
      for (const [path, method] of ops) {
        const b = boundsFromOpenApi(r.data, path, method, FORMS[form].numbers);
        if (b) {
          for (const f of FORMS[form].numbers) {
            // A field the schema leaves open keeps only the finite-number check; none of these
            // may be left empty.
            bounds[form][f] = { ...(b[f] || {}), nullable: false };
            const el = input(form, f);
            const bf = bounds[form][f];
            if (typeof bf.min === "number") el.min = String(bf.min);
            else el.removeAttribute("min");
            if (typeof bf.max === "number") el.max = String(bf.max);
            else el.removeAttribute("max");
          }
          break;
        }
      }
    }
  }

  return { refresh, loadBounds, setApplied, run, bounds };
}
