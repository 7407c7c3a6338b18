// uPlot helpers: responsive plots with a shared look, a PNG of each (drawn again at
// PNG_WIDTH_PX, named after what it shows), and a registry the tests can read
// (window.pv.plots[key].data is what is drawn).
/* global uPlot */
import { saveBlob } from "./exports.js";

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
 * onCursor (called with the time under the cursor, or null), fileName (the PNG's name without
 * ".png", or a function giving it; default the key).
 */
export function makePlot(el, opts) {
  el.replaceChildren();
  const hooks = {};
  if (opts.onCursor) {
    hooks.setCursor = [(u) => {
      const i = u.cursor.idx;
      opts.onCursor(i == null ? null : u.data[0][i]);
    }];
  }
  const config = { ...plotConfig(opts, widthOf(el), opts.height || 220), hooks };
  config.cursor = { ...config.cursor, ...(opts.sync ? { sync: { key: opts.sync, setSeries: true } } : {}) };
  const empty = [[], ...opts.series.map(() => [])];
  const u = new uPlot(config, opts.data || empty, el);
  const png = document.createElement("button");
  png.className = "btn small plot-png";
  png.textContent = "PNG";
  png.title = "save this plot as PNG";
  png.setAttribute("aria-label", `save the plot “${opts.title || opts.key || "plot"}” as PNG`);
  png.addEventListener("click", () => {
    const name = typeof opts.fileName === "function" ? opts.fileName() : opts.fileName || opts.key || "plot";
    savePlotPng(u, opts, `${String(name).replace(/[^\w.-]+/g, "_").replace(/^_+|_+$/g, "")}.png`);
  });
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

/** The uPlot options of a plot (fresh objects each time: uPlot keeps state in them). */
export function plotConfig(opts, width, height) {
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
  return {
    title: opts.title,
    width,
    height,
    series,
    scales: { x: { time: false, ...(opts.xRange ? { range: opts.xRange } : {}) }, y: yScale, ...(opts.scales || {}) },
    axes: [{ ...AXIS, label: opts.xLabel || "t (s)", labelSize: 18, ...(opts.xAxis || {}) }, yAxis],
    legend: { live: true },
    cursor: { drag: { x: true, y: false } },
  };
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

export const PNG_WIDTH_PX = 1600;
/** Height of a PNG for a plot of this aspect (width / height), within sensible bounds. */
function pngHeight(aspect) {
  return Math.round(Math.min(1000, Math.max(600, PNG_WIDTH_PX / aspect)));
}

/**
 * A plot as a PNG of PNG_WIDTH_PX CSS pixels (times the screen's pixel ratio): the plot drawn
 * again off screen at that size with the same data, series shown and time range, under its
 * title and a legend of the series shown (on white).
 */
export function savePlotPng(u, opts, filename) {
  const holder = document.createElement("div");
  holder.className = "png-render"; // off screen (style.css)
  document.body.append(holder);
  const height = pngHeight(u.width / u.height);
  const config = plotConfig({ ...opts, title: undefined }, PNG_WIDTH_PX, height);
  config.legend = { show: false };
  config.cursor = { show: false };
  config.series.forEach((s, i) => {
    s.show = u.series[i]?.show !== false;
  });
  const xs = u.scales.x;
  if (Number.isFinite(xs.min) && Number.isFinite(xs.max)) config.scales.x = { ...config.scales.x, range: () => [xs.min, xs.max] };
  // uPlot sizes and draws its canvas on the next microtask: compose once it has drawn
  let drawn = false;
  config.hooks = { draw: [(big) => {
    if (drawn) return;
    drawn = true;
    compose(big, opts, config, filename);
    big.destroy();
    holder.remove();
  }] };
  new uPlot(config, u.data, holder);
}

/** The PNG of a plot drawn off screen: title, legend of the series shown, the plot. */
function compose(big, opts, config, filename) {
  const src = big.ctx.canvas;
  const ratio = src.width / PNG_WIDTH_PX;
  const shown = config.series.slice(1).map((s, i) => ({ label: s.label, stroke: opts.series[i].stroke || PALETTE[i % PALETTE.length], show: s.show }))
    .filter((s) => s.show);
  const font = 14 * ratio;
  const probe = document.createElement("canvas").getContext("2d");
  probe.font = `${font}px system-ui, sans-serif`;
  // the legend's rows: swatch and label, wrapped at the image's width
  const rows = [[]];
  let x = 10 * ratio;
  for (const s of shown) {
    const w = 28 * ratio + probe.measureText(s.label).width + 18 * ratio;
    if (x + w > src.width && rows.at(-1).length) {
      rows.push([]);
      x = 10 * ratio;
    }
    rows.at(-1).push({ ...s, x });
    x += w;
  }
  const head = 36 * ratio;
  const line = 22 * ratio;
  const out = document.createElement("canvas");
  out.width = src.width;
  out.height = src.height + head + rows.length * line + 6 * ratio;
  const ctx = out.getContext("2d");
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, out.width, out.height);
  ctx.fillStyle = "#1d2430";
  ctx.font = `bold ${20 * ratio}px system-ui, sans-serif`;
  ctx.fillText(opts.title || "", 10 * ratio, 26 * ratio);
  ctx.font = `${font}px system-ui, sans-serif`;
  rows.forEach((row, k) => {
    const y = head + k * line + line / 2;
    for (const s of row) {
      ctx.strokeStyle = s.stroke;
      ctx.lineWidth = 3 * ratio;
      ctx.beginPath();
      ctx.moveTo(s.x, y);
      ctx.lineTo(s.x + 22 * ratio, y);
      ctx.stroke();
      ctx.fillStyle = "#1d2430";
      ctx.fillText(s.label, s.x + 28 * ratio, y + font / 3);
    }
  });
  ctx.drawImage(src, 0, head + rows.length * line + 6 * ratio);
  window.pv.lastPng = { filename, width: out.width, height: out.height }; // read by the browser tests
  out.toBlob((blob) => saveBlob(blob, filename), "image/png");
}
