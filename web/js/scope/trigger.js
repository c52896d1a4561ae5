// The scope's trigger conditions, as pure functions of the samples and the stream's events, so
// the browser test can hold them against an independent search on the server's samples.

/** The slopes a level crossing can be taken on. */
export const SLOPES = ["rising", "falling", "either"];

/**
 * The events the scope can trigger on: a label, and whether a stream event is one. An E-STOP
 * always raises an alarm with source "estop"; it also ends the run (a run event with action
 * "estop") when one was in progress, at the same tick.
 */
export const EVENT_SOURCES = {
  load: { label: "load step", match: (ev) => ev.kind === "load" },
  controller: { label: "gain / controller change", match: (ev) => ev.kind === "controller" },
  reference: { label: "reference change", match: (ev) => ev.kind === "reference" },
  estop: {
    label: "E-STOP",
    match: (ev) =>
      (ev.kind === "alarm" && ev.action === "raise" && ev.source === "estop") ||
      (ev.kind === "run" && ev.action === "estop"),
  },
};

/**
 * Whether the signal crosses `level` from sample x0 to the next sample x1 on this slope: rising
 * is x0 < level <= x1, falling x0 > level >= x1 (either: one of the two). The crossing belongs
 * to the second sample. NaN crosses nothing.
 */
export function crosses(x0, x1, level, slope) {
  const up = x0 < level && x1 >= level;
  const down = x0 > level && x1 <= level;
  if (slope === "rising") return up;
  if (slope === "falling") return down;
  return up || down;
}

/**
 * The first index i in [max(i0, 1), i1) at which x crosses `level` from x[i - 1] (see crosses),
 * or -1.
 * @param {ArrayLike<number>} x
 */
export function findCrossing(x, i0, i1, level, slope) {
  for (let i = Math.max(i0, 1); i < i1; i++) {
    if (crosses(x[i - 1], x[i], level, slope)) return i;
  }
  return -1;
}

/**
 * The index of the sample with tick k in an ascending k column, else of the first one after it
 * (a tick lost in a gap), else -1.
 */
export function indexOfK(kcol, k) {
  let lo = 0;
  let hi = kcol.length;
  while (lo < hi) {
    const mid = (lo + hi) >>> 1;
    if (kcol[mid] < k) lo = mid + 1;
    else hi = mid;
  }
  return lo < kcol.length ? lo : -1;
}
