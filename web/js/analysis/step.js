// Step-response figures in the page: the same definitions, in the same order of operations, as
// pam_control/stepmetrics.py's step_metrics (10-90 % rise, overshoot, 2 % settling, steady-state
// error over the last 10 % of the window, peak). The browser test runs both on the same samples.

const SETTLING_BAND = 0.02;
const RISE_LOW = 0.1;
const RISE_HIGH = 0.9;
const STEADY_TAIL = 0.1;

/**
 * The newest step of the reference in [i0, i1): r held constant from some index j to the end,
 * different just before. Detected from the ref column itself, so it is the step the loop saw.
 * @returns {{j: number, tStep: number, rInitial: number, rFinal: number} | null}
 */
export function findStep(t, ref, i0, i1) {
  if (i1 - i0 < 3) return null;
  const rFinal = ref[i1 - 1];
  let j = i1 - 1;
  while (j > i0 && ref[j - 1] === rFinal) j--;
  if (j === i0 || !Number.isFinite(rFinal) || !Number.isFinite(ref[j - 1])) return null;
  const rInitial = ref[j - 1];
  if (!(Math.abs(rFinal - rInitial) > 1e-9) || i1 - j < 2) return null;
  return { j, tStep: t[j], rInitial, rFinal };
}

/** Time at which x passes `level` between samples j-1 and j (linear interpolation). */
function cross(ts, x, j, level) {
  if (j === 0) return ts[0];
  const x0 = x[j - 1];
  const x1 = x[j];
  if (x1 === x0) return ts[j];
  const f = (level - x0) / (x1 - x0);
  return ts[j - 1] + f * (ts[j] - ts[j - 1]);
}

function lastEntry(ts, dev, band) {
  let j = -1;
  for (let i = dev.length - 1; i >= 0; i--) {
    if (dev[i] > band) {
      j = i;
      break;
    }
  }
  if (j < 0) return 0;
  if (j === dev.length - 1) return Infinity;
  return cross(ts, dev, j + 1, band);
}

/**
 * Step metrics of y over the samples [i0, i1) from tStep on (times from the step, s).
 * @returns {{rise_time_s: number, overshoot_pct: number, settling_time_s: number,
 *            steady_state_error: number, peak: number, peak_time_s: number}}
 */
export function stepMetrics(t, y, i0, i1, rFinal, rInitial, tStep) {
  const size = rFinal - rInitial;
  const ts = [];
  const ya = [];
  for (let i = i0; i < i1; i++) {
    if (t[i] >= tStep - 1e-12) {
      ts.push(t[i] - tStep);
      ya.push(y[i]);
    }
  }
  const x = ya.map((v) => (v - rInitial) / size);
  const lo = x.findIndex((v) => v >= RISE_LOW);
  const hi = x.findIndex((v) => v >= RISE_HIGH);
  const rise = hi >= 0 ? cross(ts, x, hi, RISE_HIGH) - cross(ts, x, lo, RISE_LOW) : NaN;
  let ip = 0;
  for (let i = 1; i < x.length; i++) if (x[i] > x[ip]) ip = i;
  const overshoot = Math.max(0, 100 * (x[ip] - 1));
  const settle = lastEntry(ts, x.map((v) => Math.abs(v - 1)), SETTLING_BAND);
  const nTail = Math.max(1, Math.ceil(STEADY_TAIL * ya.length));
  let sum = 0;
  for (let i = ya.length - nTail; i < ya.length; i++) sum += ya[i];
  return {
    rise_time_s: rise,
    overshoot_pct: overshoot,
    settling_time_s: settle,
    steady_state_error: rFinal - sum / nTail,
    peak: ya[ip],
    peak_time_s: ts[ip],
  };
}

/**
 * How far the error e strays after a load step at tStep and how soon it is back in |e| <= band:
 * pam_control/stepmetrics.py's load_recovery over the samples [i0, i1) (times from the step, s).
 * @param {ArrayLike<number>} t sample times (s), increasing
 * @param {ArrayLike<number>} e tracking error (deg)
 * @param {number} band half-width of the band (deg, > 0)
 * @returns {{recovery_time_s: number, peak_dev_deg: number}} recovery 0 when |e| never leaves
 *   the band, Infinity when the samples end outside it
 */
export function loadRecovery(t, e, i0, i1, tStep, band) {
  const ts = [];
  const dev = [];
  for (let i = i0; i < i1; i++) {
    if (t[i] >= tStep - 1e-12) {
      ts.push(t[i] - tStep);
      dev.push(Math.abs(e[i]));
    }
  }
  let peak = -Infinity;
  for (const d of dev) if (d > peak || d !== d) peak = d; // NaN wins, as in np.max
  return { recovery_time_s: lastEntry(ts, dev, band), peak_dev_deg: peak };
}
