// A long window's data (10 min, an hour, the whole run) as min/max buckets on a fixed grid of
// ticks: bucket b holds the ticks [b·B, (b+1)·B) and is drawn as two points, its min and its max
// in the order they occur (layout.js foldPair), at its start and its middle. The part older than
// the page's ring comes once from the run's record (GET /api/runs/{id}/envelope, asked on the
// same grid); from then on every live sample is folded in as it comes, O(new samples) per
// frame, so an hour costs a frame what ten seconds do: about 2 x (window / B) points per series,
// in reused buffers handed to uPlot as subarrays.

import { foldPair } from "./layout.js";

export class LongTrace {
  constructor() {
    this.B = 0; // ticks per bucket; 0: not set up
    this.gen = 0; // set-up generation (a reply for an older one is dropped)
  }

  /**
   * Start over: buckets of `B` ticks for `columns`; live samples are folded from tick `kJoin`
   * (a multiple of B) on, the record's buckets go before it.
   * @param {number} B ticks per bucket (>= 1)
   * @param {number} ts s per tick
   * @param {string[]} columns
   * @param {number} kJoin
   */
  setup(B, ts, columns, kJoin) {
    this.B = B;
    this.ts = ts;
    this.columns = columns;
    this.kJoin = kJoin;
    this.nextK = kJoin; // the next live tick to fold
    this.gen += 1;
    this.cap = 0;
    this.a = 0; // first point kept
    this.n = 0; // one past the last complete bucket's points
    this._alloc(4096);
    this.cur = -1; // the open bucket's id, or -1
    this.curPair = new Float64Array(2 * columns.length).fill(NaN);
  }

  _alloc(cap) {
    const grow = (old) => {
      const a = new Float64Array(cap);
      if (old) a.set(old.subarray(this.a, this.n + 2));
      return a;
    };
    this.x = grow(this.x && this.cap ? this.x : null);
    this.k = grow(this.k && this.cap ? this.k : null);
    const cols = {};
    for (const c of this.columns) cols[c] = grow(this.cols && this.cap && this.cols[c] ? this.cols[c] : null);
    this.cols = cols;
    this.n -= this.a;
    this.a = 0;
    this.cap = cap;
  }

  /** Room for m more points (and the open bucket's two) at the end. */
  _room(m) {
    if (this.n + m + 2 <= this.cap) return;
    const used = this.n - this.a;
    if (this.a > 0 && used + m + 2 <= this.cap / 2) {
      // slide the kept points to the front (amortised: at most once per cap/2 appended)
      const a = this.a;
      this.x.copyWithin(0, a, this.n);
      this.k.copyWithin(0, a, this.n);
      for (const c of this.columns) this.cols[c].copyWithin(0, a, this.n);
      this.n -= a;
      this.a = 0;
      return;
    }
    this._alloc(Math.max(2 * this.cap, 2 * (used + m + 2)));
  }

  _put(i, id, j, pair) {
    const x0 = id * this.B;
    this.x[i] = x0 * this.ts;
    this.x[i + 1] = (x0 + this.B / 2) * this.ts;
    this.k[i] = this.k[i + 1] = x0;
    this.columns.forEach((c, ci) => {
      this.cols[c][i] = pair[2 * ci];
      this.cols[c][i + 1] = pair[2 * ci + 1];
    });
  }

  /**
   * Put the record's buckets (an envelope reply on this grid, its ticks shifted by `shift`)
   * before the live ones. Called once per set-up.
   * @param {{k: number[], [col: string]: {min: (number|null)[], max: (number|null)[]}}} env
   * @param {number} shift
   */
  setHistory(env, shift = 0) {
    const m = env.k.length;
    const pair = new Float64Array(2 * this.columns.length);
    const keep = [];
    for (let i = 0; i < m; i++) {
      const id = Math.floor((env.k[i] + shift) / this.B);
      if (id * this.B >= this.kJoin) continue;
      keep.push([id, i]);
    }
    const live = this.n - this.a;
    const cap = Math.max(4096, 2 * (2 * keep.length + live + 2));
    const x = new Float64Array(cap);
    const k = new Float64Array(cap);
    const cols = {};
    for (const c of this.columns) cols[c] = new Float64Array(cap);
    const old = { x: this.x, k: this.k, cols: this.cols, a: this.a, n: this.n };
    Object.assign(this, { x, k, cols, cap, a: 0, n: 0 });
    for (const [id, i] of keep) {
      this.columns.forEach((c, ci) => {
        const lo = env[c] ? env[c].min[i] : null;
        const hi = env[c] ? env[c].max[i] : null;
        pair[2 * ci] = lo === null || lo === undefined ? NaN : lo;
        pair[2 * ci + 1] = hi === null || hi === undefined ? NaN : hi;
      });
      this._put(this.n, id, 0, pair);
      this.n += 2;
    }
    x.set(old.x.subarray(old.a, old.n), this.n);
    k.set(old.k.subarray(old.a, old.n), this.n);
    for (const c of this.columns) cols[c].set(old.cols[c].subarray(old.a, old.n), this.n);
    this.n += old.n - old.a;
  }

  /**
   * Fold the ring's samples not folded yet (k >= the next tick) into the buckets.
   * @param {Object<string, ArrayLike<number>>} v the ring's views (k and the columns)
   */
  fold(v) {
    const ks = v.k;
    let i = ks.length;
    while (i > 0 && ks[i - 1] >= this.nextK) i--; // the new samples are at the end
    const cols = this.columns.map((c) => v[c]);
    const pair = this.curPair;
    for (; i < ks.length; i++) {
      const kk = ks[i];
      const id = Math.floor(kk / this.B);
      if (id !== this.cur) {
        if (this.cur >= 0) {
          this._room(2);
          this._put(this.n, this.cur, 0, pair);
          this.n += 2;
        }
        this.cur = id;
        pair.fill(NaN);
      }
      for (let ci = 0; ci < cols.length; ci++) {
        const d = cols[ci];
        if (d) foldPair(pair, 2 * ci, d[i]);
      }
      this.nextK = kk + 1;
    }
  }

  /**
   * The points from x0 on, with the open bucket's two at the end: subarrays (valid until the
   * next call).
   * @param {number} x0 the window's left edge (s)
   * @returns {Object<string, Float64Array>} x, k and the columns
   */
  view(x0) {
    while (this.a < this.n && this.x[this.a + 1] < x0) this.a += 2;
    this._room(0);
    let end = this.n;
    if (this.cur >= 0) {
      this._put(this.n, this.cur, 0, this.curPair);
      end += 2;
    }
    const out = { x: this.x.subarray(this.a, end), k: this.k.subarray(this.a, end) };
    for (const c of this.columns) out[c] = this.cols[c].subarray(this.a, end);
    return out;
  }
}
