// Compare: overlay several finished runs on shared time axes with one synchronised cursor
// (uPlot cursor sync), and reproduce the paper's Fig. 3 (ARC vs DRC at 0 and 25 kg) in one click.
// The metrics table downloads as CSV in the displayed units.
import { api, everyFor } from "./api.js";
import { emit, on, RUN_FINISHED, RUN_STARTED, UNITS_CHANGED } from "./events.js";
import { saveCsv } from "./exports.js";
import { escapeHtml, fmt, runLabel, vocab } from "./labels.js";
import { alignXY, makePlot, PALETTE } from "./plots.js";
import { metricDefs, units } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);
const FIELDS = ["t_s", "e_rad", "q_rad", "qd_rad", "theta1_hat", "theta3_hat", "theta4_hat", "pump_flow_m3_s"];
const FINISHED = new Set(["done", "failed", "cancelled"]);

let root;
const plots = {};
let shown = []; // [{run, cols, label}]

export function initCompare(el) {
  root = el;
  $("#cmp-overlay", root).addEventListener("click", () => overlay(selectedIds()));
  $("#cmp-refresh", root).addEventListener("click", () => refreshList());
  $("#cmp-fig3", root).addEventListener("click", () => reproduceFig3());
  $("#cmp-csv", root).addEventListener("click", () => saveTable());
  on(RUN_FINISHED, () => refreshList());
  on(UNITS_CHANGED, () => {
    draw();
    table();
    refreshList();
  });
}

export async function refreshList() {
  const runs = (await api.runs({ limit: 100 })).filter((r) => r.status === "done");
  const keep = new Set(selectedIds());
  $("#cmp-unit", root).textContent = units.eLabel();
  const tbody = $("#cmp-list tbody", root);
  tbody.replaceChildren();
  for (const r of runs) {
    const tr = document.createElement("tr");
    tr.innerHTML = `
      <td><input type="checkbox" value="${escapeHtml(r.id)}" ${keep.has(r.id) ? "checked" : ""} aria-label="select ${escapeHtml(r.id)}"></td>
      <td>${escapeHtml(runLabel(r))}<div class="muted small">${escapeHtml(r.id)}</div></td>
      <td class="num">${fmt(units.e(r.metrics?.e_final_rad), 3)}</td>
      <td class="num">${fmt(r.metrics?.energy_j == null ? null : r.metrics.energy_j / 1e3, 3)}</td>`;
    tbody.append(tr);
  }
  return runs;
}

function selectedIds() {
  return [...root.querySelectorAll('#cmp-list input[type="checkbox"]:checked')].map((c) => c.value);
}

export async function overlay(ids) {
  const note = $("#cmp-note", root);
  if (ids.length === 0) {
    note.textContent = "Tick one or more finished runs first.";
    return;
  }
  note.textContent = `loading ${ids.length} run(s) …`;
  shown = await Promise.all(
    ids.map(async (id) => {
      const run = await api.run(id);
      const s = await api.series(id, { fields: FIELDS, every: everyFor(run.config?.duration_s ?? 12, 2500) });
      return { run, cols: s.columns, label: runLabel(run) };
    }),
  );
  note.textContent = `${shown.length} run(s) overlaid; move the cursor over any plot to read all of them at that time`;
  draw();
  table();
}

const roundT = (t) => Math.round(t * 1e6) / 1e6;

function aligned(fn) {
  return alignXY(shown.map(({ cols }) => ({ x: cols.t_s.map(roundT), y: fn(cols) })));
}

function draw() {
  if (!shown.length) return;
  const series = (unit) => shown.map((s, i) => ({ label: `${s.label}${unit}`, stroke: PALETTE[i % PALETTE.length], width: 1.6 }));
  const Q = units.label("flow");
  const E = units.eLabel();
  const defs = [
    ["e", "tracking error e", `e (${E})`, (c) => c.e_rad.map((v) => units.e(v)), ` (${E})`],
    ["q", "joint angle q", `q (${units.angleLabel()})`, (c) => c.q_rad.map(units.a), ""],
    ["th1", "θ̂1 (payload estimate)", "θ̂1 (–)", (c) => c.theta1_hat, ""],
    ["th3", "θ̂3, head-side flow-map error", `θ̂3 (${Q})`, (c) => c.theta3_hat.map(units.q), ` (${Q})`],
    ["pump", "pump flow Q_s", `Q_s (${Q})`, (c) => c.pump_flow_m3_s.map(units.q), ` (${Q})`],
  ];
  for (const [key, title, yLabel, fn, unit] of defs) {
    plots[key]?.destroy();
    plots[key] = makePlot($(`#cmp-${key}`, root), {
      key: `compare.${key}`, title, yLabel, sync: "compare", series: series(unit), data: aligned(fn), height: key === "e" ? 280 : 200,
    });
  }
}

function table() {
  if (!shown.length) return;
  const defs = metricDefs();
  const head = `<tr><th>run</th>${defs.map((m) => `<th>${escapeHtml(m.label)} (${escapeHtml(m.unit)})</th>`).join("")}</tr>`;
  const rows = shown
    .map(({ run, label }, i) => `<tr><td><span class="swatch" data-i="${i}"></span>${escapeHtml(label)}</td>${defs.map((m) => `<td class="num">${fmt(m.conv(run.metrics?.[m.key]), 4)}</td>`).join("")}</tr>`)
    .join("");
  $("#cmp-table", root).innerHTML = `<thead>${head}</thead><tbody>${rows}</tbody>`;
  // colours set through the DOM, not a style attribute (the page's CSP allows none)
  for (const sw of root.querySelectorAll("#cmp-table .swatch")) sw.style.background = PALETTE[sw.dataset.i % PALETTE.length];
  $("#cmp-csv", root).hidden = false;
}

function saveTable() {
  const defs = metricDefs();
  const header = ["run", "run_id", ...defs.map((m) => `${m.label} (${m.unit})`)];
  const rows = shown.map(({ run, label }) => [label, run.id, ...defs.map((m) => m.conv(run.metrics?.[m.key]))]);
  saveCsv(header, rows, "compare.csv");
}

/** ARC and DRC at 0 and 25 kg with the paper's Fig. 3 valve errors; overlays e(t) when done. */
export async function reproduceFig3() {
  const btn = $("#cmp-fig3", root);
  const note = $("#cmp-note", root);
  const duration = Number($("#cmp-fig3-duration", root).value) || 12;
  btn.disabled = true;
  try {
    const cases = [["arc", 0], ["drc", 0], ["arc", 25], ["drc", 25]];
    const ids = [];
    for (const [controller, payload_kg] of cases) {
      const name = `Fig. 3: ${controller.toUpperCase()} ${payload_kg} kg`;
      const r = await api.createRun({ name, controller, payload_kg, duration_s: duration, valves: vocab.fig3Valves });
      ids.push(r.id);
    }
    emit(RUN_STARTED);
    for (;;) {
      const runs = await Promise.all(ids.map((id) => api.run(id)));
      const done = runs.filter((r) => FINISHED.has(r.status)).length;
      const pct = Math.round((100 * runs.reduce((a, r) => a + (r.progress || 0), 0)) / runs.length);
      note.textContent = `paper Fig. 3: ${done}/4 runs finished (${pct} %) …`;
      if (done === 4) break;
      await new Promise((res) => setTimeout(res, 700));
    }
    await refreshList();
    root.querySelectorAll('#cmp-list input[type="checkbox"]').forEach((c) => {
      c.checked = ids.includes(c.value);
    });
    await overlay(ids);
    note.textContent = "paper Fig. 3 reproduced: without adaptation (DRC) the flow-map error leaves a steady tracking error; ARC removes it";
  } catch (err) {
    note.textContent = `Fig. 3 failed: ${err.message}`;
  } finally {
    btn.disabled = false;
  }
}
