// The control lock on the page (server/api/access.py): who drives the rig, shown in the header,
// and Take over. One operator session drives at a time; colleagues watch. The header's lock
// pill reads "you drive", "driven by NAME since HH:MM:SS" or "free", from GET /api/control,
// refreshed at start, on every `control` event of the stream, every 5 s while the server has a
// lock, and when a change of ours is refused for the lock (api.js onLockRefused). While another session holds the lock the control
// panel says a change will be refused, and Take over (asked in the page, ask.js) calls
// POST /api/control/take, which the server records as a `control` event. A viewer (the viewer
// token) sees the controls read only and no Take over; E-STOP stays theirs (viewer_estop).
//
// Without a lock (a tokenless single-user server) none of this shows.

import { askInPage } from "./ask.js";
import { AuthError, api, onLockRefused, operatorName, setOperatorName, storedName } from "./api.js";

const $ = (id) => document.getElementById(id);

/** How often the lock's state is asked again without an event (ms). */
const LOCK_POLL_MS = 5000;

/** Buttons of the panel that only read (a viewer keeps them). */
const READS = new Set(["btn-runs"]);

/** "HH:MM:SS" of an epoch time (s), in the browser's time zone. */
function clock(s) {
  if (typeof s !== "number" || !Number.isFinite(s)) return "?";
  return new Date(s * 1000).toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit", hour12: false });
}

/**
 * @param {{onAuth: () => void, onLayout?: () => void}} hooks
 */
export function initControl(hooks) {
  const st = {
    info: null, // the last GET /api/control
    shown: false, // the header group is shown (a lock or a viewer)
    readOnly: false, // this page is a viewer's
    busy: false,
    again: false,
  };

  const box = $("lock-box");
  const pill = $("lock-state");
  const take = $("btn-take");
  const note = $("lock-note");
  const nameBtn = $("btn-op-name");
  const dlg = $("dlg-name");
  const nameInput = $("op-name-input");

  function showName() {
    $("op-name").textContent = operatorName();
  }

  /** Who holds the lock, as the page says it. */
  function render() {
    const c = st.info;
    if (!c) return;
    const viewer = !!(c.you && c.you.role === "viewer");
    st.shown = !!c.enabled || viewer;
    if (box.hidden === st.shown) {
      box.hidden = !st.shown;
      if (hooks.onLayout) hooks.onLayout(); // the header may need its second row now
    }
    if (!st.shown) {
      note.hidden = true;
      document.body.classList.remove("lock-elsewhere", "view-only");
      return;
    }
    const h = c.holder;
    const other = !!h && !c.you_hold;
    let text;
    let cls;
    if (c.you_hold) {
      text = "you drive";
      cls = "lock-you";
    } else if (h) {
      text = `driven by ${h.name} since ${clock(h.since)}`;
      cls = "lock-other";
    } else {
      text = "free";
      cls = "lock-free";
    }
    pill.textContent = text;
    pill.className = `pill ${cls}`;
    pill.title = h
      ? `The control lock: ${h.name} (${h.role}, session ${h.session}) drives since ${clock(h.since)}; last change ${Math.round(h.idle_s ?? 0)} s ago; it lapses after ${c.idle_limit_s} s without a change`
      : "The control lock is free: the next operator's change takes it";
    take.hidden = viewer || !other;
    document.body.classList.toggle("lock-elsewhere", other && !viewer);
    document.body.classList.toggle("view-only", viewer);
    if (viewer) {
      note.textContent = `View only (viewer token): changes are refused${h ? `; ${h.name} drives` : ""}.${c.viewer_estop ? " E-STOP works." : ""}`;
      note.hidden = false;
    } else if (other) {
      note.textContent = `${h.name} drives the rig: your changes will be refused until you take over.`;
      note.hidden = false;
    } else {
      note.hidden = true;
    }
    nameBtn.hidden = viewer;
    setReadOnly(viewer, c.viewer_estop);
  }

  /** A viewer's page: every change control disabled (the server refuses them anyway). */
  function setReadOnly(on, estopAllowed) {
    if (!on && !st.readOnly) return;
    st.readOnly = on; // re-applied at every refresh: a panel may have enabled a button since
    const controls = document.querySelectorAll(
      ".panel button, .panel input, .panel select, .panel textarea, #btn-annotate, #btn-loop-restart",
    );
    for (const elm of controls) {
      if (READS.has(elm.id)) continue;
      if (on) {
        if (!elm.disabled) elm.dataset.viewerDisabled = "1";
        elm.disabled = true;
      } else if (elm.dataset.viewerDisabled) {
        delete elm.dataset.viewerDisabled;
        elm.disabled = false;
      }
    }
    // The safe-state selector is a change (PUT /api/safety); E-STOP itself is not.
    $("sel-estop").disabled = on;
    $("btn-estop").disabled = on && estopAllowed === false;
  }

  async function refresh() {
    if (st.busy) {
      st.again = true; // an event came while asking: ask once more after
      return;
    }
    st.busy = true;
    try {
      const r = await api.control();
      if (r.ok && r.data) {
        st.info = r.data;
        render();
        maybeAskName();
      }
    } catch (err) {
      if (err instanceof AuthError) hooks.onAuth();
    } finally {
      st.busy = false;
      if (st.again) {
        st.again = false;
        refresh();
      }
    }
  }

  // -- the operator's name: asked once (the first time a lock is shown), editable in the header
  let asked = false;
  function maybeAskName() {
    const c = st.info;
    if (asked || !c || !c.enabled || (c.you && c.you.role === "viewer") || storedName() !== null) return;
    asked = true;
    openName();
  }

  function openName() {
    nameInput.value = operatorName();
    $("name-msg").textContent = "";
    dlg.show(); // not modal: E-STOP stays in reach
    nameInput.focus();
    nameInput.select();
  }

  function closeName() {
    if (dlg.open) dlg.close();
  }

  $("form-name").addEventListener("submit", (e) => {
    e.preventDefault();
    const n = setOperatorName(nameInput.value);
    if (n === null) {
      $("name-msg").textContent = "1 to 64 printable characters";
      return;
    }
    showName();
    closeName();
    refresh();
  });
  $("btn-name-cancel").addEventListener("click", () => {
    if (storedName() === null) setOperatorName(operatorName()); // asked once: keep the default
    closeName();
  });
  dlg.addEventListener("keydown", (e) => {
    if (e.key === "Escape") {
      e.stopPropagation();
      e.preventDefault();
      $("btn-name-cancel").click();
    }
  });
  nameBtn.addEventListener("click", openName);

  take.addEventListener("click", async () => {
    const c = st.info;
    const h = c && c.holder;
    const ok = await askInPage({
      title: "Take over the rig",
      text: `${h ? h.name : "Another operator"} drives the rig${h ? ` (since ${clock(h.since)})` : ""}. Take the control lock? Their next change will be refused until they take it back; the take-over is recorded in the run.`,
      okText: "Take over",
    });
    if (!ok) return;
    take.disabled = true;
    try {
      const r = await api.takeControl();
      const msg = $("run-msg");
      if (r.ok) {
        msg.textContent = r.data && r.data.previous ? `you drive (taken over from ${r.data.previous.name})` : "you drive";
        msg.classList.remove("bad");
        st.info = { ...st.info, ...r.data };
        render();
      } else {
        msg.textContent = `take over: ${r.message}`;
        msg.classList.add("bad");
      }
    } catch (err) {
      if (err instanceof AuthError) hooks.onAuth();
    } finally {
      take.disabled = false;
      refresh();
    }
  });

  onLockRefused(() => refresh());
  showName();
  // Between events the holder's idle time grows (the tooltip's "last change N s ago", and when
  // it lapses): asked again every LOCK_POLL_MS while the server has a lock and the page is seen.
  setInterval(() => {
    if (st.info && st.info.enabled && !document.hidden) refresh();
  }, LOCK_POLL_MS);

  return {
    refresh,
    /** A stream event: the lock changed hands (a `control` event). */
    onEvent(ev) {
      if (ev && ev.kind === "control") refresh();
    },
    get info() {
      return st.info;
    },
  };
}
