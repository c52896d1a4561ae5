// Field bounds for the page's own checks. The server is the authority, and the page takes every
// bound from it: the controller's fields (any kind) from /api/controller/kinds, which the
// server generates from the controllers' own Param records; the reference's and the load's from
// the request models in /openapi.json. The built-in table is only used for those two when the
// schema cannot be read; nothing here knows a controller field.

/** @typedef {{min?: number, max?: number, exclusiveMin?: boolean, exclusiveMax?: boolean, nullable?: boolean}} Bound */

/**
 * One settings field as GET /api/controller/kinds describes it.
 * @typedef {{name: string, type: "float"|"int"|"choice", default: any, doc: string, unit: string,
 *   nullable: boolean, required: boolean, bound: string, min?: number, min_exclusive?: boolean,
 *   max?: number, max_exclusive?: boolean, choices?: string[]}} FieldSpec
 */

/** Fallback bounds of the reference and load forms (the server issue), used without a schema. */
export const DEFAULT_BOUNDS = {
  reference: {
    amplitude_deg: { min: 0 },
    freq_hz: { min: 0.01, max: 5 },
    offset_deg: {},
    step_time_s: { min: 0 },
    freq_end_hz: { min: 0.01, max: 5 },
    chirp_duration_s: { min: 0, exclusiveMin: true },
  },
  load: {
    mass_kg: { min: 0, max: 20 },
  },
};

function resolve(spec, node) {
  let n = node;
  for (let i = 0; n && n.$ref && i < 10; i++) {
    const parts = n.$ref.replace(/^#\//, "").split("/");
    n = parts.reduce((o, p) => (o ? o[p] : undefined), spec);
  }
  return n;
}

function boundOf(spec, prop) {
  const b = {};
  const alts = prop.anyOf || prop.oneOf || [prop];
  for (const raw of alts) {
    const a = resolve(spec, raw);
    if (!a) continue;
    if (a.type === "null") {
      b.nullable = true;
      continue;
    }
    if (typeof a.minimum === "number") b.min = a.minimum;
    if (typeof a.exclusiveMinimum === "number") {
      b.min = a.exclusiveMinimum;
      b.exclusiveMin = true;
    }
    if (typeof a.maximum === "number") b.max = a.maximum;
    if (typeof a.exclusiveMaximum === "number") {
      b.max = a.exclusiveMaximum;
      b.exclusiveMax = true;
    }
  }
  return b;
}

/**
 * Bounds of a request body's number fields from an OpenAPI document.
 * @param {object} spec the parsed /openapi.json
 * @param {string} path e.g. "/api/controller"
 * @param {string} method e.g. "put"
 * @param {string[]} fields the fields wanted
 * @returns {Object<string, Bound>|null} null when the schema has no such body
 */
export function boundsFromOpenApi(spec, path, method, fields) {
  const op = spec && spec.paths && spec.paths[path] && spec.paths[path][method];
  const body = op && op.requestBody && op.requestBody.content && op.requestBody.content["application/json"];
  const schema = body && resolve(spec, body.schema);
  if (!schema || !schema.properties) return null;
  const out = {};
  for (const f of fields) {
    const p = schema.properties[f];
    if (p) out[f] = boundOf(spec, resolve(spec, p));
  }
  return out;
}

/** Human text of a bound, e.g. "> 0", "in (0, 1)", "in [0.01, 5]". */
export function describeBound(b) {
  const hasMin = typeof b.min === "number";
  const hasMax = typeof b.max === "number";
  if (hasMin && hasMax) return `in ${b.exclusiveMin ? "(" : "["}${b.min}, ${b.max}${b.exclusiveMax ? ")" : "]"}`;
  if (hasMin) return `${b.exclusiveMin ? ">" : ">="} ${b.min}`;
  if (hasMax) return `${b.exclusiveMax ? "<" : "<="} ${b.max}`;
  return "a finite number";
}

/**
 * Check one field's text against its bound.
 * @param {string} label the quantity's name as shown (e.g. "K_sw")
 * @param {string} text the input's value
 * @param {Bound} bound
 * @returns {{value: number|null, error: string}}
 */
export function checkNumber(label, text, bound = {}) {
  const s = String(text).trim();
  if (s === "") {
    if (bound.nullable) return { value: null, error: "" };
    return { value: null, error: `${label} is required (${describeBound(bound)})` };
  }
  const v = Number(s);
  if (!Number.isFinite(v)) return { value: null, error: `${label} must be a finite number` };
  const lowOk = typeof bound.min !== "number" || (bound.exclusiveMin ? v > bound.min : v >= bound.min);
  const highOk = typeof bound.max !== "number" || (bound.exclusiveMax ? v < bound.max : v <= bound.max);
  if (!lowOk || !highOk) return { value: null, error: `${label} must be ${describeBound(bound)}` };
  return { value: v, error: "" };
}

/**
 * A kinds-endpoint field's bound in this module's terms.
 * @param {FieldSpec} f
 * @returns {Bound}
 */
export function fieldBound(f) {
  const b = { nullable: !!f.nullable };
  if (typeof f.min === "number") {
    b.min = f.min;
    b.exclusiveMin = !!f.min_exclusive;
  }
  if (typeof f.max === "number") {
    b.max = f.max;
    b.exclusiveMax = !!f.max_exclusive;
  }
  return b;
}

/**
 * The short bound shown under a field, e.g. "(0, 90]", "integer [0, 40]", "(0, 2] or empty".
 * @param {FieldSpec} f
 */
export function shortBound(f) {
  if (f.type === "choice") return "";
  const b = fieldBound(f);
  let text = describeBound(b);
  if (text.startsWith("in ")) text = text.slice(3);
  if (text === "a finite number") text = "any number";
  if (f.type === "int") text = `integer ${text}`;
  return f.nullable ? `${text} or empty` : text;
}

/**
 * Check one generated field's value against the server's description of it. Messages name the
 * field and give the server's own bound text, as the server's GainError does: "NAME must be in
 * (0, 1)", "NAME must be an integer in [0, 40] ticks", "NAME is required (in (0, 90] deg)".
 * @param {FieldSpec} f
 * @param {string} text the input's value
 * @param {boolean} [badInput] the browser holds text it could not read as a number
 * @returns {{value: number|string|null, error: string}}
 */
export function checkField(f, text, badInput = false) {
  const s = String(text ?? "").trim();
  const bad = { value: null, error: `${f.name} must be ${f.bound}` };
  if (s === "" && !badInput) {
    if (f.nullable) return { value: null, error: "" };
    return { value: null, error: `${f.name} is required (${f.bound})` };
  }
  if (f.type === "choice") return (f.choices || []).includes(s) ? { value: s, error: "" } : bad;
  const v = Number(s);
  if (badInput || !Number.isFinite(v)) return bad;
  if (f.type === "int" && !Number.isInteger(v)) return bad;
  const b = fieldBound(f);
  const lowOk = typeof b.min !== "number" || (b.exclusiveMin ? v > b.min : v >= b.min);
  const highOk = typeof b.max !== "number" || (b.exclusiveMax ? v < b.max : v <= b.max);
  return lowOk && highOk ? { value: v, error: "" } : bad;
}
