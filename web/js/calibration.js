// Calibration and Tuning panels.
// Calibration: pick stored runs (or create the excitation set), POST /api/calibrations, then
// show the per-valve estimates against the runs' true settings, estimated vs catalogue curves,
// the amplifier settings, and start a run whose controller uses the calibrated maps.
// Tuning: POST /api/tunings from the Run setup form, follow the cost history, apply the gains.
import { api, get, post } from "./api.js";
import { alignXY, fmtTick, makePlot, PALETTE, redrawer } from "./plots.js";
import { collect, fill } from "./runform.js";

const $ = (sel, root = document) => root.querySelector(sel);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const FINISHED = ["done", "failed", "cancelled"];

function cellRow(values) {
  const tr = document.createElement("tr");
  for (const v of values) {
    const td = document.createElement("td");
    td.textContent = v == null ? "–" : typeof v === "number" ? fmtTick(v) : String(v);
    tr.append(td);
  }
  return tr;
}

function showError(box, err) {
  box.hidden = !err;
  box.textContent = err ? err.message || String(err) : "";
}

async function waitFor(url, onUpdate, everyMs = 300) {
  for (;;) {
    const job = await get(url);
    onUpdate?.(job);
    if (FINISHED.includes(job.status)) return job;
    await sleep(everyMs);
  }
}

// --------------------------------------------------------------------------- calibration

let calRoot;
let calOpts;
let lastCal = null;
let curvePlot = null;
const mapCache = new Map();

export function initCalibration(el, opts = {}) {
  calRoot = el;
  calOpts = opts;
  $("#cal-refresh", el).addEventListener("click", refreshRunPicker);
  $("#cal-start", el).addEventListener("click", () => startCalibration(pickedRuns()));
  $("#cal-preset", el).addEventListener("click", presetRuns);
  $("#cal-valve", el).addEventListener("change", drawCurves);
  $("#cal-dp", el).addEventListener("change", drawCurves);
  $("#cal-use", el).addEventListener("click", useCalibratedMaps);
  document.addEventListener("pv:run-started", () => refreshRunPicker());
  refreshRunPicker();
  refreshCalList();
}

function pickedRuns() {
  return [...calRoot.querySelectorAll("#cal-runs input:checked")].map((c) => c.value);
}

async function refreshRunPicker() {
  const tbody = $("#cal-runs tbody", calRoot);
  const keep = new Set(pickedRuns());
  const runs = await api.runs({ status: "done", limit: 50 });
  tbody.replaceChildren();
  for (const r of runs) {
    const tr = cellRow(["", r.id, r.controller, r.payload_kg]);
    const box = document.createElement("input");
    box.type = "checkbox";
    box.value = r.id;
    box.checked = keep.has(r.id);
    tr.firstChild.replaceChildren(box);
    tbody.append(tr);
  }
}

async function refreshCalList() {
  const tbody = $("#cal-list tbody", calRoot);
  const cals = await get("/api/calibrations?limit=20");
  tbody.replaceChildren();
  for (const c of cals) {
    const tr = cellRow([c.id, c.run_ids.length, c.status, ""]);
    const btn = document.createElement("button");
    btn.className = "btn small";
    btn.textContent = "show";
    btn.addEventListener("click", () => showCalibration(c));
    tr.lastChild.replaceChildren(btn);
    tbody.append(tr);
  }
}

function status(text) {
  $("#cal-status", calRoot).textContent = text;
}

/** The excitation set: DRC at two speeds, auto and standard modes, over most of the stroke. */
async function presetRuns() {
  const box = $("#cal-error", calRoot);
  showError(box, null);
  const base = collect();
  try {
    const ids = [];
    for (const modes of ["auto", "standard"]) {
      for (const v of [0.4, 1.0]) {
        const cfg = {
          controller: "drc",
          payload_kg: base.payload_kg ?? 25,
          modes,
          valves: base.valves,
          log_every: 1,
          trajectory: { ...(base.trajectory || {}), v_max_rad_s: v, q_start_rad: -0.4, q_end_rad: 0.65 },
        };
        if (base.flowmap_id) cfg.flowmap_id = base.flowmap_id;
        ids.push((await api.createRun(cfg)).id);
      }
    }
    status(`calibration runs ${ids.join(", ")} started…`);
    for (const id of ids) {
      const run = await waitFor(`/api/runs/${encodeURIComponent(id)}`);
      if (run.status !== "done") throw new Error(`run ${id} ${run.status}: ${run.error || ""}`);
    }
    await refreshRunPicker();
    await startCalibration(ids);
  } catch (err) {
    showError(box, err);
    status("");
  }
}

async function startCalibration(runIds) {
  const box = $("#cal-error", calRoot);
  showError(box, null);
  if (!runIds.length) {
    showError(box, new Error("pick at least one stored run"));
    return;
  }
  const body = { run_ids: runIds };
  const ma = Number($("#cal-max-ma", calRoot).value);
  if (ma > 0) body.max_current_ma = ma;
  try {
    const created = await post("/api/calibrations", body);
    status(`calibration ${created.id} running…`);
    const cal = await waitFor(`/api/calibrations/${created.id}`);
    status(cal.status === "done" ? "" : `calibration ${cal.status}: ${cal.error || ""}`);
    await refreshCalList();
    await showCalibration(cal);
  } catch (err) {
    showError(box, err);
    status("");
  }
}

async function mapDetail(id) {
  if (!mapCache.has(id)) mapCache.set(id, await api.flowmap(id));
  return mapCache.get(id);
}

async function catalogueMap(cal) {
  if (cal.flowmap_id) return mapDetail(cal.flowmap_id);
  const maps = await api.flowmaps();
  const lib = maps.find((m) => m.sha256 === cal.flowmap_sha256);
  return lib ? mapDetail(lib.id) : null;
}

async function showCalibration(cal) {
  if (cal.status !== "done") {
    cal = await get(`/api/calibrations/${encodeURIComponent(cal.id)}`);
  }
  lastCal = cal;
  window.pv.calibration = cal;
  const detail = $("#cal-detail", calRoot);
  detail.hidden = false;
  $("#cal-title", calRoot).textContent = `${cal.id} — ${cal.status} (runs ${cal.run_ids.join(", ")})`;
  if (cal.status !== "done") return;
  const truth = cal.true_valves;
  const est = $("#cal-estimates tbody", calRoot);
  est.replaceChildren();
  cal.valves.forEach((v, i) => {
    est.append(
      cellRow([
        v.valve,
        v.identified ? "yes" : `no: ${v.reason || ""}`,
        v.identified ? `${fmtTick(v.gain_error)} ± ${fmtTick(v.gain_error_std)}` : null,
        truth ? truth[i].gain_error : null,
        v.identified ? `${fmtTick(v.deadband_shift_pct)} ± ${fmtTick(v.deadband_shift_std_pct)}` : null,
        truth ? truth[i].deadband_shift_pct : null,
        `${fmtTick(v.dp_range_bar[0])}–${fmtTick(v.dp_range_bar[1])}`,
        `${fmtTick(v.command_range_pct[0])}–${fmtTick(v.command_range_pct[1])}`,
        v.n_open_samples,
        cal.flowmap_ids[i] || "catalogue",
      ]),
    );
  });
  const amp = $("#cal-amp tbody", calRoot);
  amp.replaceChildren();
  for (const a of cal.amplifier_settings) {
    amp.append(
      cellRow([a.valve, a.threshold_pct, a.max_pct, a.rated_flow_lpm, a.rated_dp_bar, a.rated_command_pct,
        a.threshold_ma, a.max_ma, a.rated_command_ma]),
    );
  }
  $("#cal-amp-csv", calRoot).href = `/api/calibrations/${encodeURIComponent(cal.id)}/amplifier.csv`;
  const cat = await catalogueMap(cal);
  const dpSel = $("#cal-dp", calRoot);
  const keep = dpSel.value;
  dpSel.replaceChildren();
  (cat?.grid.dp_bar || []).forEach((dp, i) => dpSel.append(new Option(`${fmtTick(dp)} bar`, String(i))));
  if ([...dpSel.options].some((o) => o.value === keep)) dpSel.value = keep;
  else if (dpSel.options.length) dpSel.value = String(Math.floor(dpSel.options.length / 2));
  await drawCurves();
}

async function drawCurves() {
  const cal = lastCal;
  if (!cal || cal.status !== "done") return;
  const valve = Number($("#cal-valve", calRoot).value);
  const row = Number($("#cal-dp", calRoot).value || 0);
  const cat = await catalogueMap(cal);
  if (!cat) return;
  const calId = cal.flowmap_ids[valve - 1];
  const calMap = calId ? await mapDetail(calId) : cat;
  const curves = [
    { x: cat.grid.command_pct, y: cat.grid.q_lpm[row] },
    { x: calMap.grid.command_pct, y: calMap.grid.q_lpm[Math.min(row, calMap.grid.q_lpm.length - 1)] },
  ];
  curvePlot?.destroy();
  curvePlot = makePlot($("#cal-plot", calRoot), {
    key: "cal-curves",
    title: `valve ${valve} at ${fmtTick(cat.grid.dp_bar[row])} bar`,
    xLabel: "command (%)",
    yLabel: "Q (L/min)",
    series: [
      { label: "catalogue", stroke: PALETTE[0], dash: [6, 4], spanGaps: true },
      { label: calId ? "estimated" : "estimated (not identified)", stroke: PALETTE[1], spanGaps: true },
    ],
    data: alignXY(curves),
    height: 260,
  });
}

async function useCalibratedMaps() {
  const box = $("#cal-error", calRoot);
  showError(box, null);
  if (!lastCal || lastCal.status !== "done") {
    showError(box, new Error("show a finished calibration first"));
    return;
  }
  try {
    const cfg = { ...collect(), valve_flowmap_ids: lastCal.flowmap_ids };
    const run = await api.createRun(cfg);
    status(`run ${run.id} started with the calibrated maps`);
    document.dispatchEvent(new CustomEvent("pv:run-started", { detail: run.id }));
    calOpts.onRunStarted?.(run.id);
  } catch (err) {
    showError(box, err);
  }
}

// ------------------------------------------------------------------------------ tuning

let tuneRoot;
let tunePlot = null;
let lastTuning = null;

export function initTuning(el) {
  tuneRoot = el;
  $("#tn-start", el).addEventListener("click", startTuning);
  $("#tn-cancel", el).addEventListener("click", async () => {
    if (lastTuning) await post(`/api/tunings/${encodeURIComponent(lastTuning.id)}/cancel`).catch(() => {});
  });
  $("#tn-apply", el).addEventListener("click", applyGains);
}

function num(sel) {
  const v = $(sel, tuneRoot).value.trim();
  return v === "" ? undefined : Number(v);
}

async function startTuning() {
  const box = $("#tn-error", tuneRoot);
  showError(box, null);
  const scenario = collect();
  const body = {
    scenario,
    weights: { tracking: num("#tn-w-tracking") ?? 1, energy: num("#tn-w-energy") ?? 0.2, chatter: num("#tn-w-chatter") ?? 0.2 },
    max_evals: num("#tn-max-evals") ?? 40,
    max_factor: num("#tn-max-factor") ?? 4,
  };
  const valPayload = num("#tn-validate-payload");
  if (valPayload !== undefined) body.validate_on = { ...scenario, payload_kg: valPayload };
  try {
    const created = await post("/api/tunings", body);
    $("#tn-detail", tuneRoot).hidden = false;
    initPlot();
    const draw = redrawer(() => drawTuning(lastTuning));
    const job = await waitFor(`/api/tunings/${created.id}`, (t) => {
      lastTuning = t;
      draw();
    }, 250);
    lastTuning = job;
    drawTuning(job);
  } catch (err) {
    showError(box, err);
  }
}

function initPlot() {
  tunePlot?.destroy();
  tunePlot = makePlot($("#tn-plot", tuneRoot), {
    key: "tune-history",
    title: "cost per evaluation",
    xLabel: "evaluation",
    yLabel: "cost",
    series: [
      { label: "cost", stroke: PALETTE[0], points: { show: true, size: 4 } },
      { label: "best", stroke: PALETTE[1], width: 2 },
    ],
    height: 240,
  });
}

function drawTuning(t) {
  if (!t) return;
  window.pv.tuning = t;
  const p = t.progress || {};
  $("#tn-title", tuneRoot).textContent =
    `${t.id} — ${t.status}, evaluation ${p.evaluation ?? 0} of ${p.n ?? "?"}` +
    (p.best_cost != null ? `, best cost ${fmtTick(p.best_cost)}` : "") +
    (t.error ? ` (${t.error})` : "");
  $("#tn-progress", tuneRoot).value = p.n ? (p.evaluation || 0) / p.n : 0;
  const hist = t.history || [];
  const best = [];
  hist.forEach((c, i) => best.push(i ? Math.min(best[i - 1], c) : c));
  tunePlot?.u.setData([hist.map((_, i) => i + 1), hist, best]);
  const summary = $("#tn-summary", tuneRoot);
  summary.replaceChildren();
  if (t.cost != null) {
    summary.append(cellRow(["this scenario", t.default_cost, t.cost, `${fmtTick(100 * t.improvement)} %`]));
    if (t.validation) {
      const v = t.validation;
      summary.append(cellRow(["validation scenario", v.cost_default, v.cost_tuned,
        v.improvement == null ? null : `${fmtTick(100 * v.improvement)} %`]));
    }
  }
  const gains = $("#tn-gains tbody", tuneRoot);
  gains.replaceChildren();
  if (t.gains) {
    const cfg = collect();
    for (const [k, v] of Object.entries(t.gains)) gains.append(cellRow([`gains.${k}`, cfg.gains?.[k], v]));
    const g = t.adaptation?.gamma || [];
    g.forEach((v, i) => gains.append(cellRow([`adaptation.gamma[${i}]`, cfg.adaptation?.gamma?.[i], v])));
  }
  $("#tn-apply", tuneRoot).disabled = !t.gains;
  $("#tn-cancel", tuneRoot).disabled = FINISHED.includes(t.status);
}

function applyGains() {
  if (!lastTuning?.gains) return;
  const cfg = collect();
  cfg.gains = { ...(cfg.gains || {}), ...lastTuning.gains };
  cfg.adaptation = { ...(cfg.adaptation || {}), ...lastTuning.adaptation };
  fill(cfg);
  $("#tn-status", tuneRoot).textContent = "gains applied to the Run setup form";
}
