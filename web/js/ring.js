// Columnar ring buffer of samples: the one place the dashboard keeps data.
//
// Every column is a Float64Array of twice the capacity and each value is written at i and
// i + capacity, so the newest n samples are always one contiguous stretch: views() hands uPlot
// zero-copy subarrays and nothing is copied or shifted per frame.

//
// The ring keeps no list of the trace columns: the server's WebSocket hello carries them
// (pam_control.loop.TRACE_COLUMNS, in order) and main.js hands them to setColumns().

/** The columns the ring itself reads: tick index and time (s). Held until the hello says more. */
export const AXIS_COLUMNS = ["k", "t"];

/**
 * The charts' x axis, derived by the ring and never exported: the loop's clock k·Ts (s). The
 * trace's t is run time (0 at every run's start), so it steps back at a start; x does not, and a
 * view spanning runs stays in order.
 */
export const X_COLUMN = "x";

export class SampleRing {
  /**
   * @param {number} capacity samples kept (60 s at 200 Hz = 12,000)
   * @param {string[]} columns column names (k and t are always held)
   */
  constructor(capacity, columns = AXIS_COLUMNS) {
    this.capacity = capacity;
    this.columns = [];
    this.cols = {};
    this.total = 0; // samples ever pushed since the last clear
    this.ts = 0.005; // s per tick, for the x axis (main.js sets the server's)
    this.setColumns(columns);
  }

  /**
   * Hold these columns, in this order (the trace columns of the server's hello). A list other
   * than the one held empties the ring; the same list keeps every sample.
   * @param {string[]} columns
   * @returns {boolean} whether the list changed
   */
  setColumns(columns) {
    const want = [...AXIS_COLUMNS.filter((c) => !columns.includes(c)), ...columns];
    if (want.length === this.columns.length && want.every((c, i) => c === this.columns[i])) {
      return false;
    }
    this.columns = want;
    this.cols = {};
    for (const c of want) this.cols[c] = new Float64Array(2 * this.capacity);
    this.cols[X_COLUMN] = new Float64Array(2 * this.capacity);
    this.total = 0;
    return true;
  }

  /** Number of samples held (at most the capacity). */
  get length() {
    return Math.min(this.total, this.capacity);
  }

  /** k of the newest sample, or -Infinity when empty. */
  get lastK() {
    return this.total === 0 ? -Infinity : this.cols.k[(this.total - 1) % this.capacity];
  }

  /** t (s) of the newest sample, or NaN when empty. */
  get lastT() {
    return this.total === 0 ? NaN : this.cols.t[(this.total - 1) % this.capacity];
  }

  /** x (s, the loop's clock k·Ts) of the newest sample, or NaN when empty. */
  get lastX() {
    return this.total === 0 ? NaN : this.cols[X_COLUMN][(this.total - 1) % this.capacity];
  }

  clear() {
    this.total = 0;
  }

  /**
   * Append one frame's worth of samples, column-wise.
   * @param {Object<string, ArrayLike<number|null>>} frame columns; a missing column or a null
   *   value is stored as NaN (unknown)
   * @param {number} from first index of the frame's arrays to take
   * @param {number} to one past the last index
   * @param {Object<string, number>} [fill] values for columns the frame lacks
   */
  pushColumns(frame, from, to, fill = {}) {
    const cap = this.capacity;
    for (const c of this.columns) {
      const dst = this.cols[c];
      const src = frame[c];
      let w = this.total % cap;
      if (src) {
        for (let i = from; i < to; i++) {
          const v = src[i];
          const x = v === null || v === undefined ? NaN : v;
          dst[w] = x;
          dst[w + cap] = x;
          if (++w === cap) w = 0;
        }
      } else {
        const x = c in fill ? fill[c] : NaN;
        for (let i = from; i < to; i++) {
          dst[w] = x;
          dst[w + cap] = x;
          if (++w === cap) w = 0;
        }
      }
    }
    const ks = frame.k;
    const xs = this.cols[X_COLUMN];
    let w = this.total % cap;
    for (let i = from; i < to; i++) {
      const x = ks ? ks[i] * this.ts : NaN;
      xs[w] = x;
      xs[w + cap] = x;
      if (++w === cap) w = 0;
    }
    this.total += to - from;
  }

  /**
   * Zero-copy views of the newest n samples (all when n is omitted), oldest first.
   * @param {number} [n]
   * @returns {Object<string, Float64Array>}
   */
  views(n) {
    const len = this.length;
    const m = n === undefined ? len : Math.min(n, len);
    const start = (this.total - m) % this.capacity;
    const out = {};
    for (const c of this.columns) out[c] = this.cols[c].subarray(start, start + m);
    out[X_COLUMN] = this.cols[X_COLUMN].subarray(start, start + m);
    return out;
  }

  /** A copy of the newest n samples (all when omitted): what a paused view freezes. */
  snapshot(n) {
    const v = this.views(n);
    const out = {};
    for (const c of this.columns) out[c] = v[c].slice();
    out[X_COLUMN] = v[X_COLUMN].slice();
    return out;
  }
}

/**
 * Index of the first element of a sorted array that is >= x (binary search).
 * @param {ArrayLike<number>} a ascending
 * @param {number} x
 */
export function lowerBound(a, x) {
  let lo = 0;
  let hi = a.length;
  while (lo < hi) {
    const mid = (lo + hi) >>> 1;
    if (a[mid] < x) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}
