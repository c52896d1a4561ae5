// REST client for the server's /api (docs/design.md section 5). The page talks to the server only
// through this module and stream.js.
//
// A token, when the server wants one, comes from ?token= in the page's URL (then kept in
// sessionStorage and removed from the address bar) or from the token dialog. REST sends it as a
// bearer header; the WebSocket, which cannot carry headers from a browser, as ?token=.

const TOKEN_KEY = "pam_token";

// Who this page is (server/api/access.py): a session id per browser tab (sessionStorage: a
// reload keeps it, another tab gets its own) and the operator's name (localStorage: asked once,
// shared by the browser's tabs, editable in the header). Every REST request carries both as
// X-PAM-Session / X-PAM-Name; the control lock and the `by` of every change read them. The
// stream (/ws) changes nothing and carries neither.
const SESSION_KEY = "pam_session";
const NAME_KEY = "pam_operator";
export const DEFAULT_NAME = "operator";
const NAME_MAX = 64;

function randomId() {
  const a = new Uint8Array(9);
  crypto.getRandomValues(a);
  return Array.from(a, (b) => b.toString(16).padStart(2, "0")).join("");
}

/** This tab's session id (made once per tab, kept across reloads). */
export function sessionId() {
  let s = sessionStorage.getItem(SESSION_KEY);
  if (!s || !/^[A-Za-z0-9_.:@-]{1,64}$/.test(s)) {
    s = `tab-${randomId()}`;
    sessionStorage.setItem(SESSION_KEY, s);
  }
  return s;
}

/** The operator's name, or null when none was chosen yet. */
export function storedName() {
  return localStorage.getItem(NAME_KEY);
}

/** The operator's name as sent (the default until one is chosen). */
export function operatorName() {
  return storedName() || DEFAULT_NAME;
}

/**
 * Keep a name (trimmed; 1..64 printable characters, what the server takes); the name kept,
 * or null when `name` is not one.
 */
export function setOperatorName(name) {
  const n = String(name ?? "").trim();
  if (!n || n.length > NAME_MAX || /[\u0000-\u001f\u007f]/.test(n)) return null;
  localStorage.setItem(NAME_KEY, n);
  return n;
}

// Called with the holder ({name, session, since, ...}) when a change is refused for the lock.
let lockRefused = null;
/** Hear of a change the control lock refused (control.js refreshes the header). */
export function onLockRefused(fn) {
  lockRefused = fn;
}

export function takeTokenFromUrl() {
  const url = new URL(location.href);
  const t = url.searchParams.get("token");
  if (t) {
    sessionStorage.setItem(TOKEN_KEY, t);
    url.searchParams.delete("token");
    history.replaceState(null, "", url.pathname + url.search + url.hash);
  }
}

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(t) {
  if (t) sessionStorage.setItem(TOKEN_KEY, t);
  else sessionStorage.removeItem(TOKEN_KEY);
}

/** The WebSocket URL of this server, with the token when there is one. */
export function wsUrl(path = "/ws") {
  const u = new URL(path, location.href);
  u.protocol = location.protocol === "https:" ? "wss:" : "ws:";
  const t = getToken();
  if (t) u.searchParams.set("token", t);
  return u.href;
}

/** Raised for a 401: the dashboard then asks for a token. */
export class AuthError extends Error {}

/**
 * Field messages out of a 4xx body. The server answers {"message": "one line", "detail":
 * [{"loc": [...], "field": f, "msg": m, "allowed": "bounds"}]}; FastAPI's own shape (no "field")
 * and a plain {"detail": "text"} are understood as well.
 * @returns {{fields: Object<string, string>, message: string}}
 */
export function parseError(body, status) {
  const fields = {};
  let message = "";
  const put = (loc, msg) => {
    const f = Array.isArray(loc) ? [...loc].reverse().find((x) => typeof x === "string" && x !== "body") : loc;
    if (typeof f === "string" && f && !(f in fields)) fields[f] = String(msg);
  };
  const one = (d) => {
    if (!d || typeof d !== "object") return;
    let msg = d.msg ?? d.message ?? d.detail ?? d.error;
    // The server adds the allowed range ("allowed": "a finite number > 0 and <= 90").
    if (d.allowed) msg = `${msg} (allowed: ${d.allowed})`;
    if (d.field) put(d.field, msg);
    else if (d.loc) put(d.loc, msg);
  };
  if (body && typeof body === "object") {
    const d = body.detail;
    if (Array.isArray(d)) d.forEach(one);
    else if (d && typeof d === "object") one(d);
    if (Array.isArray(body.errors)) body.errors.forEach(one);
    if (body.field) put(body.field, body.message ?? body.detail ?? body.error);
    if (typeof body.message === "string") message = body.message;
    else if (typeof d === "string") message = d;
    else if (typeof body.error === "string") message = body.error;
    if (!message) message = Object.entries(fields).map(([f, m]) => `${f}: ${m}`).join("; ");
  } else if (typeof body === "string") {
    message = body;
  }
  return { fields, message: message || `HTTP ${status}` };
}

/**
 * One REST call.
 * @param {string} method
 * @param {string} path
 * @param {object} [body]
 * @returns {Promise<{ok: boolean, status: number, data: any, fields: Object<string,string>, message: string}>}
 */
export async function request(method, path, body) {
  const headers = { Accept: "application/json", "X-PAM-Session": sessionId() };
  // A header value must be ISO-8859-1: a name outside it goes percent-encoded (rare; the
  // server shows it as sent).
  const name = operatorName();
  headers["X-PAM-Name"] = /^[\x20-\x7e\xa0-\xff]*$/.test(name) ? name : encodeURIComponent(name);
  const t = getToken();
  if (t) headers.Authorization = `Bearer ${t}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let resp;
  try {
    resp = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
    });
  } catch (err) {
    return { ok: false, status: 0, data: null, fields: {}, message: "server unreachable" };
  }
  const text = await resp.text();
  let data = text;
  try {
    data = text ? JSON.parse(text) : null;
  } catch {
    /* not JSON: keep the text */
  }
  if (resp.status === 401) throw new AuthError("token required");
  if (!resp.ok) {
    let { fields, message } = parseError(data, resp.status);
    const holder = data && typeof data === "object" ? data.holder : null;
    if (resp.status === 409 && holder && typeof holder === "object") {
      // The control lock: another operator drives. Say who, and how to drive instead.
      message = `refused: the rig is driven by ${holder.name} (Take over to drive)`;
      if (lockRefused) lockRefused(holder);
    }
    return { ok: false, status: resp.status, data, fields, message };
  }
  return { ok: true, status: resp.status, data, fields: {}, message: "" };
}

/** "?confirm=paper" when the caller confirmed the paper's law on a real rig. */
const confirmQuery = (confirm) => (confirm ? "?confirm=paper" : "");

// The e-stop port (GET /api/loop: estop_port): a listener of the server's outside its event loop,
// so an e-stop never queues behind the dashboard's own traffic or anyone else's
// (docs/server.md). The page falls back to POST /api/estop on the main port when there is no
// such port, the page is served over https and the port is not (mixed content), or the direct
// request fails or takes longer than ESTOP_DIRECT_MS. With TLS (serve --tls-cert) both ports
// speak https with the same certificate.
let estopPort = null;
let estopTls = false;
const ESTOP_DIRECT_MS = 400;

/** Use this e-stop port (a number), or none (null); `tls`: the port speaks https. */
export function setEstopPort(port, tls = false) {
  estopPort = Number.isInteger(port) && port > 0 && port < 65536 ? port : null;
  estopTls = Boolean(tls);
}

/** The direct e-stop URL, or null when the page cannot use one. */
export function estopUrl() {
  if (estopPort === null) return null;
  const scheme = estopTls ? "https" : "http";
  if (location.protocol !== `${scheme}:`) return null;
  const u = new URL(`${scheme}://${location.hostname}:${estopPort}/api/estop`);
  const t = getToken();
  if (t) u.searchParams.set("token", t);
  return u.href;
}

/** POST to the e-stop port; the reply as `request` gives it, or null to take the main port. */
async function estopDirect() {
  const url = estopUrl();
  if (url === null) return null;
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), ESTOP_DIRECT_MS);
  try {
    // No custom header and no body: a "simple" cross-origin request, sent without a preflight.
    const resp = await fetch(url, { method: "POST", cache: "no-store", signal: ctl.signal, credentials: "omit" });
    const data = await resp.json();
    if (resp.ok) return { ok: true, status: resp.status, data, fields: {}, message: "" };
  } catch {
    /* unreachable, refused or too slow: the main port */
  } finally {
    clearTimeout(timer);
  }
  return null;
}

export const api = {
  loop: () => request("GET", "/api/loop"),
  restartLoop: () => request("POST", "/api/loop/restart"),
  /** E-stop: the e-stop port first, else (or if that fails) POST /api/estop. */
  estop: async () => (await estopDirect()) ?? request("POST", "/api/estop"),
  status: () => request("GET", "/api/status"),
  controller: () => request("GET", "/api/controller"),
  putController: (c, confirm = false) => request("PUT", `/api/controller${confirmQuery(confirm)}`, c),
  patchController: (c, confirm = false) => request("PATCH", `/api/controller${confirmQuery(confirm)}`, c),
  kinds: () => request("GET", "/api/controller/kinds"),
  presets: () => request("GET", "/api/controller/presets"),
  /** Save a user preset: {name, from_current: true} or {name, controller: body}; description. */
  savePreset: (p) => request("POST", "/api/controller/presets", p),
  deletePreset: (name) => request("DELETE", `/api/controller/presets/${encodeURIComponent(name)}`),
  safety: () => request("GET", "/api/safety"),
  putSafety: (s) => request("PUT", "/api/safety", s),
  reference: () => request("GET", "/api/reference"),
  putReference: (r) => request("PUT", "/api/reference", r),
  load: () => request("GET", "/api/load"),
  postLoad: (m) => request("POST", "/api/load", { mass_kg: m }),
  samples: (n) => request("GET", `/api/samples?last=${n}`),
  /** A run command; start takes an optional body ({label}). */
  run: (action, body) => (action === "estop" ? api.estop() : request("POST", `/api/${action}`, body)),
  openapi: () => request("GET", "/openapi.json"),
  /** Who drives (the control lock), this session's role and name (server/api/access.py). */
  control: () => request("GET", "/api/control"),
  takeControl: () => request("POST", "/api/control/take"),
  /** A note in the record: {text, k?} (live run) or {text, run_id, t} (a recorded run). */
  annotate: (body) => request("POST", "/api/annotations", body),
};

/**
 * `request` for a panel: a missing or wrong token calls `onAuth` (the page asks for one) and
 * answers like a refused call (status 401), so the panel shows it like any other refusal.
 */
export function authedRequest(onAuth) {
  return async (method, path, body) => {
    try {
      return await request(method, path, body);
    } catch (err) {
      if (!(err instanceof AuthError)) throw err;
      if (onAuth) onAuth();
      return { ok: false, status: 401, data: null, fields: {}, message: "token required" };
    }
  };
}
