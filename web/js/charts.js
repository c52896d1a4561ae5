// Drawing: five uPlot charts with synced cursors, x in seconds. Charts are created once; after
// that only setData / setScale are called, from requestAnimationFrame (main.js), never from a
// WebSocket handler. Overlays -- the ±K_sw band on s_k, the saturation limits on u, and the
// event markers on every chart -- are drawn by hooks straight onto uPlot's canvas.

import uPlot from "../vendor/uPlot.esm.js";

const FONT = '10px system-ui, "DejaVu Sans", sans-serif';
const GRID = { stroke: "#e7e9ec", width: 1 };
const TICKS = { stroke: "#c9ced4", width: 1, size: 3 };

/** Marker colours and letters per event kind. */
export const EVENT_STYLE = {
  controller: { color: "#1f5fbf", letter: "G" },
  reference: { color: "#1c7c3a", letter: "R" },
  load: { color: "#b36b00", letter: "L" },
  run: { color: "#5b6470", letter: "▸" },
  alarm: { color: "#c0162b", letter: "!" },
  gap: { color: "#9aa3ad", letter: "…" },
  model: { color: "#1f5fbf", letter: "M" },
  open_loop: { color: "#5b6470", letter: "O" },
  identify: { color: "#ae3ec9", letter: "I" },
  annotation: { color: "#0b7285", letter: "N" },
  control: { color: "#8a5a00", letter: "C" }, // the control lock changed hands (control.js) // a note (annotate.js): its text beside it
};

/** A past run drawn over the charts (runs.js): its θ on chart 1, its e on chart 2. */
export const OVERLAY_STROKE = "#ae3ec9";

/** The runs compared on the charts (runs/compare.js), one colour each, at most four. */
export const COMPARE_STROKES = ["#e8590c", "#2b8a3e", "#1098ad", "#c2255c"];

/** The column of compared run `i`'s quantity `col` (θ, e, u) in the columns drawn. */
export const compareCol = (i, col) => `cmp${i}_${col}`;

/**
 * What each chart shows: columns of the ring, with labels naming the quantity and unit. A series
 * with a `symbol` is a controller signal: what it means depends on the controller's kind, and
 * its label follows the server's "controller_signals" (setSignals).
 */
export const CHART_SPECS = [
  {
    id: "chart-theta",
    yLabel: "deg",
    series: [
      { col: "ref", label: "r ref (deg)", stroke: "#8a939d", width: 1.5, dash: [6, 4] },
      { col: "theta", label: "θ (deg)", stroke: "#1f5fbf", width: 1.25 },
    ],
    overlay: { col: "ov_theta", label: "θ" },
    compare: { col: "theta", label: "θ", unit: "deg" },
  },
  {
    id: "chart-e",
    yLabel: "deg",
    series: [{ col: "e", label: "e (deg)", stroke: "#c0162b", width: 1 }],
    overlay: { col: "ov_e", label: "e" },
    compare: { col: "e", label: "e", unit: "deg" },
  },
  {
    id: "chart-s",
    yLabel: "deg",
    band: true,
    series: [{ col: "s", label: "s_k (deg)", symbol: "s", stroke: "#7b3fb5", width: 1 }],
  },
  {
    id: "chart-p",
    yLabel: "deg",
    series: [
      { col: "p_hat", label: "p̂_k (deg)", symbol: "p̂", stroke: "#1c7c3a", width: 1.25 },
      { col: "p_true", label: "p true (deg)", stroke: "#e07000", width: 1.25, dash: [5, 3], simOnly: true },
    ],
  },
  {
    id: "chart-u",
    yLabel: "V",
    limits: true,
    xLabel: "t (s)",
    compare: { col: "u", label: "u", unit: "V" },
    series: [
      { col: "u", label: "u (V)", stroke: "#1b1f24", width: 1 },
      { col: "u1", label: "u1 (V)", stroke: "#0e8a8a", width: 1 },
      { col: "u2", label: "u2 (V)", stroke: "#a0522d", width: 1 },
    ],
  },
];

const fmtVal = (u, v) => (v == null || v !== v ? "–" : v.toFixed(3));

/**
 * The unit in a signal's meaning: the first parenthesised group that reads as a unit
 * ("... (deg/s)" -> "deg/s"; "(5)", "(b1 + b2)" and "(NaN)" are not units), or "".
 */
export function signalUnit(meaning) {
  for (const m of String(meaning || "").matchAll(/\(([^()]*)\)/g)) {
    const t = m[1].trim();
    if (t !== "NaN" && /^[A-Za-z°µ%]+(?:[/*·^.][A-Za-z0-9°µ%()^]+)*$/.test(t)) return t;
  }
  return "";
}

const linearPaths = uPlot.paths.linear();

/**
 * Finite min/max of the series on a scale. uPlot seeds its min/max scan with the first
 * visible value, so a NaN there (s_k and p̂_k are unknown while the loop holds) makes the
 * whole range NaN; the range functions then fall back to this scan.
 */
function finiteMinMax(u, scaleKey) {
  let lo = Infinity;
  let hi = -Infinity;
  for (let i = 1; i < u.series.length; i++) {
    const s = u.series[i];
    if (s.scale !== scaleKey || !s.show) continue;
    const d = u.data[i];
    for (let j = 0; j < d.length; j++) {
      const v = d[j];
      if (v === null) continue; // a gap (null < x would read it as 0)
      if (v < lo) lo = v;
      if (v > hi) hi = v;
    }
  }
  return lo <= hi ? [lo, hi] : [null, null];
}

const isNum = (v) => typeof v === "number" && v === v;

/** Autoscale over what is drawn (nulls and NaN are not drawn, so not counted). */
function autoRange(u, min, max, key) {
  if (!isNum(min) || !isNum(max)) [min, max] = finiteMinMax(u, key);
  if (!isNum(min) || !isNum(max)) return [-1, 1];
  return uPlot.rangeNum(min, max, 0.1, true);
}

/** Where the charts' y-range choices are kept between visits. */
export const Y_RANGE_KEY = "pam.chartYRange.v1";

function loadYRanges() {
  try {
    const v = JSON.parse(localStorage.getItem(Y_RANGE_KEY) || "{}");
    return v && typeof v === "object" ? v : {};
  } catch {
    return {};
  }
}

/** The diagonal hatch over ticks the loop did not drive (one pattern, made once). */
let hatchPattern = null;
function hatch(c) {
  if (hatchPattern) return hatchPattern;
  const n = Math.round(8 * uPlot.pxRatio);
  const cv = document.createElement("canvas");
  cv.width = cv.height = n;
  const g = cv.getContext("2d");
  g.strokeStyle = "rgba(91, 100, 112, 0.28)";
  g.lineWidth = Math.max(1, uPlot.pxRatio);
  g.beginPath();
  g.moveTo(0, n);
  g.lineTo(n, 0);
  g.moveTo(-n / 2, n / 2);
  g.lineTo(n / 2, -n / 2);
  g.moveTo(n / 2, n + n / 2);
  g.lineTo(n + n / 2, n / 2);
  g.stroke();
  hatchPattern = c.createPattern(cv, "repeat");
  return hatchPattern;
}

/**
 * Path builder for dense data: with at least two samples per pixel column (a 60 s window holds
 * 12,000 samples for ~850 columns), each column is drawn as one filled bar spanning the
 * column's min..max -- including the value the trace came from, so steep stretches stay
 * solid -- and the bars form one polygon. That covers the same pixels as the zig-zag line
 * uPlot would stroke, but a chattering trace (u switching between its limits every tick)
 * becomes a few hundred axis-aligned edges to fill instead of thousands of anti-aliased
 * full-height strokes, which is what kept software-rendered Chromium under 60 frames/s.
 * Sparse data is drawn by uPlot's own linear builder.
 */
function envelopePaths(u, sidx, idx0, idx1) {
  const { left, top, width, height } = u.bbox;
  // A long window's min/max buckets (one per pixel column, two points each) are as dense as
  // that already: drawn as bars from one sample per column on (a zig-zag of strokes would cost
  // the raster what the buckets saved).
  const dense = u._bucketed ? width : 2 * width;
  if (idx1 - idx0 + 1 < dense) return linearPaths(u, sidx, idx0, idx1);
  const s = u.series[sidx];
  const sx = u.scales.x;
  const sy = u.scales[s.scale];
  if (!(sx.max > sx.min) || !(sy.max > sy.min)) return linearPaths(u, sidx, idx0, idx1);
  const xs = u.data[0];
  const ys = u.data[sidx];
  const ncol = Math.ceil(width);
  const kx = width / (sx.max - sx.min);
  const lo = new Float64Array(ncol).fill(Infinity);
  const hi = new Float64Array(ncol).fill(-Infinity);
  let prev = NaN;
  let prevCol = -1;
  for (let i = idx0; i <= idx1; i++) {
    const y = ys[i];
    if (y == null || y !== y) {
      prev = NaN;
      continue;
    }
    let c = Math.floor((xs[i] - sx.min) * kx);
    if (c < 0 || c >= ncol) continue;
    if (y < lo[c]) lo[c] = y;
    if (y > hi[c]) hi[c] = y;
    if (c !== prevCol && prev === prev) {
      if (prev < lo[c]) lo[c] = prev;
      if (prev > hi[c]) hi[c] = prev;
    }
    prev = y;
    prevCol = c;
  }
  const ky = height / (sy.max - sy.min);
  const half = Math.max(0.5, (s.width || 1) * uPlot.pxRatio * 0.5);
  const fill = new Path2D();
  let c = 0;
  while (c < ncol) {
    if (hi[c] === -Infinity) {
      c++;
      continue;
    }
    let end = c;
    while (end + 1 < ncol && hi[end + 1] !== -Infinity) end++;
    // Upper edge left to right, lower edge back: one closed polygon per run of columns.
    fill.moveTo(left + c, top + (sy.max - hi[c]) * ky - half);
    for (let j = c; j <= end; j++) {
      const y = top + (sy.max - hi[j]) * ky - half;
      fill.lineTo(left + j, y);
      fill.lineTo(left + j + 1, y);
    }
    for (let j = end; j >= c; j--) {
      const y = top + (sy.max - lo[j]) * ky + half;
      fill.lineTo(left + j + 1, y);
      fill.lineTo(left + j, y);
    }
    fill.closePath();
    c = end + 1;
  }
  return { stroke: null, fill, clip: null, band: null, gaps: null, flags: 0, _fill: s._stroke };
}

/**
 * The five charts and their shared view.
 *
 * `view` decides the x range: live, the newest `windowS` seconds; paused, the frozen range (or a
 * zoom inside it).
 */
export class ChartGroup {
  /**
   * @param {{
   *   windowS: () => number,
   *   live: () => boolean,
   *   frozenRange: () => [number, number] | null,
   *   events: () => Array<{t: number, kind: string}>,
   *   band: () => {half: number, label: string},
   *   limits: () => {uMax: number},
   *   onZoom: (min: number, max: number) => void,
   *   onResetZoom: () => void,
   *   onDraw: () => void,
   *   idle?: (xmin: number, xmax: number) => Array<[number, number]>,
   *   onYRange?: () => void,
   * }} ctx
   */
  constructor(ctx) {
    this.ctx = ctx;
    this.sync = uPlot.sync("pam");
    this.charts = [];
    this.specs = CHART_SPECS;
    this.simulated = true;
    this.readouts = false;
    this._nan = new Float64Array(0);
    // y range per chart id: {mode: "auto" | "fixed", range: [lo, hi] | null} (localStorage)
    this.yChoice = loadYRanges();
    this.yFixed = {};
    this.idleShown = {}; // chart id -> the hatched stretches drawn last (x in s), for tests
    this._build(CHART_SPECS);
    this._resizeObserver = new ResizeObserver(() => this.resize());
    this._resizeObserver.observe(document.getElementById("charts"));
    this.resize();
  }

  /** Make the charts of `specs`: each one's element (made in #charts when missing) and uPlot. */
  _build(specs) {
    this.specs = specs;
    const box = document.getElementById("charts");
    for (const spec of specs) {
      let el = document.getElementById(spec.id);
      if (!el) {
        el = document.createElement("div");
        el.className = "chart";
        el.id = spec.id;
        el.setAttribute("role", "img");
        el.setAttribute("aria-label", `Chart: ${spec.series.map((x) => x.label).join(", ")}`);
      }
      box.append(el); // in the layout's order
      // A layout's own range wins; else the choice kept from the chart's y button.
      const c = spec.y ? { mode: spec.y === "auto" ? "auto" : "fixed", range: spec.y === "auto" ? null : spec.y } : this.yChoice[spec.id];
      if (spec.y) this.yChoice[spec.id] = c;
      if (c && c.mode === "fixed" && Array.isArray(c.range) && c.range.every(isNum) && c.range[0] < c.range[1]) {
        this.yFixed[spec.id] = c.range;
      } else {
        delete this.yFixed[spec.id];
      }
    }
    for (const spec of specs) this.charts.push(this._make(spec));
    for (const u of this.charts) {
      this._yButton(u);
      const r = document.createElement("div");
      r.className = "readout";
      r.hidden = !this.readouts;
      r.setAttribute("aria-live", "off");
      u.root.parentElement.append(r);
      u._readout = r;
    }
  }

  /**
   * Replace the charts with those of `specs` (a layout, layout.js). The charts' elements not in
   * the new layout are removed, the default's fixed ones (chart-theta ... chart-u) included; any
   * overlay or compared run is taken off (the caller shows it again).
   * @param {Array<Object>} specs chart specs like CHART_SPECS (a custom chart's `y`: "auto" or [lo, hi])
   * @param {boolean} readouts show the latest value of each series beside the legend
   */
  setLayout(specs, readouts) {
    for (const u of this.charts) {
      const el = u.root.parentElement;
      u.destroy();
      if (!specs.some((s) => s.id === el.id)) el.remove();
      else el.replaceChildren();
    }
    this.charts = [];
    this._ov = null;
    this.readouts = !!readouts;
    this._build(specs);
    const sig = this._signals;
    this._signalsKey = undefined;
    if (sig) this.setSignals(sig);
    const sim = this.simulated;
    this.simulated = true;
    this.setSimulated(sim);
    this.resize();
  }

  /**
   * The latest finite value of every series, beside each chart's legend (when readouts are on).
   * @param {Object<string, ArrayLike<number>>} cols the columns drawn
   */
  showReadouts(cols) {
    if (!this.readouts) return;
    for (const u of this.charts) {
      const parts = [];
      for (const s of u._spec.series) {
        const d = cols[s.col];
        let v = NaN;
        if (d) {
          for (let i = d.length - 1; i >= 0 && i >= d.length - 400; i--) {
            if (d[i] != null && d[i] === d[i]) {
              v = d[i];
              break;
            }
          }
        }
        parts.push(`${s.short || s.col} ${v === v ? v.toFixed(3) : "–"}`);
      }
      const text = parts.join("  ");
      if (u._readout.textContent !== text) u._readout.textContent = text;
    }
  }

  /**
   * The x value (s) under a pointer event on one of the charts' plotting areas, or null.
   * @param {MouseEvent} e
   */
  xAt(e) {
    for (const u of this.charts) {
      if (!u.over.contains(e.target)) continue;
      const r = u.over.getBoundingClientRect();
      const x = u.posToVal(e.clientX - r.left, "x");
      return Number.isFinite(x) ? x : null;
    }
    return null;
  }

  _xRange() {
    const ctx = this.ctx;
    return (u, min, max) => {
      if (ctx.live()) {
        const w = ctx.windowS();
        if (max == null || max !== max) return [0, w];
        return [max - w, max];
      }
      if (min == null || max == null) {
        const fr = ctx.frozenRange();
        return fr || [0, ctx.windowS()];
      }
      return [min, max];
    };
  }

  _make(spec) {
    const ctx = this.ctx;
    const el = document.getElementById(spec.id);
    const series = [{ label: "t (s)", value: fmtVal }];
    for (const s of spec.series) {
      series.push({
        label: s.label,
        stroke: s.stroke,
        width: s.width,
        dash: s.dash,
        value: fmtVal,
        points: { show: false },
        // A dashed, smooth reference keeps its dashes; everything else may be dense.
        paths: s.dash && s.col === "ref" ? linearPaths : envelopePaths,
      });
    }
    const yScale = {};
    // A fixed y range chosen on the chart (its "y" button, kept in localStorage) wins.
    const fixedOr = (range) => (u, min, max, key) => {
      const f = this.yFixed[spec.id];
      return f ? f : range(u, min, max, key);
    };
    if (spec.band) {
      yScale.range = (u, min, max, key) => {
        if (!isNum(min) || !isNum(max)) [min, max] = finiteMinMax(u, key);
        const half = ctx.band().half || 1;
        const lo = Math.min(isNum(min) ? min : 0, -half);
        const hi = Math.max(isNum(max) ? max : 0, half);
        return uPlot.rangeNum(lo, hi, 0.1, true);
      };
    } else if (spec.limits) {
      // Fixed while streaming (unless switched to auto): the command's limits and the valves'
      // 0..5 V range.
      yScale.range = (u, min, max, key) => {
        if (this.yMode(spec) === "auto") return autoRange(u, min, max, key);
        const m = ctx.limits().uMax;
        return [-1.25 * m, 5.25];
      };
    } else {
      yScale.range = autoRange;
    }
    yScale.range = fixedOr(yScale.range);
    const hooks = {
      drawAxes: [(u) => this._drawUnder(u, spec)],
      draw: [(u) => this._drawOver(u, spec)],
      setSelect: [(u) => this._selected(u)],
    };
    if (spec === this.specs[this.specs.length - 1]) hooks.draw.push(() => ctx.onDraw());
    const opts = {
      width: Math.max(200, el.clientWidth),
      height: Math.max(60, el.clientHeight - 20),
      scales: { x: { time: false, range: this._xRange() }, y: yScale },
      series,
      axes: [
        {
          font: FONT,
          size: spec.xLabel ? 20 : 18,
          gap: 2,
          grid: GRID,
          ticks: TICKS,
          label: spec.xLabel,
          labelFont: FONT,
          labelSize: spec.xLabel ? 12 : 0,
        },
        {
          font: FONT,
          size: 46,
          gap: 3,
          grid: GRID,
          ticks: TICKS,
          // A function, so a controller signal's unit can change without rebuilding the chart.
          label: (self) => (self._yLabel !== undefined ? self._yLabel : spec.yLabel),
          labelFont: FONT,
          labelSize: 12,
        },
      ],
      legend: { show: true, live: true },
      cursor: {
        sync: { key: this.sync.key, setSeries: false },
        drag: { x: true, y: false, setScale: false },
        points: { size: 5 },
        bind: {
          // Double click returns a zoomed, paused view to the frozen window.
          dblclick: () => () => {
            ctx.onResetZoom();
            return null;
          },
        },
      },
      hooks,
    };
    const data = [new Float64Array(0), ...spec.series.map(() => new Float64Array(0))];
    const u = new uPlot(opts, data, el);
    u._spec = spec;
    return u;
  }

  /**
   * Name the controller signals (s, p_hat) after what they mean for the controller in force:
   * the legend, the y axis's unit and the chart's accessible name.
   * @param {Object<string, string>} signals e.g. {"s": "sliding variable ... (deg/s)", "p_hat": "..."}
   * @returns {boolean} whether anything changed (the caller redraws)
   */
  setSignals(signals) {
    if (!signals || typeof signals !== "object") return false;
    const key = JSON.stringify(signals);
    if (key === this._signalsKey) return false;
    this._signals = signals;
    this._signalsKey = key;
    for (const u of this.charts) {
      const spec = u._spec;
      let named = false;
      spec.series.forEach((s, i) => {
        const meaning = s.symbol ? signals[s.col] : undefined;
        if (typeof meaning !== "string" || !meaning) return;
        const label = `${s.symbol}: ${meaning}`;
        u.series[i + 1].label = label;
        const row = u.root.querySelectorAll(".u-legend .u-series")[i + 1];
        const text = row && row.querySelector(".u-label");
        if (text) text.textContent = label;
        if (!named) {
          named = true;
          u._yLabel = signalUnit(meaning);
          u._signalLabel = label;
          document.getElementById(spec.id).setAttribute("aria-label", `Chart: ${label}`);
        }
      });
      if (named) u.redraw(false, true);
    }
    this.resize();
    return true;
  }

  /** A chart's y range mode: "fixed" (a range held) or "auto"; the u chart is fixed at its limits
   * unless switched to auto. */
  yMode(spec) {
    const c = this.yChoice[spec.id];
    if (c && (c.mode === "auto" || c.mode === "fixed")) return c.mode;
    return spec.limits ? "fixed" : "auto";
  }

  /**
   * Fix a chart's y range (the one shown now, or `range`) or let it autoscale; kept in
   * localStorage for the next visit.
   * @param {string} id the chart's element id
   * @param {"auto" | "fixed"} mode
   * @param {[number, number]} [range]
   */
  setYRange(id, mode, range) {
    const u = this.charts.find((c) => c._spec.id === id);
    if (!u) return;
    const spec = u._spec;
    if (mode === "fixed") {
      // The u chart's own fixed range is its limits; any other chart holds what it shows.
      const r = range || (spec.limits ? null : [u.scales.y.min, u.scales.y.max]);
      if (r) this.yFixed[id] = r;
      else delete this.yFixed[id];
      this.yChoice[id] = { mode, range: r };
    } else {
      delete this.yFixed[id];
      this.yChoice[id] = { mode: "auto", range: null };
    }
    try {
      localStorage.setItem(Y_RANGE_KEY, JSON.stringify(this.yChoice));
    } catch {
      // private mode or full: the choice holds for this visit
    }
    this._yButtonShow(u);
    if (this.ctx.onYRange) this.ctx.onYRange(); // a redraw runs the range functions again
  }

  _yButton(u) {
    const spec = u._spec;
    const b = document.createElement("button");
    b.type = "button";
    b.className = "yrange";
    b.id = `yr-${spec.id}`;
    b.addEventListener("click", () => this.setYRange(spec.id, this.yMode(spec) === "auto" ? "fixed" : "auto"));
    document.getElementById(spec.id).append(b);
    u._yBtn = b;
    this._yButtonShow(u);
  }

  _yButtonShow(u) {
    const spec = u._spec;
    const mode = this.yMode(spec);
    const b = u._yBtn;
    const r = this.yFixed[spec.id];
    b.textContent = mode === "fixed" ? "y fixed" : "y auto";
    b.setAttribute("aria-pressed", String(mode === "fixed"));
    const what = (document.getElementById(spec.id).getAttribute("aria-label") || spec.id).replace(/^Chart: /, "");
    b.setAttribute("aria-label", `y range of ${what}: ${mode}`);
    b.title =
      mode === "fixed"
        ? `y range fixed${r ? ` at ${r[0].toPrecision(3)} … ${r[1].toPrecision(3)}` : " at the command's limits"}; click to autoscale (kept for your next visit)`
        : "y range autoscaled over what is drawn; click to hold the range shown now (kept for your next visit)";
  }

  /** The legend labels now shown, chart by chart (for tests). */
  legendLabels() {
    return this.charts.map((u) => u.series.slice(1).map((s) => s.label));
  }

  /** Show or hide the true disturbance (only the simulated plant knows it). */
  setSimulated(sim) {
    if (sim === this.simulated) return;
    this.simulated = sim;
    for (const u of this.charts) {
      u._spec.series.forEach((s, i) => {
        if (s.simOnly) u.setSeries(i + 1, { show: sim });
      });
    }
  }

  /**
   * Draw a past run over the charts that have an overlay slot, or stop drawing it (null). The
   * series exists only while an overlay is shown, so without one the charts cost what they did.
   * @param {{label: string} | null} ov e.g. {label: "run 12"}
   */
  setOverlay(ov) {
    this._ov = ov;
    for (const u of this.charts) {
      const slot = u._spec.overlay;
      if (!slot) continue;
      if (u._ovIdx) {
        const i = u._ovIdx;
        u.delSeries(i);
        u._ovIdx = 0;
        u.setData(u.data.filter((_, j) => j !== i));
      }
      if (ov) {
        u.addSeries({
          label: `${slot.label} ${ov.label} (deg)`,
          stroke: OVERLAY_STROKE,
          width: 1.25,
          value: fmtVal,
          points: { show: false },
          paths: envelopePaths,
        });
        u._ovIdx = u.series.length - 1;
        u.setData([...u.data, this._blank(u.data[0].length)]);
      }
    }
    this.resize();
  }

  /**
   * Draw compared runs on the charts with a compare slot (θ, e, u), or none ([]): one series per
   * run and chart, read from the columns `compareCol(i, col)`. They come before a single-run
   * overlay, which stays the last series (it is taken off and put back around the change).
   * @param {{label: string}[]} runs e.g. [{label: "run 12"}, {label: "run 14"}]
   */
  setCompare(runs) {
    const ov = this._ov || null;
    if (ov) this.setOverlay(null);
    for (const u of this.charts) {
      const slot = u._spec.compare;
      if (!slot) continue;
      const base = 1 + u._spec.series.length;
      while (u.series.length > base) u.delSeries(u.series.length - 1);
      u._cmpCols = [];
      runs.forEach((r, i) => {
        u.addSeries({
          label: `${slot.label} ${r.label} (${slot.unit})`,
          stroke: COMPARE_STROKES[i % COMPARE_STROKES.length],
          width: 1.25,
          value: fmtVal,
          points: { show: false },
          paths: envelopePaths,
        });
        u._cmpCols.push(compareCol(i, slot.col));
      });
      const n = u.data[0].length;
      u.setData([...u.data.slice(0, base), ...u._cmpCols.map(() => this._blank(n))]);
    }
    if (ov) this.setOverlay(ov);
    this.resize();
  }

  /** n unknown values (NaN), without allocating per frame. */
  _blank(n) {
    if (this._nan.length < n) this._nan = new Float64Array(Math.max(n, 2 * this._nan.length)).fill(NaN);
    return this._nan.subarray(0, n);
  }

  resize() {
    for (const u of this.charts) {
      const el = u.root.parentElement;
      const legend = u.root.querySelector(".u-legend");
      const lh = legend ? legend.offsetHeight : 16;
      const w = Math.max(200, el.clientWidth);
      const h = Math.max(50, el.clientHeight - lh - 2);
      if (w !== u.width || h !== u.height) u.setSize({ width: w, height: h });
    }
  }

  /**
   * Redraw every chart from the given columns (zero-copy views while live, a snapshot while
   * paused), synchronously (uPlot's batch), so the caller can time the draw.
   * @param {Object<string, ArrayLike<number>>} cols
   * @param {[number, number] | null} range explicit x range (paused), or null (live)
   */
  draw(cols, range) {
    for (const u of this.charts) {
      u._bucketed = !!cols.bucketed; // min/max buckets (a long window, main.js)
      // x: the loop's clock k·Ts (the ring's derived column), monotonic across runs; t is run time
      const x = cols.x || cols.t;
      const data = [x];
      // A column the ring does not hold (before the server's hello lists them) is unknown.
      for (const s of u._spec.series) data.push(cols[s.col] || this._blank(x.length));
      for (const c of u._cmpCols || []) data.push(cols[c] || this._blank(x.length));
      if (u._ovIdx) data.push(cols[u._spec.overlay.col] || this._blank(x.length));
      u.batch(() => {
        u.setData(data);
        if (range) u.setScale("x", { min: range[0], max: range[1] });
      });
    }
  }

  /** The x range now shown (s). */
  xRange() {
    const sc = this.charts[0].scales.x;
    return [sc.min, sc.max];
  }

  _selected(u) {
    const sel = u.select;
    if (sel.width < 3) return;
    const min = u.posToVal(sel.left, "x");
    const max = u.posToVal(sel.left + sel.width, "x");
    // Clear every chart's selection box (the drag is mirrored on all of them by the sync).
    for (const c of this.charts) c.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
    if (max > min) this.ctx.onZoom(min, max);
  }

  _drawUnder(u, spec) {
    const c = u.ctx;
    const { left, top, width, height } = u.bbox;
    this._drawIdle(u, spec);
    if (spec.band) {
      const { half, label } = this.ctx.band();
      if (half > 0) {
        const y1 = u.valToPos(half, "y", true);
        const y0 = u.valToPos(-half, "y", true);
        c.save();
        c.beginPath();
        c.rect(left, top, width, height);
        c.clip();
        c.fillStyle = "rgba(123, 63, 181, 0.10)";
        c.fillRect(left, y1, width, y0 - y1);
        c.strokeStyle = "rgba(123, 63, 181, 0.55)";
        c.setLineDash([4, 3]);
        c.lineWidth = 1;
        c.beginPath();
        c.moveTo(left, y1);
        c.lineTo(left + width, y1);
        c.moveTo(left, y0);
        c.lineTo(left + width, y0);
        c.stroke();
        c.restore();
      }
    }
    if (spec.limits) {
      const m = this.ctx.limits().uMax;
      c.save();
      c.lineWidth = 1;
      c.setLineDash([5, 3]);
      c.font = FONT.replace("10px", `${Math.round(10 * uPlot.pxRatio)}px`);
      c.textBaseline = "bottom";
      for (const [v, col, txt] of [
        [m, "#c0162b", `+u_max ${m} V`],
        [-m, "#c0162b", `−u_max`],
        [0, "#9aa3ad", ""],
        [5, "#9aa3ad", "valve 5 V"],
      ]) {
        const y = u.valToPos(v, "y", true);
        c.strokeStyle = col;
        c.beginPath();
        c.moveTo(left, y);
        c.lineTo(left + width, y);
        c.stroke();
        if (txt) {
          c.fillStyle = col;
          c.fillText(txt, left + 4, y - 1);
        }
      }
      c.restore();
    }
  }

  /** Hatch the stretches of the data the loop did not drive (stopped, safe state, open loop). */
  _drawIdle(u, spec) {
    const xs = u.data[0];
    const shown = [];
    this.idleShown[spec.id] = shown;
    if (!this.ctx.idle || !xs || xs.length < 2) return;
    const xmin = Math.max(u.scales.x.min, xs[0]);
    const xmax = Math.min(u.scales.x.max, xs[xs.length - 1]);
    if (!(xmax > xmin)) return;
    const c = u.ctx;
    const { top, height } = u.bbox;
    c.save();
    c.fillStyle = hatch(c);
    for (const [a, b] of this.ctx.idle(xmin, xmax)) {
      const x0 = Math.max(a, xmin);
      const x1 = Math.min(b, xmax);
      if (!(x1 > x0)) continue;
      shown.push([x0, x1]);
      const p0 = u.valToPos(x0, "x", true);
      const p1 = u.valToPos(x1, "x", true);
      c.fillRect(p0, top, p1 - p0, height);
      if (spec === this.specs[0] && p1 - p0 > 90 * uPlot.pxRatio) {
        c.fillStyle = "rgba(91, 100, 112, 0.9)";
        c.font = `${Math.round(10 * uPlot.pxRatio)}px system-ui, sans-serif`;
        c.textBaseline = "top";
        c.textAlign = "left";
        c.fillText("not driving: no r, no e", p0 + 4 * uPlot.pxRatio, top + 4 * uPlot.pxRatio);
        c.fillStyle = hatch(c);
      }
    }
    c.restore();
  }

  _drawOver(u, spec) {
    const c = u.ctx;
    const { left, top, width, height } = u.bbox;
    if (spec.band) {
      // The band's name goes on top of the trace, at the right-hand end of its upper edge.
      const { half, label } = this.ctx.band();
      if (half > 0) {
        c.save();
        c.font = `bold ${Math.round(10 * uPlot.pxRatio)}px system-ui, sans-serif`;
        c.fillStyle = "rgba(123, 63, 181, 0.95)";
        c.textAlign = "right";
        c.textBaseline = "bottom";
        c.fillText(label, left + width - 4, Math.max(top + 12 * uPlot.pxRatio, u.valToPos(half, "y", true) - 1));
        c.restore();
      }
    }
    const events = this.ctx.events();
    // The markers drawn last, per chart (tests read them: {kind, t, text}).
    const drawn = (this.markersDrawn ||= {});
    const mine = (drawn[u.root.id || u.root.parentElement?.id || this.charts.indexOf(u)] = []);
    if (!events.length) return;
    const xmin = u.scales.x.min;
    const xmax = u.scales.x.max;
    c.save();
    c.lineWidth = Math.max(1, uPlot.pxRatio);
    c.font = `bold ${Math.round(10 * uPlot.pxRatio)}px system-ui, sans-serif`;
    c.textAlign = "center";
    c.textBaseline = "top";
    for (const ev of events) {
      if (ev.t < xmin || ev.t > xmax) continue;
      const st = EVENT_STYLE[ev.kind] || EVENT_STYLE.run;
      const x = Math.round(u.valToPos(ev.t, "x", true)) + 0.5;
      c.strokeStyle = st.color;
      c.setLineDash([3, 2]);
      c.beginPath();
      c.moveTo(x, top);
      c.lineTo(x, top + height);
      c.stroke();
      c.fillStyle = st.color;
      // The letter sits right of its line, or left of it at the right-hand edge.
      const dx = x + 12 * uPlot.pxRatio > left + width ? -6 : 6;
      c.fillText(st.letter, x + dx * uPlot.pxRatio, top + 1);
      mine.push({ kind: ev.kind, t: ev.t, text: ev.text });
      if (ev.kind === "annotation" && u === this.charts[0] && ev.note) {
        // The note itself, on the first chart, cut short (the whole text is in the event).
        const label = ev.note.length > 40 ? `${ev.note.slice(0, 39)}…` : ev.note;
        c.save();
        c.textAlign = dx < 0 ? "right" : "left";
        c.fillText(label, x + (dx < 0 ? -12 : 12) * uPlot.pxRatio, top + 1);
        c.restore();
      }
    }
    c.restore();
  }
}
