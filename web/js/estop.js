// E-STOP from the keyboard: Ctrl+Shift+S, wherever the focus is.
//
// The chord is heard on the window in the capture phase, before any element's handler, so no
// dialog, form or field that takes keys (a text field, the experiment's JSON, a select) can
// swallow it; nothing typed produces it (Ctrl and Shift together, no text), and Chromium has no
// shortcut of its own on it (Firefox and Edge take a screenshot with it; the page asks them to
// leave it alone with preventDefault, tested in Chromium only). A held chord sends one e-stop,
// not one per key repeat. The page's
// every dialog is non-modal (see dashboard.css: E-STOP stays above them), so the button stays in
// reach of the mouse as well.

/** The chord, as aria-keyshortcuts spells it (the button carries it; docs/dashboard.md). */
export const ESTOP_KEYS = "Control+Shift+S";

/**
 * True for the E-STOP chord: Ctrl+Shift+S, with neither Alt nor Meta. The letter is matched by
 * the key's meaning or by its place (`code`), so it works on any keyboard layout.
 * @param {KeyboardEvent} e
 */
export function isEstopChord(e) {
  if (!e.ctrlKey || !e.shiftKey || e.altKey || e.metaKey) return false;
  return e.code === "KeyS" || (typeof e.key === "string" && e.key.toLowerCase() === "s");
}

/**
 * Send an e-stop on the chord.
 * @param {() => void} fire what the E-STOP button does
 */
export function initEstopKey(fire) {
  window.addEventListener(
    "keydown",
    (e) => {
      if (!isEstopChord(e)) return;
      // The browser's own use of the chord (if any) and every handler under the window are
      // skipped: the chord means E-STOP on this page, nothing else.
      e.preventDefault();
      e.stopPropagation();
      if (!e.repeat) fire();
    },
    { capture: true },
  );
}
