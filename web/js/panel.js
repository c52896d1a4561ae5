// A non-modal panel opened by a button: closing it (its close button, Esc) and what follows.

/**
 * Wire a panel's closing: its close button and Esc close it (Esc only this panel, not a drawer
 * under it); on close, `onClose` runs, the opener says it is collapsed and gets the focus back
 * when the focus was inside the panel.
 * @param {HTMLDialogElement} dlg the panel
 * @param {HTMLElement} closeBtn its close button
 * @param {HTMLElement} opener the button that opens it
 * @param {() => void} onClose what stops with it (polls, timers)
 * @returns {() => void} close
 */
export function wirePanelClose(dlg, closeBtn, opener, onClose) {
  const close = () => {
    if (!dlg.open) return;
    dlg.close();
    if (dlg.contains(document.activeElement) || document.activeElement === document.body) opener.focus();
  };
  closeBtn.addEventListener("click", close);
  dlg.addEventListener("keydown", (e) => {
    if (e.key !== "Escape") return;
    e.stopPropagation();
    close();
  });
  dlg.addEventListener("close", () => {
    onClose();
    opener.setAttribute("aria-expanded", "false");
  });
  return close;
}
