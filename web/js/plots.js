// uPlot helpers: responsive plots with a shared look, and a registry the tests can read
// (window.pv.plots[key].data is what is drawn).
/* global uPlot */
import { savePlotPng } from "./exports.js";

export const PALETTE = [
  "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd",
  "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f",
];

window.pv = window.pv || {};
window.pv.plots = window.pv.plots || {};

const AXIS = { stroke: "#444", grid: { stroke: "#e6e6e6", width: 1 }, ticks: { stroke: "#ccc" } };

/** Width for the plot in `el`: the container's content box (never the plot's own width). */
function widthOf(el) {
  const cs = getComputedStyle(el);
  const pad = parseFloat(cs.paddingLeft) + parseFloat(cs.paddingRight);
  return Math.max(200, Math.floor(el.clientWidth - pad));
}

/**
 * A plot in `el` (emptied first), as wide as `el`'s content box and following its size.
 * opts: key, title, xLabel, yLabel, series [{label, stroke, width, dash, points, paths, scale}],
 * height, sync (cursor sync key), yRange [lo, hi] or function, yValues (tick formatter),
 * ySplits (fixed ticks), xRange, xAxis (extra x-axis options), scales (extra), data,
 * onCursor (called with the time under the cursor, or null).
 */
export function makePlot(el, opts) {
  el.replaceChildren();
  const series = [
    { label: opts.xLabel || "t (s)", value: (u, v) => (v == null ? "–" : v.toFixed(3)) },
    ...opts.series.map((s, i) => ({
      label: s.label,
      stroke: s.stroke || PALETTE[i % PALETTE.length],
      width: s.width ?? 1.5,
      dash: s.dash,
      spanGaps: s.spanGaps ?? false,
      points: s.points ?? { show: false },
      paths: s.paths,
      scale: s.scale || "y",
      value: s.value || ((u, v) => (v == null ? "–" : fmtTick(v))),
    })),
  ];
  const yScale = { auto: true };
  if (opts.yRange) yScale.range = opts.yRange;
  const yAxis = { ...AXIS, label: opts.yLabel, labelSize: 18, size: 62 };
  if (opts.yValues) yAxis.values = opts.yValues;
  if (opts.ySplits) yAxis.splits = opts.ySplits;
  const hooks = {};
  if (opts.onCursor) {
    hooks.setCursor = [(u) => {
      const i = u.cursor.idx;
      opts.onCursor(i == null ? null : u.data[0][i]);
    }];
  }
  const config = {
    title: opts.title,
    width: widthOf(el),
    height: opts.height || 220,
    series,
    hooks,
    scales: { x: { time: false, ...(opts.xRange ? { range: opts.xRange } : {}) }, y: yScale, ...(opts.scales || {}) },
    axes: [{ ...AXIS, label: opts.xLabel || "t (s)", labelSize: 18, ...(opts.xAxis || {}) }, yAxis],
    legend: { live: true },
    cursor: { drag: { x: true, y: false }, ...(opts.sync ? { sync: { key: opts.sync, setSeries: true } } : {}) },
  };
  const empty = [[], ...opts.series.map(() => [])];
  const u = new uPlot(config, opts.data || empty, el);
  const png = document.createElement("button");
  png.className = "btn small plot-png";
  png.textContent = "PNG";
  png.title = "save this plot as PNG";
  png.addEventListener("click", () => savePlotPng(u, `${(opts.key || "plot").replace(/[^\w.-]+/g, "_")}.png`));
  el.append(png);
  const plot = { key: opts.key, u, el, opts };
  if (opts.key) window.pv.plots[opts.key] = u;
  const ro = new ResizeObserver(() => {
    const w = widthOf(el);
    if (w !== u.width) u.setSize({ width: w, height: u.height });
  });
  ro.observe(el);
  plot.destroy = () => {
    ro.disconnect();
    u.destroy();
    png.remove();
    if (opts.key && window.pv.plots[opts.key] === u) delete window.pv.plots[opts.key];
  };
  return plot;
}

export function fmtTick(v) {
  if (v == null) return "–";
  const a = Math.abs(v);
  if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential(2);
  return Number(v.toPrecision(4)).toString();
}

/** Stepped line (the working mode holds its value until the next sample). */
export function stepped() {
  return uPlot.paths.stepped({ align: 1 });
}

/** Points only, no line (markers such as cracking points). */
export function pointsOnly(stroke, size = 9) {
  return {
    stroke,
    width: 0,
    paths: () => null,
    points: { show: true, size, stroke, fill: "#fff", width: 2 },
    spanGaps: false,
  };
}

/** Merge several (x, y) curves onto one sorted x axis (null where a curve has no point). */
export function alignXY(curves) {
  const xs = [...new Set(curves.flatMap((c) => c.x))].sort((a, b) => a - b);
  const index = new Map(xs.map((x, i) => [x, i]));
  const ys = curves.map((c) => {
    const y = new Array(xs.length).fill(null);
    c.x.forEach((x, i) => {
      y[index.get(x)] = c.y[i];
    });
    return y;
  });
  return [xs, ...ys];
}

/** Throttle redraws of a plot fed by a live stream to one per animation frame. */
export function redrawer(fn, minMs = 150) {
  let pending = false;
  let last = 0;
  return () => {
    if (pending) return;
    pending = true;
    const wait = Math.max(0, minMs - (performance.now() - last));
    setTimeout(() =>
      requestAnimationFrame(() => {
        pending = false;
        last = performance.now();
        fn();
      }), wait);
  };
}
