// The analysis views' numbers, from the ring's columns: pure functions, no DOM. The browser test
// (tests/test_analysis_browser.py) recomputes every array here in Python from the server's samples
// and compares them exactly.
//
// Differences are taken only between consecutive ticks (k and k + 1 both held); across a gap in
// k the value is NaN, never a difference over two ticks mislabelled as one.

/**
 * The phase portraits and the Lyapunov view over one stretch of samples.
 *
 * - ė_k = (e_k − e_{k−1}) / Ts (deg/s), backward difference: the phase portrait's (e, ė).
 * - Δs_k = s_{k+1} − s_k (deg per tick), forward difference: the portrait (s_k, Δs_k).
 * - V_k: the paper's Lyapunov function, eq. (18):
 *       "V_k = 1/2 s_k^2 + 1/(2φ) p̃_k^2",  with  "p̃_k = p_k − p̂_k"  (15)
 *   where φ is the ASMC's adaptation rate (deg per deg of s). The p̃ term needs the true
 *   disturbance p_k, which only a simulated plant streams (p_true); without it (or without an
 *   adaptation rate: plain SMC) V_k = 1/2 s_k^2 (deg²).
 * - ΔV_k = V_{k+1} − V_k (deg²), forward: on a tick with |s_k| > Φ (outside the boundary layer)
 *   the proof's conclusion, eq. (19)-(25), is ΔV ≤ −K_sw |s_k| < 0. `fracDecreasing` is the share
 *   of such ticks where ΔV_k < 0 indeed.
 *
 * @param {Object<string, ArrayLike<number>>} cols the ring's views (k, t, e, s, p_hat, p_true)
 * @param {number} i0 first index of the stretch
 * @param {number} i1 one past its last index
 * @param {{ts: number, layer: number, gamma: number}} opts tick period Ts (s); the boundary layer
 *   half-width Φ (deg, 0: none); the adaptation rate φ of eq. (18) (NaN: none)
 */
export function analyse(cols, i0, i1, opts) {
  const n = Math.max(0, i1 - i0);
  const { ts, layer, gamma } = opts;
  const k = new Array(n);
  const t = new Array(n);
  const e = new Array(n);
  const s = new Array(n);
  const edot = new Array(n);
  const ds = new Array(n);
  const V = new Array(n);
  const dV = new Array(n);
  const pt = cols.p_true;
  const ph = cols.p_hat;
  let withP = gamma > 0 && Number.isFinite(gamma) && !!pt && !!ph;
  for (let j = 0; j < n && withP; j++) {
    if (!Number.isFinite(pt[i0 + j]) || !Number.isFinite(ph[i0 + j])) withP = false;
  }
  for (let j = 0; j < n; j++) {
    const i = i0 + j;
    k[j] = cols.k[i];
    t[j] = cols.t[i];
    e[j] = cols.e[i];
    s[j] = cols.s[i];
    const sv = s[j];
    if (withP) {
      const pe = pt[i] - ph[i];
      V[j] = 0.5 * sv * sv + (pe * pe) / (2 * gamma);
    } else {
      V[j] = 0.5 * sv * sv;
    }
  }
  for (let j = 0; j < n; j++) {
    edot[j] = j > 0 && k[j] === k[j - 1] + 1 ? (e[j] - e[j - 1]) / ts : NaN;
    const next = j + 1 < n && k[j + 1] === k[j] + 1;
    ds[j] = next ? s[j + 1] - s[j] : NaN;
    dV[j] = next ? V[j + 1] - V[j] : NaN;
  }
  let outside = 0;
  let decreasing = 0;
  for (let j = 0; j < n; j++) {
    if (!(Math.abs(s[j]) > layer) || !Number.isFinite(dV[j])) continue;
    outside += 1;
    if (dV[j] < 0) decreasing += 1;
  }
  return {
    k, t, e, s, edot, ds, V, dV,
    layer, ts, gamma: withP ? gamma : NaN, withP,
    outside, decreasing,
    fracDecreasing: outside ? decreasing / outside : NaN,
  };
}
