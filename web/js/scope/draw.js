// The scope's capture plot: one canvas, the capture's signal over time from the trigger (s),
// with the trigger, the level, a band and the two delta cursors. A plain canvas, like the
// analysis plots: the capture is a frozen copy redrawn only when it or a cursor changes, and the
// cursors are the scope's own (uPlot's cursor is synced with the live charts' time axis).

import { extent, fit, polyline } from "../analysis/plot.js";

const PAD = { l: 52, r: 10, t: 20, b: 26 };
const FONT = "11px system-ui, sans-serif";

const fmtv = (v) => (Math.abs(v) >= 100 || v === 0 ? v.toFixed(0) : v.toPrecision(3));

/**
 * Draw a capture.
 * @param {HTMLCanvasElement} canvas
 * @param {{t: ArrayLike<number>, title: string, ylabel: string,
 *          series: {y: ArrayLike<number>, color: string, label: string, dash?: number[]}[],
 *          hlines?: {y: number, label: string, color: string}[],
 *          vlines?: {x: number, label: string, color: string}[],
 *          cursors?: {x: number, label: string, color: string}[]}} p
 * @returns {{pxToT: (px: number) => number, tToPx: (t: number) => number}} the x mapping, in
 *   CSS pixels from the canvas' left edge
 */
export function drawCapture(canvas, p) {
  const { c, w, h } = fit(canvas, 80, 60);
  const xr = extent(p.t);
  if (p.t.length) [xr[0], xr[1]] = [p.t[0], p.t[p.t.length - 1] > p.t[0] ? p.t[p.t.length - 1] : p.t[0] + 1];
  const ys = [];
  for (const s of p.series) for (const v of s.y) ys.push(v);
  const yr = extent(ys, (p.hlines || []).map((l) => l.y));
  const x0 = PAD.l;
  const x1 = w - PAD.r;
  const y0 = PAD.t;
  const y1 = h - PAD.b;
  const tToPx = (t) => x0 + ((t - xr[0]) / (xr[1] - xr[0])) * (x1 - x0);
  const pxToT = (px) => xr[0] + ((px - x0) / (x1 - x0)) * (xr[1] - xr[0]);
  const sy = (y) => y1 - ((y - yr[0]) / (yr[1] - yr[0])) * (y1 - y0);

  c.strokeStyle = "#d5d9df";
  c.lineWidth = 1;
  c.strokeRect(x0 + 0.5, y0 + 0.5, x1 - x0, y1 - y0);
  c.font = `bold ${FONT}`;
  c.fillStyle = "#1b1f24";
  c.textBaseline = "top";
  c.textAlign = "left";
  c.fillText(p.title, x0, 4);
  c.font = FONT;
  c.fillStyle = "#5b6470";
  c.textBaseline = "alphabetic";
  c.fillText(fmtv(xr[0]), x0, h - 8);
  c.textAlign = "right";
  c.fillText(`${fmtv(xr[1])}  t from trigger (s)`, x1, h - 8);
  c.fillText(fmtv(yr[1]), x0 - 4, y0 + 10);
  c.fillText(fmtv(yr[0]), x0 - 4, y1);
  c.save();
  c.translate(12, (y0 + y1) / 2);
  c.rotate(-Math.PI / 2);
  c.textAlign = "center";
  c.fillText(p.ylabel, 0, 0);
  c.restore();

  c.save();
  c.beginPath();
  c.rect(x0, y0, x1 - x0, y1 - y0);
  c.clip();
  const vline = (x, color, dash, width = 1) => {
    const X = Math.round(tToPx(x)) + 0.5;
    c.strokeStyle = color;
    c.lineWidth = width;
    c.setLineDash(dash);
    c.beginPath();
    c.moveTo(X, y0);
    c.lineTo(X, y1);
    c.stroke();
    return X;
  };
  c.textAlign = "left";
  for (const l of p.hlines || []) {
    const Y = Math.round(sy(l.y)) + 0.5;
    c.strokeStyle = l.color;
    c.setLineDash([4, 3]);
    c.beginPath();
    c.moveTo(x0, Y);
    c.lineTo(x1, Y);
    c.stroke();
    c.fillStyle = l.color;
    c.fillText(l.label, x0 + 4, Y - 3);
  }
  // Labels of the vertical lines on staggered rows, so that near lines do not overprint.
  (p.vlines || []).forEach((l, j) => {
    const X = vline(l.x, l.color, [2, 3]);
    c.fillStyle = l.color;
    c.fillText(l.label, X + 3, y1 - 4 - 13 * j);
  });
  for (const s of p.series) {
    c.strokeStyle = s.color;
    c.lineWidth = 1.25;
    c.setLineDash(s.dash || []);
    polyline(c, p.t, s.y, tToPx, sy);
  }
  c.setLineDash([]);
  c.font = `bold ${FONT}`;
  for (const k of p.cursors || []) {
    const X = vline(k.x, k.color, [], 1.5);
    c.fillStyle = k.color;
    c.fillText(k.label, X + 3, y0 + 12);
  }
  c.restore();
  // The legend, right-aligned in the title row.
  c.font = FONT;
  c.textBaseline = "top";
  c.textAlign = "right";
  let lx = x1;
  for (const s of [...p.series].reverse()) {
    c.fillStyle = s.color;
    c.fillText(s.label, lx, 4);
    lx -= c.measureText(s.label).width + 10;
  }
  c.textAlign = "left";
  c.textBaseline = "alphabetic";
  return { pxToT, tToPx };
}
