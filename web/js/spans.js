// Which ticks the loop was driving: the runs' spans of k, from the stream's run events (and the
// history's, at connect) and /api/status (running, t_origin_k: the tick the run in progress
// started at). Outside a closed-loop run -- stopped, in the safe state, an open-loop
// identification -- the reference goes on moving and e = r - θ climbs to tens of degrees, but
// nothing is tracking it: the charts draw no r and no e there (a gap, and a hatch), and the
// autoscale only sees what is drawn.

/** A run: ticks [from, to), to Infinity while it runs; `tracking` false for an open-loop run. */
export class RunSpans {
  constructor() {
    /** @type {{from: number, to: number, tracking: boolean}[]} sorted by from */
    this.spans = [];
    this.version = 0; // bumped on every change (the charts redraw)
  }

  clear() {
    this.spans = [];
    this.version++;
  }

  /** A run started at tick k (idempotent: the same start from history and stream). */
  start(k, tracking = true) {
    if (!Number.isFinite(k)) return;
    if (this.spans.some((s) => s.from === k)) return;
    // A run still open before this start ended at it at the latest.
    for (const s of this.spans) if (s.from < k && s.to > k) s.to = k;
    const next = this.spans.find((s) => s.from > k);
    this.spans.push({ from: k, to: next ? next.from : Infinity, tracking });
    this.spans.sort((a, b) => a.from - b.from);
    this.version++;
  }

  /**
   * The run that holds tick k ended there: the run in progress, or one whose end was only
   * presumed (the next start, from a history read out of order) and is now known.
   */
  end(k) {
    if (!Number.isFinite(k)) return;
    let s;
    for (const x of this.spans) if (x.from <= k) s = x;
    if (s && s.to > k) {
      s.to = k;
      this.version++;
    }
  }

  /** Whether a run is open (per what this page saw). */
  get open() {
    const s = this.spans[this.spans.length - 1];
    return !!s && s.to === Infinity;
  }

  /** Forget the spans that ended before tick k (older than the ring). */
  prune(k) {
    const n = this.spans.length;
    this.spans = this.spans.filter((s) => s.to > k);
    if (this.spans.length !== n) this.version++;
  }

  /**
   * Copy `src` into `dst` (a plain Array, reused), null where the loop was not tracking at k.
   * @param {ArrayLike<number>} k ascending ticks
   * @param {ArrayLike<number>} src
   * @param {Array<number|null>} dst
   * @returns {Array<number|null>} dst, of src's length
   */
  mask(k, src, dst) {
    const n = src.length;
    dst.length = n;
    let j = 0;
    const sp = this.spans;
    for (let i = 0; i < n; i++) {
      const kk = k[i];
      while (j < sp.length && sp[j].to <= kk) j++;
      const s = sp[j];
      const on = s !== undefined && s.from <= kk && s.tracking;
      const v = src[i];
      dst[i] = on && v === v ? v : null;
    }
    return dst;
  }

  /**
   * The stretches of [k0, k1] not tracking, as [from, to] tick pairs (for the hatch).
   * @returns {Array<[number, number]>}
   */
  idle(k0, k1) {
    const out = [];
    let at = k0;
    for (const s of this.spans) {
      if (!s.tracking) continue;
      if (s.to <= at) continue;
      if (s.from > k1) break;
      if (s.from > at) out.push([at, s.from]);
      at = Math.max(at, s.to);
      if (at > k1) break;
    }
    if (at < k1) out.push([at, k1]);
    return out;
  }
}
