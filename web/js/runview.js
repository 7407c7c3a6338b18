// Run view: live progress and plots of one run.
// While the run runs, the page follows GET /api/runs/{id}/live (SSE): the events of
// /api/runs/{id}/events whose `progress` events also carry `row`, every logged series at that
// instant. Rows are appended to the plots (redrawn at most every 150 ms). At `end` the stored
// series replace them (GET /api/runs/{id}/series?every=…, about 3000 samples), together with
// the metric cards and θ̂'s bounds and true values (metrics.theta_bounds / theta_true).
import { api, everyFor } from "./api.js";
import { makePlot, redrawer, stepped } from "./plots.js";
import { angle, bar, escapeHtml, fmt, lpm, METRICS, MODE_NAMES, mrad, runLabel, VALVES } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);

export const SERIES_FIELDS = [
  "t_s", "q_rad", "qd_rad", "e_rad", "p1_pa", "p2_pa",
  "u1_pct", "u2_pct", "u3_pct", "u4_pct", "u5_pct", "mode",
  "theta1_hat", "theta2_hat", "theta3_hat", "theta4_hat", "thetaq_hat", "pump_flow_m3_s",
];

let root;
const plots = {};
let cols = null;
let current = null; // the run record shown
let source = null; // EventSource of the followed run
let sceneHook = null;
const schedule = redrawer(() => drawAll());

const BOUND = { stroke: "#9a9a9a", dash: [5, 4], width: 1 };
const TRUE = { stroke: "#2ca02c", dash: [2, 3], width: 2 };

export function initRunView(el, { onScene }) {
  root = el;
  sceneHook = onScene;
  buildPlots();
  document.addEventListener("pv:angle-unit", () => {
    buildPlots(); // the q axis is labelled in the new unit
    drawAll();
  });
  $("#rv-cancel", root).addEventListener("click", async () => {
    if (current) await api.cancelRun(current.id).catch((e) => setNote(e.message));
  });
  $("#rv-3d", root).addEventListener("click", () => current && sceneHook?.(current.id));
}

function buildPlots() {
  for (const p of Object.values(plots)) p.destroy();
  const sync = "run";
  plots.q = makePlot($("#pl-q", root), {
    key: "run.q", title: "joint angle q and reference q_d", yLabel: `q (${angle.label()})`, sync,
    series: [{ label: "q", width: 2 }, { label: "q_d", stroke: "#555", dash: [6, 4] }],
  });
  plots.e = makePlot($("#pl-e", root), {
    key: "run.e", title: "tracking error e = q − q_d", yLabel: "e (mrad)", sync,
    series: [{ label: "e (mrad)", stroke: "#d62728", width: 1.5 }],
  });
  plots.p = makePlot($("#pl-p", root), {
    key: "run.p", title: "chamber pressures", yLabel: "P (bar)", sync,
    series: [{ label: "P1 head (bar)", stroke: "#b2182b" }, { label: "P2 rod (bar)", stroke: "#2166ac" }],
  });
  plots.u = makePlot($("#pl-u", root), {
    key: "run.u", title: "valve commands u1–u5", yLabel: "u (%)", sync, yRange: [0, 100],
    series: VALVES.map((v) => ({ label: `u${v}`, width: 1.5 })),
  });
  plots.mode = makePlot($("#pl-mode", root), {
    key: "run.mode", title: "working mode", yLabel: "mode", sync, height: 170,
    yRange: [-0.4, 4.4], ySplits: () => [0, 1, 2, 3, 4],
    yValues: (u, splits) => splits.map((v) => MODE_NAMES[v] ?? ""),
    series: [{ label: "mode", width: 2, stroke: "#6a3d9a", paths: stepped(), value: (u, v) => (v == null ? "–" : MODE_NAMES[v]) }],
  });
  plots.th1 = makePlot($("#pl-th1", root), {
    key: "run.theta1", title: "θ̂1 = J_c / (J_c + m_L l_e²)  (payload)", yLabel: "θ̂1 (–)", sync,
    series: [{ label: "θ̂1", width: 2 }, { label: "θ1 min", ...BOUND }, { label: "θ1 max", ...BOUND }, { label: "θ1 true", ...TRUE }],
  });
  plots.th2 = makePlot($("#pl-th2", root), {
    key: "run.theta2", title: "θ̂2 = T_n / (J_c + m_L l_e²)  (slow disturbance)", yLabel: "θ̂2 (rad/s²)", sync,
    series: [{ label: "θ̂2", width: 2, stroke: "#ff7f0e" }, { label: "θ2 min", ...BOUND }, { label: "θ2 max", ...BOUND }, { label: "θ2 true", ...TRUE }],
  });
  plots.th3 = makePlot($("#pl-th3", root), {
    key: "run.theta3", title: "θ̂3 = Q̃1n  (head-side flow-map error)", yLabel: "θ̂3 (L/min)", sync,
    series: [{ label: "θ̂3 (L/min)", width: 2, stroke: "#2ca02c" }, { label: "θ3 min", ...BOUND }, { label: "θ3 max", ...BOUND }],
  });
  plots.th4 = makePlot($("#pl-th4", root), {
    key: "run.theta4", title: "θ̂4 = Q̃2n and θ̂_Q  (rod-side flow-map error)", yLabel: "(L/min)", sync,
    series: [
      { label: "θ̂4 (L/min)", width: 2, stroke: "#d62728" },
      { label: "θ̂_Q (L/min)", width: 1.5, stroke: "#9467bd" },
      { label: "θ4 min", ...BOUND }, { label: "θ4 max", ...BOUND },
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
  const m = current?.metrics || {};
  const b = m.theta_bounds || {};
  const tt = m.theta_true || {};
  const lo = b.lo || [];
  const hi = b.hi || [];
  plots.q.u.setData([t, map(cols.q_rad, (v) => angle.show(v)), map(cols.qd_rad, (v) => angle.show(v))]);
  plots.e.u.setData([t, map(cols.e_rad, mrad)]);
  plots.p.u.setData([t, map(cols.p1_pa, bar), map(cols.p2_pa, bar)]);
  plots.u.u.setData([t, cols.u1_pct, cols.u2_pct, cols.u3_pct, cols.u4_pct, cols.u5_pct]);
  plots.mode.u.setData([t, cols.mode]);
  plots.th1.u.setData([t, cols.theta1_hat, constant(t, lo[0]), constant(t, hi[0]), constant(t, tt.theta1)]);
  plots.th2.u.setData([t, cols.theta2_hat, constant(t, lo[1]), constant(t, hi[1]), constant(t, tt.theta2)]);
  plots.th3.u.setData([t, map(cols.theta3_hat, lpm), constant(t, lpm(lo[2])), constant(t, lpm(hi[2]))]);
  plots.th4.u.setData([
    t, map(cols.theta4_hat, lpm), map(cols.thetaq_hat, lpm), constant(t, lpm(lo[3])), constant(t, lpm(hi[3])),
  ]);
}

function setNote(text) {
  $("#rv-note", root).textContent = text || "";
}

function showHeader(run) {
  $("#rv-title", root).innerHTML = `${escapeHtml(runLabel(run))} <span class="muted">${run.id}</span>`;
  const st = $("#rv-status", root);
  st.textContent = run.status;
  st.className = `badge st-${run.status}`;
  $("#rv-progress", root).value = run.progress ?? 0;
  const active = run.status === "queued" || run.status === "running";
  $("#rv-cancel", root).hidden = !active;
  $("#rv-3d", root).disabled = false;
  const csv = $("#rv-csv", root);
  csv.hidden = active;
  csv.href = api.seriesCsvUrl(run.id);
  $("#rv-error", root).textContent = run.error || "";
  $("#rv-error", root).hidden = !run.error;
}

function showCards(run) {
  const cards = $("#rv-cards", root);
  const m = run.metrics;
  if (!m) {
    cards.replaceChildren();
    return;
  }
  const items = METRICS.map((d) => ({ label: d.label, value: fmt(d.conv(m[d.key]), 4), unit: d.unit }));
  if (run.wall_s != null) items.push({ label: "wall time", value: fmt(run.wall_s, 3), unit: "s" });
  const th1 = cols?.theta1_hat?.at(-1);
  if (th1 != null && m.theta_true?.theta1 != null) {
    items.push({ label: "θ̂1 final / true", value: `${fmt(th1, 3)} / ${fmt(m.theta_true.theta1, 3)}`, unit: "" });
  }
  cards.innerHTML = items
    .map((c) => `<div class="card"><div class="card-label">${escapeHtml(c.label)}</div><div class="card-value">${c.value}<span class="unit"> ${c.unit}</span></div></div>`)
    .join("");
}

function showLive(ev) {
  const parts = [`t = ${fmt(ev.t_s, 3)} s`];
  if (ev.mode_name) parts.push(`mode ${ev.mode_name}`);
  if (ev.z1 != null) parts.push(`z1 = ${fmt(mrad(ev.z1), 3)} mrad`);
  if (ev.theta_hat?.[0] != null) parts.push(`θ̂1 = ${fmt(ev.theta_hat[0], 4)}`);
  setNote(parts.join(" · "));
}

/** Show a run: follow it live if it is queued or running, else load its stored series. */
export async function showRun(runId) {
  source?.close();
  source = null;
  const run = await api.run(runId);
  current = run;
  history.replaceState(null, "", `#run=${encodeURIComponent(runId)}`);
  showHeader(run);
  showCards(run);
  setNote("");
  if (run.status === "queued" || run.status === "running") {
    cols = emptyCols();
    drawAll();
    follow(runId);
  } else {
    await loadStored(run);
  }
}

function follow(runId) {
  const es = new EventSource(api.liveUrl(runId));
  source = es;
  es.addEventListener("status", (e) => {
    const d = JSON.parse(e.data);
    current = { ...current, status: d.status, progress: d.progress };
    showHeader(current);
  });
  es.addEventListener("progress", (e) => {
    const d = JSON.parse(e.data);
    $("#rv-progress", root).value = d.progress;
    showLive(d);
    const row = d.row;
    if (row && cols && (cols.t_s.length === 0 || row.t_s > cols.t_s.at(-1))) {
      for (const f of SERIES_FIELDS) cols[f].push(row[f] ?? null);
      window.pv.liveRows = (window.pv.liveRows || 0) + 1; // read by the browser tests
      schedule();
    }
  });
  es.addEventListener("end", async () => {
    es.close();
    if (source !== es) return;
    source = null;
    const run = await api.run(runId);
    if (current?.id !== runId) return;
    current = run;
    showHeader(run);
    await loadStored(run);
    document.dispatchEvent(new CustomEvent("pv:run-finished", { detail: run }));
  });
  es.onerror = () => {
    if (es.readyState === EventSource.CLOSED) setNote("live stream closed; reload to reconnect");
  };
}

async function loadStored(run) {
  current = run;
  if (!run.metrics && run.status !== "done") {
    cols = emptyCols();
  }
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
  setNote(run.status === "done" ? `${cols.t_s.length} samples shown` : `run ${run.status}`);
}

export function currentRun() {
  return current;
}
