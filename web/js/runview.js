// Run view: live progress and plots of one run, in the page's display units.
//
// A queued or running run is followed through GET /api/runs/{id}/live (SSE): the events of
// /events whose `progress` events also carry `row`, every logged series at that instant. The
// stream is opened first; once its first event has come (the server has subscribed it, so no
// later row can be missed) the rows it has carried so far are read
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
/** ... and, for a run that estimated each valve, its per-valve estimates. */
const VALVE_FIELDS = [1, 2, 3, 4, 5].flatMap((i) => [`v${i}_gain_hat`, `v${i}_shift_hat_pct`]);
const VALVE_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd"];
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
  // per-valve estimates (flow_errors "per_valve"): each valve's own constants, drawn with them
  const perValve = (key, fileName, title, yLabel, unit) => makePlot($(`#pl-${key}`, root), {
    ...common, key: `run.${key}`, fileName: pngName(fileName), title, yLabel,
    series: [
      ...VALVE_COLOURS.map((c, i) => ({ label: `valve ${i + 1}${unit}`, width: 1.5, stroke: c })),
      ...VALVE_COLOURS.map((c, i) => ({ label: `valve ${i + 1} true`, stroke: c, dash: [2, 3], width: 1 })),
    ],
  });
  plots.vgain = perValve("vgain", "valve-gains", "each valve's gain error ĝ_i (dashed: the valve's own)", "ĝ (–)", "");
  plots.vshift = perValve("vshift", "valve-shifts", "each valve's dead-band shift ŝ_i (dashed: the valve's own)", "ŝ (%)", " (%)");
}

/** True when the shown run estimated each valve (its per-valve series are not all 0). */
function hasValveEstimates() {
  return !!current?.metrics?.valve_learnt_s || current?.config?.adaptation?.flow_errors === "per_valve";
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
  const valves = current?.config?.valves || [];
  const truthOf = (k) => [0, 1, 2, 3, 4].map((i) => constant(t, valves[i]?.[k] ?? 0));
  const est = (suffix) => [1, 2, 3, 4, 5].map((i) => cols[`v${i}_${suffix}`] || constant(t, null));
  plots.vgain.u.setData([t, ...est("gain_hat"), ...truthOf("gain_error")]);
  plots.vshift.u.setData([t, ...est("shift_hat_pct"), ...truthOf("deadband_shift_pct")]);
}

function setNote(text) {
  $("#rv-note", root).textContent = text || "";
}

/** Show only the plots whose data the shown run or log has (rebuilt when that changes). */
function showPlotsFor(shown) {
  const log = isLog(shown);
  if (log !== plotsForLog) buildPlots();
  for (const id of ["#pl-e", "#pl-th1", "#pl-th2", "#pl-th3", "#pl-th4"]) $(id, root).hidden = log;
  for (const id of ["#pl-vgain", "#pl-vshift"]) $(id, root).hidden = log || !hasValveEstimates();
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

/** Estimates whose truth is a plant constant, judged against it: θ̂1 (the payload) and, with
 * per-valve estimates, each valve's gain error and dead-band shift. */
const JUDGED_BANDS = { gain: 0.05, shift: 1.5 };

/** What each estimate needs to converge (shown under the summary). */
const EXCITATION = {
  theta1_hat: "needs accelerations: moves at several speeds",
  run: "θ̂2, θ̂3, θ̂4, θ̂_Q learn only while the boom moves, and what they settle at depends on the run (the valves' operating points, the friction met), not on the machine alone",
  valve: "a valve's gain and shift are learnt once it has opened over 10 % of its linear range; one the run never opens that far keeps the catalogue's",
};

/** The convergence summary: θ̂1 and the per-valve estimates judged against their plant
 * constants (settled within a band, and when); the lumped θ̂2 … θ̂_Q shown beside their
 * run-dependent references, never as a percentage; θ̂2 drift warning. */
function showConvergence() {
  const box = $("#rv-conv", root);
  if (!cols || !reference || !cols.t_s.length) {
    box.replaceChildren();
    window.pv.convergence = null;
    return;
  }
  const t = cols.t_s;
  const out = {};
  const html = [];
  const row = (key, cls, label, text) =>
    `<div class="conv-row ${cls}" data-estimate="${key}"><b>${escapeHtml(label)}</b> ${escapeHtml(text)}</div>`;
  const ended = !ACTIVE.has(current?.status);
  // θ̂1: the payload, a plant constant
  {
    const truth = reference.true?.theta1;
    const tol = band(truth, reference.lo[0], reference.hi[0]);
    const s = settling(t, cols.theta1_hat, truth, tol);
    out.theta1_hat = { ...s, truth, judged: true };
    if (truth == null) {
      html.push(row("theta1_hat", "muted", "θ̂1", ended ? "no true value for this run" : "true value known when the run ends"));
    } else if (s.settledAt != null) {
      html.push(row("theta1_hat", "ok", "θ̂1", `within ±5 % of the true ${fmt(truth, 4)} from t = ${fmt(s.settledAt, 3)} s`));
    } else {
      html.push(row("theta1_hat", "warn", "θ̂1", `not within ±5 % of the true ${fmt(truth, 4)} yet (${fmt((100 * s.error) / Math.abs(truth), 3)} % off)`));
    }
  }
  // per-valve estimates against each valve's own gain error and shift
  const valves = current?.config?.valves;
  const learnt = current?.metrics?.valve_learnt_s;
  if (hasValveEstimates()) {
    for (let i = 0; i < 5; i++) {
      const v = valves?.[i] || {};
      const key = `v${i + 1}`;
      const g = settling(t, cols[`${key}_gain_hat`] || [], v.gain_error ?? 0, JUDGED_BANDS.gain);
      const sh = settling(t, cols[`${key}_shift_hat_pct`] || [], v.deadband_shift_pct ?? 0, JUDGED_BANDS.shift);
      out[key] = { gain: g, shift: sh, truth: { gain_error: v.gain_error ?? 0, deadband_shift_pct: v.deadband_shift_pct ?? 0 }, judged: true };
      const label = `valve ${i + 1}`;
      if (learnt && learnt[i] === 0) {
        html.push(row(key, "muted", label, "not excited: never open over 10 % of its linear range, so it kept the catalogue's gain and shift"));
      } else if (g.settledAt != null && sh.settledAt != null) {
        html.push(row(key, "ok", label, `gain within ±${JUDGED_BANDS.gain} and shift within ±${JUDGED_BANDS.shift} % of the true valve from t = ${fmt(Math.max(g.settledAt, sh.settledAt), 3)} s`));
      } else {
        html.push(row(key, "warn", label, `not yet within ±${JUDGED_BANDS.gain} in gain (${fmt(g.error, 3)} off) and ±${JUDGED_BANDS.shift} % in shift (${fmt(sh.error, 3)} % off)`));
      }
    }
  }
  // the lumped estimates: their references depend on the run
  const lumped = [
    ["θ̂2", "theta2_hat", "theta2", (v) => `${fmt(units.a(v), 3)} ${units.angleLabel(2)}`],
    ["θ̂3", "theta3_hat", "theta3", (v) => `${fmt(units.q(v), 3)} ${units.label("flow")}`],
    ["θ̂4", "theta4_hat", "theta4", (v) => `${fmt(units.q(v), 3)} ${units.label("flow")}`],
    ["θ̂_Q", "thetaq_hat", "thetaq", (v) => `${fmt(units.q(v), 3)} ${units.label("flow")}`],
  ];
  for (const [label, key, tkey, show] of lumped) {
    const x = cols[key];
    let last = x.length - 1;
    while (last >= 0 && x[last] == null) last--;
    const truth = reference.true?.[tkey];
    out[key] = { truth, final: last >= 0 ? x[last] : null, judged: false };
    const end = last >= 0 ? `ends at ${show(x[last])}` : "no samples";
    const ref = truth == null
      ? (ended ? "no reference for this run" : "its reference is known when the run ends")
      : `run-dependent reference ${show(truth)}: the value that closes the model over this run's last 0.5 s, not a constant of the machine`;
    html.push(row(key, "muted", label, `${end}; ${ref}`));
  }
  const d = drift(t, cols.theta2_hat, reference.lo[1], reference.hi[1]);
  out.theta2_drift = d;
  if (d.drifting) {
    html.push(`<div class="conv-row warn drift" data-estimate="theta2_drift"><b>⚠ θ̂2 drifting</b> moved ${escapeHtml(fmt(units.a(d.change), 3))} ${escapeHtml(units.angleLabel(2))} in one direction over the last ${escapeHtml(fmt(d.seconds, 3))} s</div>`);
  }
  html.push(`<div class="conv-row muted small" data-estimate="excitation">θ̂1 ${escapeHtml(EXCITATION.theta1_hat)}; ${escapeHtml(EXCITATION.run)}; ${escapeHtml(EXCITATION.valve)}.</div>`);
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
  let subscribed;
  const opened = new Promise((resolve) => { subscribed = resolve; });
  es.addEventListener("status", (e) => {
    subscribed(); // the stream's first event: the server has subscribed it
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
    if (es.readyState === EventSource.CLOSED) {
      setNote("live stream closed; reload to reconnect");
      subscribed();
    }
  };
  await opened;
  if (source !== es) return; // another run is shown now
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
    const every = everyFor(duration);
    let s;
    try {
      const fields = hasValveEstimates() ? [...SERIES_FIELDS, ...VALVE_FIELDS] : SERIES_FIELDS;
      s = await api.series(run.id, { fields, every });
    } catch (err) {
      if (err.status !== 422 || !hasValveEstimates()) throw err;
      s = await api.series(run.id, { fields: SERIES_FIELDS, every }); // stored before them
    }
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
