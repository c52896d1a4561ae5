// Tracking metrics shown in the toolbar: RMSE and max |e| (degrees), since the last event and
// over the samples in view. The "since" figures accumulate at ingest (O(1) per sample, so they
// cover samples that have already scrolled out of the window); the in-view figures are
// recomputed from the displayed columns a few times a second.

/**
 * RMSE and max |e| of e[i0..i1), skipping NaN.
 * @param {ArrayLike<number>} e tracking error (deg)
 * @param {number} [i0]
 * @param {number} [i1]
 * @returns {{rmse: number, maxAbs: number, n: number}}
 */
export function errorStats(e, i0 = 0, i1 = e.length) {
  let sum2 = 0;
  let maxAbs = 0;
  let n = 0;
  for (let i = i0; i < i1; i++) {
    const v = e[i];
    if (v !== v) continue; // NaN: unknown
    sum2 += v * v;
    const a = v < 0 ? -v : v;
    if (a > maxAbs) maxAbs = a;
    n++;
  }
  return { rmse: n ? Math.sqrt(sum2 / n) : NaN, maxAbs: n ? maxAbs : NaN, n };
}

/**
 * The index span [a, b) of the ticks k[i0..i1) (ascending) that lie in a run [from, to).
 * A stopped loop's hold ticks are no tracking: the toolbar's figures cover run ticks only.
 * @param {ArrayLike<number>} k tick numbers, ascending
 * @param {number} i0
 * @param {number} i1
 * @param {{from: number|null, to: number|null}} run first tick of the last run (null: none
 *   seen) and the tick it ended at (null: still running)
 * @returns {[number, number]} an empty span (a === b) when no run tick is in range
 */
export function runSpan(k, i0, i1, run) {
  if (run.from === null || i1 <= i0) return [i0, i0];
  let a = i0;
  while (a < i1 && k[a] < run.from) a++;
  let b = i1;
  if (run.to !== null) while (b > a && k[b - 1] >= run.to) b--;
  return [a, b];
}

/** Running RMSE / max |e| since a restart point (the last event). */
export class SinceStats {
  constructor() {
    this.restart(null);
  }

  /** @param {number|null} k tick of the event the figures start from */
  restart(k) {
    this.k = k;
    this.sum2 = 0;
    this.maxAbs = 0;
    this.n = 0;
  }

  /** @param {ArrayLike<number|null>} e @param {number} from @param {number} to */
  add(e, from, to) {
    for (let i = from; i < to; i++) {
      const v = e[i];
      if (v === null || v === undefined || v !== v) continue;
      this.sum2 += v * v;
      const a = v < 0 ? -v : v;
      if (a > this.maxAbs) this.maxAbs = a;
      this.n++;
    }
  }

  get rmse() {
    return this.n ? Math.sqrt(this.sum2 / this.n) : NaN;
  }

  get max() {
    return this.n ? this.maxAbs : NaN;
  }
}
