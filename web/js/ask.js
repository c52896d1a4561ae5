// A question in the page, answered by two buttons: the non-modal stand-in for window.confirm,
// which would block the page (E-STOP's click and its keyboard chord included) until answered.

const $ = (id) => document.getElementById(id);

let pending = null; // {resolve, from}: the open question's answer and the focus to give back

function answer(ok) {
  const dlg = $("dlg-ask");
  if (dlg.open) dlg.close();
  const p = pending;
  pending = null;
  if (!p) return;
  if (p.from && p.from.isConnected) p.from.focus();
  p.resolve(ok);
}

let wired = false;
function wire() {
  if (wired) return;
  wired = true;
  const dlg = $("dlg-ask");
  $("btn-ask-ok").addEventListener("click", () => answer(true));
  $("btn-ask-cancel").addEventListener("click", () => answer(false));
  dlg.addEventListener("keydown", (e) => {
    if (e.key === "Escape") {
      e.stopPropagation(); // Esc answers this question only (not the runs drawer under it)
      answer(false);
    }
  });
}

/**
 * Ask in the page; resolves true on OK, false on Cancel, Esc or a newer question.
 * @param {{title: string, text: string, okText?: string}} q
 * @returns {Promise<boolean>}
 */
export function askInPage({ title, text, okText = "OK" }) {
  wire();
  const from = pending ? pending.from : document.activeElement;
  if (pending) {
    const old = pending;
    pending = null;
    old.resolve(false);
  }
  $("dlg-ask-title").textContent = title;
  $("dlg-ask-text").textContent = text;
  $("btn-ask-ok").textContent = okText;
  return new Promise((resolve) => {
    pending = { resolve, from };
    $("dlg-ask").show();
    $("btn-ask-cancel").focus();
  });
}
