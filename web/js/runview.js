// Run view: live progress and plots of one run, in the page's display units.
//
// A queued or running run is followed through GET /api/runs/{id}/live (SSE): the events of
// /events whose `progress` events also carry `row`, every logged series at that instant. The
// stream is opened first, then the rows it has carried so far are read
// (GET /api/runs/{id}/live/series) and the buffered events appended after them, so a page opened
// or reloaded mid-run draws the whole run. At `end` the stored series replace the live rows.
// Bounds and true values of θ̂ come from GET /api/runs/{id}/reference before the first sample
// (what the config fixes) and again at `end` (the values that close the model for this run).
//
// A measured log (GET /api/measurements/{id}/series) is shown by the same plots: what a log has
// (q, P1, P2, P_s, u1…u5, the mode when logged) is drawn, the plots of what only a run has
// (q_d, e, θ̂) are hidden.
//
// Events for the 3D scene: `progvalve:run` {runId} (or {measurementId}) when a run (a log) is
// shown, `progvalve:cursor` {runId, tS} (or {measurementId, tS}) when the plot cursor moves.
import { api, everyFor } from "./api.js";
import { band, drift, settling } from "./convergence.js";
import { emit, MEASUREMENTS_CHANGED, on, RUN_FINISHED, UNITS_CHANGED } from "./events.js";
import { saveConfigJson, saveSeriesCsv } from "./exports.js";
import { engineText, escapeHtml, fmt, modeName, modeTitle, runLabel, vocab } from "./labels.js";
import { makePlot, redrawer, stepped } from "./plots.js";
import { metricDefs, units } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);

export const SERIES_FIELDS = [
  "t_s", "q_rad", "qd_rad", "e_rad", "p1_pa", "p2_pa",
  "u1_pct", "u2_pct", "u3_pct", "u4_pct", "u5_pct", "mode",
  "theta1_hat", "theta2_hat", "theta3_hat", "theta4_hat", "thetaq_hat", "pump_flow_m3_s",
];
const ACTIVE = new Set(["queued", "running"]);

let root;
const plots = {};
let cols = null;
let current = null; // the run record shown, or a log's metadata (with kind "measurement")
let reference = null; // bounds and true θ of the run shown
let source = null; // EventSource of the followed run
let engineTimer = null; // polls the run while its engine compiles
const ENGINE_POLL_MS = 1000;
let sceneHook = null;
let plotsForLog = false; // the plots are built for a log (no q_d, no P0)
const schedule = redrawer(() => {
  drawAll();
  showConvergence();
});

const BOUND = { stroke: "#9a9a9a", dash: [5, 4], width: 1 };
const TRUE = { stroke: "#2ca02c", dash: [2, 3], width: 2 };
const TRUE_Q = { stroke: "#9467bd", dash: [2, 3], width: 1.5 };

export function initRunView(el, { onScene }) {
  root = el;
  sceneHook = onScene;
  buildPlots();
  buildModeKey();
  on(UNITS_CHANGED, () => {
    buildPlots();
    drawAll();
    showCards(current);
    showConvergence();
  });
  on(MEASUREMENTS_CHANGED, (detail) => {
    if (isLog(current) && detail?.deleted === current.id) setNote("this log has been deleted");
  });
  $("#rv-cancel", root).addEventListener("click", async () => {
    if (current) await api.cancelRun(current.id).catch((e) => setNote(e.message));
  });
  $("#rv-3d", root).addEventListener("click", () => current && sceneHook?.(current.id, kindOf(current)));
  $("#rv-csv", root).addEventListener("click", () => current && saveSeriesCsv(current).catch((e) => setNote(e.message)));
  $("#rv-json", root).addEventListener("click", () => current && saveConfigJson(current));
}

let lastCursor = null;

const isLog = (shown) => shown?.kind === "measurement";
const kindOf = (shown) => (isLog(shown) ? "measurement" : "run");
/** What the 3D scene is told is shown: {runId} or {measurementId}. */
const sceneDetail = (shown) => (isLog(shown) ? { measurementId: shown.id } : { runId: shown.id });

/** One event per cursor move (the synchronised plots all report the same instant). */
function onCursor(tS) {
  if (!current || tS == null || tS === lastCursor) return;
  lastCursor = tS;
  window.dispatchEvent(new CustomEvent("progvalve:cursor", { detail: { ...sceneDetail(current), tS } }));
}

function buildModeKey() {
  $("#rv-mode-key", root).innerHTML = vocab.modes
    .map((m) => `<span><b>${escapeHtml(m.name)}</b> ${escapeHtml(m.title)}</span>`)
    .join("");
}

/** The file name of a plot's PNG: the run's (or log's) name or id, then the plot. */
function pngName(plot) {
  return () => `${current?.name || current?.id || "run"}-${plot}`;
}

function buildPlots() {
  for (const p of Object.values(plots)) p.destroy();
  const sync = "run";
  const P = units.label("pressure");
  const Q = units.label("flow");
  const log = isLog(current);
  plotsForLog = log;
  const common = { sync, onCursor };
  // a log has the angle and pressures it logged, but no reference q_d and no set-point P0
  plots.q = makePlot($("#pl-q", root), {
    ...common, key: "run.q", fileName: pngName("angle"), yLabel: `q (${units.angleLabel()})`,
    title: log ? "joint angle q (logged)" : "joint angle q and reference q_d",
    series: log ? [{ label: "q", width: 2 }] : [{ label: "q", width: 2 }, { label: "q_d", stroke: "#555", dash: [6, 4] }],
  });
  plots.e = makePlot($("#pl-e", root), {
    ...common, key: "run.e", fileName: pngName("tracking-error"), title: "tracking error e = q − q_d", yLabel: `e (${units.eLabel()})`,
    series: [{ label: `e (${units.eLabel()})`, stroke: "#d62728", width: 1.5 }],
  });
  const pressures = [
    { label: `P1 head (${P})`, stroke: "#b2182b" }, { label: `P2 rod (${P})`, stroke: "#2166ac" },
    { label: `P_s supply (${P})`, stroke: "#555", dash: [8, 4], width: 1 },
  ];
  if (!log) pressures.push({ label: `P0 off-side set-point (${P})`, stroke: "#2166ac", dash: [2, 4], width: 1 });
  plots.p = makePlot($("#pl-p", root), {
    ...common, key: "run.p", fileName: pngName("pressures"), title: log ? "chamber pressures (logged)" : "chamber pressures",
    yLabel: `P (${P})`, series: pressures,
  });
  plots.u = makePlot($("#pl-u", root), {
    ...common, key: "run.u", fileName: pngName("commands"), title: "valve commands u1–u5", yLabel: "u (%)", yRange: [0, 100],
    series: vocab.valves.map((v) => ({ label: `u${v} (%)`, width: 1.5 })),
  });
  plots.mode = makePlot($("#pl-mode", root), {
    ...common, key: "run.mode", fileName: pngName("mode"), title: "working mode", yLabel: "mode", height: 170,
    yRange: [-0.4, vocab.modes.length - 0.6], ySplits: () => vocab.modes.map((m) => m.value),
    yValues: (u, splits) => splits.map((v) => modeName(v)),
    series: [{
      label: "mode", width: 2, stroke: "#6a3d9a", paths: stepped(),
      value: (u, v) => (v == null ? "–" : `${modeName(v)} (${modeTitle(v)})`),
    }],
  });
  plots.th1 = makePlot($("#pl-th1", root), {
    ...common, key: "run.theta1", fileName: pngName("theta1"), title: "θ̂1 = J_c / (J_c + m_L l_e²)  (payload)", yLabel: "θ̂1 (–)",
    series: [{ label: "θ̂1", width: 2 }, { label: "θ1 min", ...BOUND }, { label: "θ1 max", ...BOUND }, { label: "θ1 true", ...TRUE }],
  });
  const a2 = units.angleLabel(2);
  plots.th2 = makePlot($("#pl-th2", root), {
    ...common, key: "run.theta2", fileName: pngName("theta2"), title: "θ̂2 = T_n / (J_c + m_L l_e²)  (slow disturbance)", yLabel: `θ̂2 (${a2})`,
    series: [{ label: `θ̂2 (${a2})`, width: 2, stroke: "#ff7f0e" }, { label: "θ2 min", ...BOUND }, { label: "θ2 max", ...BOUND }, { label: "θ2 true", ...TRUE }],
  });
  plots.th3 = makePlot($("#pl-th3", root), {
    ...common, key: "run.theta3", fileName: pngName("theta3"), title: "θ̂3 = Q̃1n  (head-side flow-map error)", yLabel: `θ̂3 (${Q})`,
    series: [{ label: `θ̂3 (${Q})`, width: 2, stroke: "#2ca02c" }, { label: "θ3 min", ...BOUND }, { label: "θ3 max", ...BOUND }, { label: "θ3 true", ...TRUE }],
  });
  plots.th4 = makePlot($("#pl-th4", root), {
    ...common, key: "run.theta4", fileName: pngName("theta4-thetaQ"), title: "θ̂4 = Q̃2n and θ̂_Q  (rod-side flow-map error)", yLabel: `(${Q})`,
    series: [
      { label: `θ̂4 (${Q})`, width: 2, stroke: "#d62728" },
      { label: `θ̂_Q (${Q})`, width: 1.5, stroke: "#9467bd" },
      { label: "θ4 min", ...BOUND }, { label: "θ4 max", ...BOUND }, { label: "θ4 true", ...TRUE },
      { label: "θ_Q true", ...TRUE_Q },
    ],
  });
}

function emptyCols() {
  return Object.fromEntries(SERIES_FIELDS.map((f) => [f, []]));
}

const map = (a, f) => (a ? a.map(f) : []);
const constant = (t, v) => t.map(() => (v == null ? null : v));

function drawAll() {
  if (!cols) return;
  const t = cols.t_s;
  const r = reference || { lo: [], hi: [], true: {} };
  const lo = r.lo;
  const hi = r.hi;
  const tt = r.true || {};
  const q = map(cols.q_rad, units.a);
  plots.q.u.setData(plotsForLog ? [t, q] : [t, q, map(cols.qd_rad, units.a)]);
  plots.e.u.setData([t, map(cols.e_rad, (v) => units.e(v))]);
  // a log gives its supply pressure as a series; a run's is the config's constant
  const ps = cols.ps_pa ? map(cols.ps_pa, units.p) : constant(t, units.p(r.p_supply_pa));
  const p12 = [map(cols.p1_pa, units.p), map(cols.p2_pa, units.p), ps];
  plots.p.u.setData(plotsForLog ? [t, ...p12] : [t, ...p12, constant(t, units.p(r.p0_pa))]);
  plots.u.u.setData([t, cols.u1_pct, cols.u2_pct, cols.u3_pct, cols.u4_pct, cols.u5_pct]);
  plots.mode.u.setData([t, cols.mode]);
  plots.th1.u.setData([t, cols.theta1_hat, constant(t, lo[0]), constant(t, hi[0]), constant(t, tt.theta1)]);
  plots.th2.u.setData([t, map(cols.theta2_hat, units.a), constant(t, units.a(lo[1])), constant(t, units.a(hi[1])), constant(t, units.a(tt.theta2))]);
  plots.th3.u.setData([t, map(cols.theta3_hat, units.q), constant(t, units.q(lo[2])), constant(t, units.q(hi[2])), constant(t, units.q(tt.theta3))]);
  plots.th4.u.setData([
    t, map(cols.theta4_hat, units.q), map(cols.thetaq_hat, units.q), constant(t, units.q(lo[3])), constant(t, units.q(hi[3])),
    constant(t, units.q(tt.theta4)), constant(t, units.q(tt.thetaq)),
  ]);
}

function setNote(text) {
  $("#rv-note", root).textContent = text || "";
}

/** Show only the plots whose data the shown run or log has (rebuilt when that changes). */
function showPlotsFor(shown) {
  const log = isLog(shown);
  if (log !== plotsForLog) buildPlots();
  for (const id of ["#pl-e", "#pl-th1", "#pl-th2", "#pl-th3", "#pl-th4"]) $(id, root).hidden = log;
  $("#pl-mode", root).closest(".plot-with-key").hidden = log && !shown.has_mode;
  $("#rv-conv", root).hidden = log;
}

function showHeader(run) {
  showPlotsFor(run);
  $("#rv-title", root).innerHTML = `${escapeHtml(runLabel(run))} <span class="muted small">${escapeHtml(run.id)}</span>`;
  $("#rv-csv", root).hidden = false;
  $("#rv-json", root).hidden = false;
  const st = $("#rv-status", root);
  st.textContent = run.status;
  st.className = `badge st-${run.status}`;
  $("#rv-progress", root).value = run.progress ?? 0;
  const active = ACTIVE.has(run.status);
  $("#rv-cancel", root).hidden = !active;
  $("#rv-3d", root).disabled = false;
  $("#rv-exports", root).hidden = active || run.status === "failed";
  $("#rv-mat", root).href = api.seriesMatUrl(run.id);
  showEngine(run);
  const failed = run.status === "failed";
  $("#rv-error", root).textContent = failed ? run.error || "failed" : "";
  $("#rv-error", root).hidden = !failed;
  $("#rv-cancelled", root).hidden = run.status !== "cancelled";
}

/** The compiled engine's build while the shown run waits for it or goes on uncompiled: a badge
 * beside the run's progress and a note with the kernels compiled so far; polled while it lasts. */
function showEngine(run) {
  const engine = ACTIVE.has(run?.status) ? run.engine : null;
  const text = engineText(engine, run?.status);
  const badge = $("#rv-engine", root);
  badge.textContent = text.short;
  badge.hidden = !engine;
  badge.title = text.long;
  $("#rv-engine-note", root).hidden = !engine;
  $("#rv-engine-text", root).textContent = text.long;
  const bar = $("#rv-engine-progress", root);
  bar.value = engine && engine.kernels_total ? engine.kernels_done / engine.kernels_total : 0;
  clearTimeout(engineTimer);
  engineTimer = null;
  if (engine) engineTimer = setTimeout(() => pollEngine(run.id), ENGINE_POLL_MS);
}

async function pollEngine(runId) {
  let run;
  try {
    run = await api.run(runId);
  } catch (err) {
    console.warn(err);
    return;
  }
  if (current?.id !== runId || !ACTIVE.has(current.status)) return;
  current = { ...current, engine: run.engine ?? null };
  showEngine(current);
}

function cardHtml(c) {
  return `<div class="card"><div class="card-label">${escapeHtml(c.label)}</div><div class="card-value">${escapeHtml(c.value)}<span class="unit"> ${escapeHtml(c.unit)}</span></div></div>`;
}

function showCards(run) {
  const cards = $("#rv-cards", root);
  if (isLog(run)) {
    const items = [
      { label: "duration", value: fmt(run.duration_s, 4), unit: "s" },
      { label: "sample rate", value: fmt(run.sample_rate_hz, 4), unit: "Hz" },
      { label: "samples", value: String(run.n_rows), unit: "" },
      { label: "mode", value: run.has_mode ? "logged" : "not logged", unit: "" },
    ];
    if (run.warnings.length) items.push({ label: "warnings", value: String(run.warnings.length), unit: "" });
    cards.innerHTML = items.map(cardHtml).join("");
    return;
  }
  const m = run?.metrics;
  if (!m) {
    cards.replaceChildren();
    return;
  }
  const items = metricDefs().map((d) => ({ label: d.label, value: fmt(d.conv(m[d.key]), 4), unit: d.unit }));
  if (run.waited_s != null) {
    items.push({ label: "waited (queue + compile + run)", value: fmt(run.waited_s, 3), unit: "s" });
  }
  if (run.wall_s != null) items.push({ label: "run in the worker", value: fmt(run.wall_s, 3), unit: "s" });
  if (reference?.p_supply_pa != null) {
    items.push({ label: "supply pressure P_s", value: fmt(units.p(reference.p_supply_pa), 4), unit: units.label("pressure") });
  }
  cards.innerHTML = items.map(cardHtml).join("");
}

/** Per estimate: settled within ±5 % (and when), or how far off; θ̂2 drift warning. */
function showConvergence() {
  const box = $("#rv-conv", root);
  if (!cols || !reference || !cols.t_s.length) {
    box.replaceChildren();
    window.pv.convergence = null;
    return;
  }
  const t = cols.t_s;
  const rows = [
    ["θ̂1", "theta1_hat", 0, "theta1"],
    ["θ̂2", "theta2_hat", 1, "theta2"],
    ["θ̂3", "theta3_hat", 2, "theta3"],
    ["θ̂4", "theta4_hat", 3, "theta4"],
    ["θ̂_Q", "thetaq_hat", "q", "thetaq"],
  ];
  const out = {};
  const html = rows.map(([label, key, i, tkey]) => {
    const truth = reference.true?.[tkey];
    const [lo, hi] = i === "q" ? [reference.q_lo, reference.q_hi] : [reference.lo[i], reference.hi[i]];
    const tol = band(truth, lo, hi);
    const s = settling(t, cols[key], truth, tol);
    out[key] = { ...s, truth };
    let text;
    let cls = "";
    if (truth == null) {
      text = ACTIVE.has(current?.status)
        ? "true value known when the run ends (it closes the model over its last 0.5 s)"
        : "no true value for this run (docs/model/rig.md, §True parameters)";
      cls = "muted";
    } else if (s.settledAt != null) {
      text = `within ±5 % from t = ${fmt(s.settledAt, 3)} s`;
      cls = "ok";
    } else {
      const rel = truth !== 0 ? `${fmt((100 * s.error) / Math.abs(truth), 3)} % off` : `${fmt(s.error, 3)} off`;
      text = `not within ±5 % yet (${rel})`;
      cls = "warn";
    }
    return `<div class="conv-row ${cls}" data-estimate="${key}"><b>${label}</b> ${escapeHtml(text)}</div>`;
  });
  const d = drift(t, cols.theta2_hat, reference.lo[1], reference.hi[1]);
  out.theta2_drift = d;
  if (d.drifting && out.theta2_hat.settledAt == null) {
    html.push(`<div class="conv-row warn drift" data-estimate="theta2_drift"><b>⚠ θ̂2 drifting</b> moved ${escapeHtml(fmt(units.a(d.change), 3))} ${escapeHtml(units.angleLabel(2))} in one direction over the last ${escapeHtml(fmt(d.seconds, 3))} s without settling</div>`);
  }
  window.pv.convergence = out;
  box.innerHTML = html.join("");
}

function showLive(ev) {
  const parts = [`t = ${fmt(ev.t_s, 3)} s`];
  if (ev.mode != null) parts.push(`mode ${modeName(ev.mode)}`);
  if (ev.z1 != null) parts.push(`z1 = ${fmt(units.e(ev.z1), 3)} ${units.eLabel()}`);
  if (ev.theta_hat?.[0] != null) parts.push(`θ̂1 = ${fmt(ev.theta_hat[0], 4)}`);
  setNote(parts.join(" · "));
}

/** Fields of a log's series that the run view draws (what a run has more stays empty). */
const LOG_FIELDS = ["t_s", "q_rad", "p1_pa", "p2_pa", "ps_pa", "u1_pct", "u2_pct", "u3_pct", "u4_pct", "u5_pct", "mode"];

/** Show a stored measured log with the run's plots (no live part, no reference, no θ̂). */
export async function showMeasurement(measurementId) {
  source?.close();
  source = null;
  const m = await api.measurement(measurementId);
  const shown = { ...m, kind: "measurement" };
  current = shown;
  reference = null;
  lastCursor = null;
  history.replaceState(null, "", `#log=${encodeURIComponent(m.id)}`);
  window.dispatchEvent(new CustomEvent("progvalve:run", { detail: sceneDetail(shown) }));
  showPlotsFor(shown);
  const title = $("#rv-title", root);
  title.replaceChildren(
    document.createTextNode(`${m.name} `),
    Object.assign(document.createElement("span"), { className: "muted small", textContent: `measured log ${m.id}` }),
  );
  const st = $("#rv-status", root);
  st.textContent = "measured log";
  st.className = "badge";
  $("#rv-progress", root).value = 1;
  $("#rv-cancel", root).hidden = true;
  $("#rv-3d", root).disabled = false;
  $("#rv-exports", root).hidden = false;
  $("#rv-csv", root).hidden = true;
  $("#rv-json", root).hidden = true;
  $("#rv-mat", root).href = api.measurementMatUrl(m.id);
  $("#rv-error", root).hidden = true;
  $("#rv-cancelled", root).hidden = true;
  showCards(shown);
  setNote("");
  const fields = LOG_FIELDS.filter((f) => m.fields.includes(f));
  try {
    const s = await api.measurementSeries(m.id, { fields, every: Math.max(1, Math.floor(m.n_rows / 3000)) });
    if (current !== shown) return;
    cols = { ...emptyCols(), ...s.columns };
    for (const f of SERIES_FIELDS) if (!(f in s.columns)) cols[f] = cols.t_s.map(() => null);
  } catch (err) {
    if (current !== shown) return;
    setNote(`no stored series: ${err.message}`);
    cols = emptyCols();
  }
  drawAll();
  showConvergence();
  setNote(`${cols.t_s.length} of ${m.n_rows} samples shown`);
}

/** Show a run: follow it live if it is queued or running, else load its stored series. */
export async function showRun(runId) {
  source?.close();
  source = null;
  const [run, ref] = await Promise.all([api.run(runId), api.reference(runId).catch(() => null)]);
  current = run;
  reference = ref;
  lastCursor = null;
  history.replaceState(null, "", `#run=${encodeURIComponent(runId)}`);
  window.dispatchEvent(new CustomEvent("progvalve:run", { detail: { runId } }));
  showHeader(run);
  showCards(run);
  setNote("");
  if (ACTIVE.has(run.status)) {
    cols = emptyCols();
    drawAll();
    await follow(runId);
  } else {
    await loadStored(run);
  }
}

function appendRow(row) {
  if (row && cols && row.t_s != null && (cols.t_s.length === 0 || row.t_s > cols.t_s.at(-1))) {
    for (const f of SERIES_FIELDS) cols[f].push(row[f] ?? null);
    return true;
  }
  return false;
}

async function follow(runId) {
  const es = new EventSource(api.liveUrl(runId));
  source = es;
  let buffered = []; // rows that arrive while the history is read
  es.addEventListener("status", (e) => {
    const d = JSON.parse(e.data);
    current = { ...current, status: d.status, progress: d.progress, engine: d.engine ?? current.engine ?? null };
    showHeader(current);
  });
  es.addEventListener("progress", (e) => {
    const d = JSON.parse(e.data);
    $("#rv-progress", root).value = d.progress;
    if ((d.engine ?? null) !== null || current?.engine) {
      current = { ...current, engine: d.engine ?? null };
      showEngine(current);
    }
    showLive(d);
    if (buffered) {
      buffered.push(d.row);
      return;
    }
    if (appendRow(d.row)) {
      window.pv.liveRows = (window.pv.liveRows || 0) + 1; // read by the browser tests
      schedule();
    }
  });
  es.addEventListener("end", async () => {
    es.close();
    if (source !== es) return;
    source = null;
    const [run, ref] = await Promise.all([api.run(runId), api.reference(runId).catch(() => null)]);
    if (current?.id !== runId) return;
    current = run;
    if (ref) reference = ref; // the run's own true θ, now that it has ended
    showHeader(run);
    await loadStored(run);
    emit(RUN_FINISHED, run);
  });
  es.onerror = () => {
    if (es.readyState === EventSource.CLOSED) setNote("live stream closed; reload to reconnect");
  };
  try {
    const past = await api.liveSeries(runId);
    if (current?.id !== runId || !cols) return;
    const names = past.fields;
    for (let i = 0; i < past.length; i++) {
      appendRow(Object.fromEntries(names.map((n) => [n, past.columns[n][i]])));
    }
    window.pv.historyRows = past.length; // read by the browser tests
  } catch (err) {
    if (err.status !== 409) console.warn(err); // 409: it has just finished
  }
  const rows = buffered;
  buffered = null;
  for (const row of rows) appendRow(row);
  schedule();
}

async function loadStored(run) {
  current = run;
  try {
    const duration = run.config?.duration_s ?? 12;
    const s = await api.series(run.id, { fields: SERIES_FIELDS, every: everyFor(duration) });
    if (current?.id !== run.id) return;
    cols = s.columns;
  } catch (err) {
    setNote(`no stored series: ${err.message}`);
    cols = emptyCols();
  }
  drawAll();
  showCards(run);
  showConvergence();
  setNote(run.status === "done" ? `${cols.t_s.length} samples shown` : `run ${run.status}`);
  if (run.status === "cancelled") {
    $("#rv-cancelled", root).textContent = cols.t_s.length
      ? `This run was cancelled at t = ${fmt(cols.t_s.at(-1), 3)} s; its series up to then are shown.`
      : "This run was cancelled before it logged anything.";
  }
}

export function currentRun() {
  return current;
}
