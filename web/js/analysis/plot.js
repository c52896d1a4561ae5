// Plain-canvas plots for the analysis panel: a fading scatter (phase portraits) and a line over
// time. A canvas, not uPlot: a phase portrait is a few thousand (x, y) points drawn in a handful
// of alpha bands with two vertical lines, redrawn whole a few times a second -- uPlot's scatter
// mode would need one series (and one x array) per alpha band and a custom points builder for
// the same picture, and its synced time cursor means nothing on these axes.

const PAD = { l: 46, r: 8, t: 18, b: 22 };
const FONT = "10px system-ui, sans-serif";
/** Oldest to newest: the older a point, the lighter it is drawn. */
export const ALPHA_BANDS = [0.12, 0.25, 0.5, 1.0];

/** Size the canvas' backing store to its CSS box (at least min_w x min_h CSS px), cleared;
 * returns the 2D context and the box (CSS px). */
export function fit(canvas, minW = 50, minH = 50) {
  const r = window.devicePixelRatio || 1;
  const w = Math.max(minW, canvas.clientWidth);
  const h = Math.max(minH, canvas.clientHeight);
  if (canvas.width !== Math.round(w * r) || canvas.height !== Math.round(h * r)) {
    canvas.width = Math.round(w * r);
    canvas.height = Math.round(h * r);
  }
  const c = canvas.getContext("2d");
  c.setTransform(r, 0, 0, r, 0, 0);
  c.clearRect(0, 0, w, h);
  return { c, w, h };
}

/** [lo, hi] over the finite values, widened a little; [-1, 1] when there are none. */
export function extent(values, also = []) {
  let lo = Infinity;
  let hi = -Infinity;
  for (const arr of [values, also]) {
    for (const v of arr) {
      if (!Number.isFinite(v)) continue;
      if (v < lo) lo = v;
      if (v > hi) hi = v;
    }
  }
  if (!(hi >= lo)) return [-1, 1];
  if (hi === lo) return [lo - 1, hi + 1];
  const m = 0.05 * (hi - lo);
  return [lo - m, hi + m];
}

function frame(c, w, h, xr, yr, title, xlabel, ylabel) {
  c.strokeStyle = "#d5d9df";
  c.lineWidth = 1;
  c.strokeRect(PAD.l + 0.5, PAD.t + 0.5, w - PAD.l - PAD.r, h - PAD.t - PAD.b);
  c.fillStyle = "#1b1f24";
  c.font = `bold ${FONT}`;
  c.textBaseline = "top";
  c.fillText(title, PAD.l, 3);
  c.font = FONT;
  c.fillStyle = "#5b6470";
  c.textBaseline = "alphabetic";
  const fmtv = (v) => (Math.abs(v) >= 100 || v === 0 ? v.toFixed(0) : v.toPrecision(3));
  c.textAlign = "left";
  c.fillText(fmtv(xr[0]), PAD.l, h - 6);
  c.textAlign = "right";
  c.fillText(`${fmtv(xr[1])}  ${xlabel}`, w - PAD.r, h - 6);
  c.fillText(fmtv(yr[1]), PAD.l - 3, PAD.t + 9);
  c.fillText(fmtv(yr[0]), PAD.l - 3, h - PAD.b);
  c.save();
  c.translate(10, (PAD.t + h - PAD.b) / 2);
  c.rotate(-Math.PI / 2);
  c.textAlign = "center";
  c.fillText(ylabel, 0, 0);
  c.restore();
  c.textAlign = "left";
  const sx = (x) => PAD.l + ((x - xr[0]) / (xr[1] - xr[0])) * (w - PAD.l - PAD.r);
  const sy = (y) => h - PAD.b - ((y - yr[0]) / (yr[1] - yr[0])) * (h - PAD.t - PAD.b);
  // The zero axes, where they are in view.
  c.strokeStyle = "#eceff3";
  if (xr[0] < 0 && xr[1] > 0) {
    c.beginPath();
    c.moveTo(sx(0), PAD.t);
    c.lineTo(sx(0), h - PAD.b);
    c.stroke();
  }
  if (yr[0] < 0 && yr[1] > 0) {
    c.beginPath();
    c.moveTo(PAD.l, sy(0));
    c.lineTo(w - PAD.r, sy(0));
    c.stroke();
  }
  return { sx, sy };
}

/**
 * A phase portrait: points (x_j, y_j) oldest to newest, in ALPHA_BANDS, plus vertical lines.
 * @param {HTMLCanvasElement} canvas
 * @param {{x: number[], y: number[], title: string, xlabel: string, ylabel: string,
 *          color: string, vlines?: {x: number, label: string}[]}} p
 */
export function scatter(canvas, p) {
  const { c, w, h } = fit(canvas);
  const vx = (p.vlines || []).map((l) => l.x);
  const xr = extent(p.x, vx);
  const yr = extent(p.y);
  const { sx, sy } = frame(c, w, h, xr, yr, p.title, p.xlabel, p.ylabel);
  const n = p.x.length;
  const nb = ALPHA_BANDS.length;
  c.fillStyle = p.color;
  for (let b = 0; b < nb; b++) {
    c.globalAlpha = ALPHA_BANDS[b];
    const j0 = Math.floor((b * n) / nb);
    const j1 = Math.floor(((b + 1) * n) / nb);
    for (let j = j0; j < j1; j++) {
      const x = p.x[j];
      const y = p.y[j];
      if (!Number.isFinite(x) || !Number.isFinite(y)) continue;
      c.fillRect(sx(x) - 1, sy(y) - 1, 2.5, 2.5);
    }
  }
  c.globalAlpha = 1;
  c.strokeStyle = "#b36b00";
  c.fillStyle = "#b36b00";
  c.setLineDash([4, 3]);
  for (const l of p.vlines || []) {
    const X = Math.round(sx(l.x)) + 0.5;
    c.beginPath();
    c.moveTo(X, PAD.t);
    c.lineTo(X, h - PAD.b);
    c.stroke();
    // The negative line's label to its left, the positive's to its right: they never overlap.
    c.textAlign = l.x < 0 ? "right" : "left";
    c.fillText(l.label, l.x < 0 ? X - 3 : X + 3, PAD.t + 10);
    c.textAlign = "left";
  }
  c.setLineDash([]);
}

/**
 * Lines over time: one or more series sharing the x (s) and y axes.
 * @param {HTMLCanvasElement} canvas
 * @param {{t: number[], series: {y: number[], color: string, label: string, dots?: boolean}[],
 *          title: string,
 *          ylabel: string}} p
 */
export function lines(canvas, p) {
  const { c, w, h } = fit(canvas);
  const xr = extent(p.t);
  const all = p.series.flatMap((s) => s.y);
  const yr = extent(all);
  const { sx, sy } = frame(c, w, h, xr, yr, p.title, "t (s)", p.ylabel);
  let lx = w - PAD.r;
  c.textAlign = "right";
  for (const s of [...p.series].reverse()) {
    if (s.dots) {
      c.fillStyle = s.color;
      for (let j = 0; j < p.t.length; j++) {
        if (Number.isFinite(s.y[j])) c.fillRect(sx(p.t[j]) - 1, sy(s.y[j]) - 1, 2.5, 2.5);
      }
      c.fillText(s.label, lx, 12);
      lx -= c.measureText(s.label).width + 10;
      continue;
    }
    c.strokeStyle = s.color;
    c.lineWidth = 1;
    polyline(c, p.t, s.y, sx, sy);
    c.fillStyle = s.color;
    c.fillText(s.label, lx, 12);
    lx -= c.measureText(s.label).width + 10;
  }
  c.textAlign = "left";
}

/** Stroke y against t as one path, broken where y is not finite (the caller sets the style). */
export function polyline(c, t, y, toX, toY) {
  c.beginPath();
  let pen = false;
  for (let j = 0; j < t.length; j++) {
    const v = y[j];
    if (!Number.isFinite(v)) {
      pen = false;
      continue;
    }
    if (pen) c.lineTo(toX(t[j]), toY(v));
    else c.moveTo(toX(t[j]), toY(v));
    pen = true;
  }
  c.stroke();
}
