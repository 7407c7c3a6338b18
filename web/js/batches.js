// Batches: create a sweep over run-config fields, follow it, sort its metrics table, open its
// runs, download the table as CSV (in the displayed units) and plot a metric against a swept
// field (one line per combination of the others). Swept values are typed in the displayed
// units too: gain errors in %, angles in the page's angle unit.
import { api, ApiError } from "./api.js";
import { emit, on, RUN_STARTED, UNITS_CHANGED } from "./events.js";
import { saveCsv } from "./exports.js";
import { batchLabel, escapeHtml, fmt } from "./labels.js";
import { makePlot, PALETTE } from "./plots.js";
import { collect } from "./runform.js";
import { metricDefs, units } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);

export const SWEEP_FIELDS = [
  "payload_kg", "controller", "modes", "duration_s", "disturbance_nm",
  "gains.k1", "gains.k2", "gains.k3", "gains.kp", "gains.eps2", "gains.eps3",
  ...[0, 1, 2, 3, 4].flatMap((i) => [`valves[${i}].gain_error`, `valves[${i}].deadband_shift_pct`]),
  "adaptation.gamma[0]", "adaptation.gamma[1]", "adaptation.gamma[2]", "adaptation.gamma[3]",
  "trajectory.q_end_rad", "trajectory.v_max_rad_s", "trajectory.dwell_s",
];

/** How a swept field is shown: a gain error in %, an angle (or its rates) in the angle unit. */
function fieldUnit(path) {
  if (/gain_error$/.test(path)) return { unit: "%", show: (v) => v * 100, si: (v) => v / 100 };
  const m = path.match(/_rad(_s(\d)?)?$/);
  if (m) {
    const power = m[1] ? Number(m[2] || 1) : 0;
    return { unit: units.angleLabel(power), show: (v) => units.a(v), si: (v) => units.si("angle", v) };
  }
  const u = path.match(/_(kg|s|nm|pct)$/);
  const names = { kg: "kg", s: "s", nm: "N·m", pct: "%" };
  return { unit: u ? names[u[1]] : "", show: (v) => v, si: (v) => v };
}

let root;
let hooks;
let batch = null;
let sortKey = null;
let sortDir = 1;
let timer = null;
let plot = null;

export function initBatches(el, h = {}) {
  root = el;
  hooks = h;
  const dl = $("#bt-fields", root);
  for (const f of SWEEP_FIELDS) dl.append(new Option(f));
  $("#bt-add", root).addEventListener("click", () => addRow());
  addRow("payload_kg", "0, 25");
  addRow("controller", "arc, drc");
  $("#bt-create", root).addEventListener("click", () => create());
  $("#bt-x", root).addEventListener("change", () => drawPlot());
  $("#bt-y", root).addEventListener("change", () => drawPlot());
  $("#bt-csv", root).addEventListener("click", () => batch && saveTable());
  fillMetricOptions();
  on(UNITS_CHANGED, () => {
    fillMetricOptions();
    root.querySelectorAll(".sweep-row").forEach(updateRowUnit);
    if (batch) {
      drawTable();
      drawPlot();
    }
  });
  refreshList();
}

function fillMetricOptions() {
  const sel = $("#bt-y", root);
  const keep = sel.value;
  sel.replaceChildren(...metricDefs().map((m) => new Option(`${m.label} (${m.unit})`, m.key)));
  if (keep) sel.value = keep;
}

function updateRowUnit(row) {
  const u = fieldUnit(row.querySelector(".bt-path").value.trim()).unit;
  row.querySelector(".bt-unit").textContent = u;
}

function addRow(path = "", values = "") {
  const row = document.createElement("div");
  row.className = "sweep-row";
  row.innerHTML = `
    <input class="bt-path" list="bt-fields" placeholder="field, e.g. gains.k1" value="${escapeHtml(path)}" aria-label="swept field">
    <input class="bt-values" placeholder="values, comma separated" value="${escapeHtml(values)}" aria-label="values">
    <span class="bt-unit muted small"></span>
    <button class="btn small bt-remove" title="remove">✕</button>
    <div class="field-error"></div>`;
  row.querySelector(".bt-remove").addEventListener("click", () => row.remove());
  row.querySelector(".bt-path").addEventListener("input", () => updateRowUnit(row));
  $("#bt-rows", root).append(row);
  updateRowUnit(row);
}

function parseValues(text, path) {
  const u = fieldUnit(path);
  return text
    .split(",")
    .map((s) => s.trim())
    .filter((s) => s.length)
    .map((s) => (Number.isFinite(Number(s)) ? u.si(Number(s)) : s));
}

async function create() {
  const err = $("#bt-error", root);
  err.hidden = true;
  root.querySelectorAll(".sweep-row .field-error").forEach((e) => {
    e.textContent = "";
  });
  const sweep = {};
  const rows = new Map();
  for (const row of root.querySelectorAll(".sweep-row")) {
    const path = row.querySelector(".bt-path").value.trim();
    if (!path) continue;
    sweep[path] = parseValues(row.querySelector(".bt-values").value, path);
    rows.set(path, row);
  }
  const base = $("#bt-use-form", root).checked ? collect() : {};
  const dur = $("#bt-duration", root).value.trim();
  if (dur) base.duration_s = Number(dur);
  const name = $("#bt-name", root).value.trim();
  try {
    const b = await api.createBatch(name ? { name, base, sweep } : { base, sweep });
    await refreshList();
    await select(b.id);
    emit(RUN_STARTED);
  } catch (e) {
    const loose = [];
    for (const item of e instanceof ApiError && e.items.length ? e.items : [{ msg: e.message }]) {
      const loc = item.loc || [];
      const row = loc[1] === "sweep" ? rows.get(String(loc[2])) : null;
      if (row) row.querySelector(".field-error").textContent = item.msg;
      else loose.push(`${loc[1] === "base" ? "base " : ""}${item.field || loc.slice(1).join(".")}: ${item.msg}`);
    }
    if (loose.length) {
      err.hidden = false;
      err.textContent = loose.join("\n");
    }
  }
}

export async function refreshList() {
  const list = await api.batches();
  const tbody = $("#bt-list tbody", root);
  tbody.replaceChildren();
  for (const b of list) {
    const tr = document.createElement("tr");
    if (batch?.id === b.id) tr.classList.add("selected");
    const c = b.counts;
    tr.innerHTML = `<td><a href="#">${escapeHtml(batchLabel(b))}</a><div class="muted small">${escapeHtml(b.id)}</div></td><td>${b.n_runs}</td>
      <td><span class="badge st-${b.status}">${b.status}</span></td>
      <td class="small">${c.done || 0} done · ${c.running || 0} running · ${c.queued || 0} queued${c.failed ? ` · ${c.failed} failed` : ""}</td>`;
    tr.querySelector("a").addEventListener("click", (e) => {
      e.preventDefault();
      select(b.id);
    });
    tbody.append(tr);
  }
}

export async function select(id) {
  clearTimeout(timer);
  batch = await api.batch(id);
  $("#bt-none", root).hidden = true;
  $("#bt-detail", root).hidden = false;
  $("#bt-title", root).textContent = `${batchLabel(batch)}: ${batch.n_runs} runs, ${batch.status}`;
  const done = (batch.counts.done || 0) + (batch.counts.failed || 0) + (batch.counts.cancelled || 0);
  $("#bt-progress", root).value = batch.n_runs ? done / batch.n_runs : 0;
  const xSel = $("#bt-x", root);
  const keepX = xSel.value;
  xSel.replaceChildren(...Object.keys(batch.sweep).map((p) => new Option(p, p)));
  if (Object.keys(batch.sweep).includes(keepX)) xSel.value = keepX;
  drawTable();
  drawPlot();
  if (batch.status !== "done") timer = setTimeout(() => select(id).then(refreshList), 1000);
}

function columns() {
  return ["status", ...Object.keys(batch.sweep), ...metricDefs().map((m) => m.key), "error", "run_id"];
}

function cell(row, key) {
  const m = metricDefs().find((x) => x.key === key);
  if (m) return m.conv(row[key]);
  if (key in (batch?.sweep || {}) && typeof row[key] === "number") return fieldUnit(key).show(row[key]);
  return row[key];
}

function label(k) {
  const m = metricDefs().find((x) => x.key === k);
  if (m) return `${m.label} (${m.unit})`;
  const u = k in (batch?.sweep || {}) ? fieldUnit(k).unit : "";
  return u ? `${k} (${u})` : k;
}

function sortedRows() {
  const rows = [...batch.table];
  if (sortKey) {
    rows.sort((a, b) => {
      const va = cell(a, sortKey);
      const vb = cell(b, sortKey);
      if (va == null) return 1;
      if (vb == null) return -1;
      return (va > vb ? 1 : va < vb ? -1 : 0) * sortDir;
    });
  }
  return rows;
}

function drawTable() {
  const cols = columns();
  const rows = sortedRows();
  const arrow = (k) => (k === sortKey ? (sortDir > 0 ? " ▲" : " ▼") : "");
  const td = (r, k) => {
    if (k === "status") return `<span class="badge st-${r.status}">${r.status}</span>`;
    if (k === "run_id") return `<a href="#" class="bt-run" data-run="${escapeHtml(r.run_id)}">${escapeHtml(r.run_id)}</a>`;
    return escapeHtml(fmt(cell(r, k), 4));
  };
  const table = $("#bt-table", root);
  table.innerHTML = `<thead><tr>${cols.map((k) => `<th data-key="${escapeHtml(k)}" class="sortable">${escapeHtml(label(k))}${arrow(k)}</th>`).join("")}</tr></thead>
    <tbody>${rows.map((r) => `<tr>${cols.map((k) => `<td class="${typeof cell(r, k) === "number" ? "num" : ""}">${td(r, k)}</td>`).join("")}</tr>`).join("")}</tbody>`;
  table.querySelectorAll("th.sortable").forEach((th) => {
    th.addEventListener("click", () => {
      const k = th.dataset.key;
      sortDir = sortKey === k ? -sortDir : 1;
      sortKey = k;
      drawTable();
    });
  });
  table.querySelectorAll("a.bt-run").forEach((a) => {
    a.addEventListener("click", (e) => {
      e.preventDefault();
      hooks.onView?.(a.dataset.run);
    });
  });
}

function saveTable() {
  const cols = columns();
  saveCsv(cols.map(label), sortedRows().map((r) => cols.map((k) => cell(r, k))), `${batch.id}-table.csv`);
}

function drawPlot() {
  if (!batch) return;
  const x = $("#bt-x", root).value;
  const y = $("#bt-y", root).value || metricDefs()[0].key;
  if (!x) return;
  const metric = metricDefs().find((m) => m.key === y);
  const others = Object.keys(batch.sweep).filter((p) => p !== x);
  const xu = fieldUnit(x);
  const xValues = batch.sweep[x];
  const categorical = xValues.some((v) => typeof v !== "number");
  const xs = categorical ? xValues.map((_, i) => i) : [...xValues].sort((a, b) => a - b).map(xu.show);
  const groups = new Map();
  for (const r of batch.table) {
    const key = others.map((p) => `${p} = ${fmt(cell(r, p), 4)}${fieldUnit(p).unit ? ` ${fieldUnit(p).unit}` : ""}`).join(", ") || metric.label;
    if (!groups.has(key)) groups.set(key, new Array(xs.length).fill(null));
    const xi = categorical ? xValues.indexOf(r[x]) : xs.indexOf(xu.show(r[x]));
    if (xi >= 0) groups.get(key)[xi] = metric.conv(r[y]);
  }
  const series = [...groups.keys()].map((k, i) => ({
    label: k, stroke: PALETTE[i % PALETTE.length], width: 2, spanGaps: true,
    points: { show: true, size: 8 },
  }));
  plot?.destroy();
  const categoryAxis = {
    values: (u, splits) => splits.map((v) => String(xValues[v] ?? "")),
    splits: () => xs,
  };
  plot = makePlot($("#bt-plot", root), {
    key: "batch.plot", fileName: `${batch.id}-${y}-vs-${x}`, title: `${metric.label} vs ${x}`, xLabel: xu.unit ? `${x} (${xu.unit})` : x, yLabel: `${metric.label} (${metric.unit})`,
    series, data: [xs, ...groups.values()], height: 300,
    ...(categorical ? { xAxis: categoryAxis, xRange: [-0.5, xs.length - 0.5] } : {}),
  });
}
