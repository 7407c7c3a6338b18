// Compare: overlay several finished runs on shared time axes with one synchronised cursor
// (uPlot cursor sync), and reproduce the paper's Fig. 3 (ARC vs DRC at 0 and 25 kg) in one click.
// The metrics table marks the better value of each column and downloads as CSV in the displayed
// units. The pump flow is drawn as its 0.1 s running mean (the valves switch it within
// milliseconds, and four raw traces on one plot are a blur). Fig. 3 refuses a duration that is
// not a number, and a second click shows the four stored runs of the same experiment again
// instead of adding four more.
import { api, ApiError, everyFor } from "./api.js";
import { emit, on, RUN_FINISHED, RUN_STARTED, UNITS_CHANGED } from "./events.js";
import { saveCsv } from "./exports.js";
import { escapeHtml, fmt, runLabel, vocab } from "./labels.js";
import { alignXY, makePlot, PALETTE } from "./plots.js";
import { metricDefs, units } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);
const FIELDS = ["t_s", "e_rad", "q_rad", "qd_rad", "theta1_hat", "theta3_hat", "theta4_hat", "pump_flow_m3_s"];
const FINISHED = new Set(["done", "failed", "cancelled"]);
const PUMP_MEAN_S = 0.1;
/** The paper's Fig. 3: controller and payload of its four runs (docs/model/simulation.md). */
const FIG3_CASES = [["arc", 0], ["drc", 0], ["arc", 25], ["drc", 25]];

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
  $("#cmp-none", root).hidden = true;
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
    ["pump", `pump flow Q_s, ${PUMP_MEAN_S} s running mean`, `Q_s (${Q})`, (c) => runningMean(c.t_s, c.pump_flow_m3_s, PUMP_MEAN_S).map(units.q), ` (${Q})`],
  ];
  for (const [key, title, yLabel, fn, unit] of defs) {
    plots[key]?.destroy();
    plots[key] = makePlot($(`#cmp-${key}`, root), {
      key: `compare.${key}`, title, yLabel, sync: "compare", series: series(unit), data: aligned(fn),
      height: key === "e" || key === "pump" ? 280 : 200, fileName: `compare-${key}`,
    });
  }
}

/** The running mean of y over the last `windowS` seconds at each sample (null kept out). */
export function runningMean(t, y, windowS) {
  const out = new Array(y.length).fill(null);
  let sum = 0;
  let n = 0;
  let j = 0;
  for (let i = 0; i < y.length; i++) {
    if (y[i] != null) {
      sum += y[i];
      n++;
    }
    while (t[i] - t[j] > windowS) {
      if (y[j] != null) {
        sum -= y[j];
        n--;
      }
      j++;
    }
    out[i] = n ? sum / n : null;
  }
  return out;
}

/** Per metric with a better direction, the index of the run with the better (lowest) value
 * (null when fewer than two runs have one, or when they tie). */
function bestRows(defs) {
  return defs.map((m) => {
    if (m.better !== "lower") return null;
    const values = shown.map(({ run }) => m.conv(run.metrics?.[m.key])).map((v) => (Number.isFinite(v) ? v : null));
    const known = values.filter((v) => v != null);
    if (known.length < 2) return null;
    const lo = Math.min(...known);
    return known.filter((v) => v === lo).length === 1 ? values.indexOf(lo) : null;
  });
}

function table() {
  if (!shown.length) return;
  const defs = metricDefs();
  const best = bestRows(defs);
  const head = `<tr><th>run</th>${defs.map((m) => `<th>${escapeHtml(m.label)} (${escapeHtml(m.unit)})</th>`).join("")}</tr>`;
  const cellOf = (run, m, i, j) => {
    const isBest = best[j] === i;
    const cls = isBest ? "num best" : "num";
    const mark = isBest ? ' <span class="best-mark" title="the better value of this column">✓</span>' : "";
    return `<td class="${cls}">${fmt(m.conv(run.metrics?.[m.key]), 4)}${mark}</td>`;
  };
  const rows = shown
    .map(({ run, label }, i) => `<tr><td><span class="swatch" data-i="${i}"></span>${escapeHtml(label)}</td>${defs.map((m, j) => cellOf(run, m, i, j)).join("")}</tr>`)
    .join("");
  $("#cmp-table", root).innerHTML = `<thead>${head}</thead><tbody>${rows}</tbody>`;
  // colours set through the DOM, not a style attribute (the page's CSP allows none)
  for (const sw of root.querySelectorAll("#cmp-table .swatch")) sw.style.background = PALETTE[sw.dataset.i % PALETTE.length];
  $("#cmp-csv", root).hidden = false;
  $("#cmp-table-note", root).hidden = !best.some((b) => b != null);
}

function saveTable() {
  const defs = metricDefs();
  const header = ["run", "run_id", ...defs.map((m) => `${m.label} (${m.unit})`)];
  const rows = shown.map(({ run, label }) => [label, run.id, ...defs.map((m) => m.conv(run.metrics?.[m.key]))]);
  saveCsv(header, rows, "compare.csv");
}

/** The name of one Fig. 3 run (the duration in it, so each experiment has its own four). */
function fig3Name(controller, payloadKg, durationS) {
  return `Fig. 3: ${controller.toUpperCase()} ${payloadKg} kg, ${fmt(durationS, 6)} s`;
}

/** The duration typed for Fig. 3 (s), or null with the reason shown next to the field. */
function fig3Duration() {
  const input = $("#cmp-fig3-duration", root);
  const slot = $("#cmp-fig3-error", root);
  slot.textContent = "";
  input.classList.remove("invalid");
  const raw = input.value.trim();
  const d = raw === "" ? 12 : Number(raw.replace(",", "."));
  if (!Number.isFinite(d)) {
    slot.textContent = `must be a number of seconds, got ${JSON.stringify(raw)}`;
    input.classList.add("invalid");
    return null;
  }
  return d;
}

/** Stored runs of this Fig. 3 experiment (same name, not failed or cancelled), per name. */
async function storedFig3(durationS) {
  const wanted = new Set(FIG3_CASES.map(([c, kg]) => fig3Name(c, kg, durationS)));
  const found = new Map();
  for (const r of await api.runs({ limit: 1000 })) {
    if (wanted.has(r.name) && !found.has(r.name) && r.status !== "failed" && r.status !== "cancelled") {
      found.set(r.name, r.id); // newest first
    }
  }
  return found;
}

/** Wait for the runs to finish (progress in the note), then overlay them. */
export async function compareRuns(ids, what) {
  const note = $("#cmp-note", root);
  $("#cmp-none", root).hidden = true;
  for (;;) {
    const runs = await Promise.all(ids.map((id) => api.run(id)));
    const done = runs.filter((r) => FINISHED.has(r.status)).length;
    const pct = Math.round((100 * runs.reduce((a, r) => a + (r.progress || 0), 0)) / runs.length);
    note.textContent = `${what} ${done}/${ids.length} runs finished (${pct} %) …`;
    if (done === ids.length) break;
    await new Promise((res) => setTimeout(res, 700));
  }
  await refreshList();
  root.querySelectorAll('#cmp-list input[type="checkbox"]').forEach((c) => {
    c.checked = ids.includes(c.value);
  });
  await overlay(ids);
  note.textContent = what;
}

/** What the Fig. 3 table shows, run by run: final and rms error and supply energy, ARC
 * against DRC at each payload. */
function fig3Summary(ids) {
  const byId = new Map(shown.map((s) => [s.run.id, s.run]));
  const defs = Object.fromEntries(metricDefs().map((m) => [m.key, m]));
  const v = (run, key) => `${fmt(defs[key].conv(run?.metrics?.[key]), 3)} ${defs[key].unit}`;
  const parts = [0, 25].map((kg) => {
    const arc = byId.get(ids[FIG3_CASES.findIndex(([c, p]) => c === "arc" && p === kg)]);
    const drc = byId.get(ids[FIG3_CASES.findIndex(([c, p]) => c === "drc" && p === kg)]);
    const ea = arc?.metrics?.energy_j;
    const ed = drc?.metrics?.energy_j;
    const more = ea != null && ed ? ` (ARC ${ea >= ed ? "+" : "−"}${fmt(Math.abs(100 * (ea / ed - 1)), 2)} %)` : "";
    return `at ${kg} kg, final |e| ARC ${v(arc, "e_final_rad")}, DRC ${v(drc, "e_final_rad")}; ` +
      `rms e ARC ${v(arc, "e_rms_rad")}, DRC ${v(drc, "e_rms_rad")}; ` +
      `supply energy ARC ${v(arc, "energy_j")}, DRC ${v(drc, "energy_j")}${more}`;
  });
  return `Paper Fig. 3, ARC (adaptive) against DRC (adaptation off) with the paper's valve errors: ${parts.join("; ")}. ` +
    "The table marks the better value of each column.";
}

/** ARC and DRC at 0 and 25 kg with the paper's Fig. 3 valve errors; overlays e(t) when done.
 * The four runs of a duration are started once: a later click shows them again. */
export async function reproduceFig3() {
  const btn = $("#cmp-fig3", root);
  const note = $("#cmp-note", root);
  const duration = fig3Duration();
  if (duration == null) return;
  btn.disabled = true;
  try {
    const stored = await storedFig3(duration);
    const ids = [];
    let started = 0;
    for (const [controller, payload_kg] of FIG3_CASES) {
      const name = fig3Name(controller, payload_kg, duration);
      if (stored.has(name)) {
        ids.push(stored.get(name));
        continue;
      }
      const r = await api.createRun({ name, controller, payload_kg, duration_s: duration, valves: vocab.fig3Valves });
      ids.push(r.id);
      started++;
    }
    if (started) emit(RUN_STARTED);
    const what = started ? "Paper Fig. 3:" : "Paper Fig. 3, its stored runs (nothing new started):";
    await compareRuns(ids, what);
    note.textContent = `${fig3Summary(ids)}${started ? "" : " These are the runs stored for this duration; nothing new was started."}`;
  } catch (err) {
    const item = err instanceof ApiError ? err.items.find((i) => i.field === "duration_s" || (i.loc || []).includes("duration_s")) : null;
    if (item) {
      $("#cmp-fig3-error", root).textContent = item.msg;
      $("#cmp-fig3-duration", root).classList.add("invalid");
      note.textContent = "";
    } else {
      note.textContent = `Fig. 3 failed: ${err.message}`;
    }
  } finally {
    btn.disabled = false;
  }
}
