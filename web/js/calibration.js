// Calibration panel: pick stored runs (or create the excitation set, on the ideal plant) or
// stored measured logs (several are fitted together), POST /api/calibrations (run_ids or
// measurement_ids; the server refuses a mix, in its own words), then show the per-valve
// estimates against the runs' true settings (gain errors in %), estimated vs catalogue curves
// and the amplifier settings in the displayed units, offer the deployable parameter set
// (controller.json, controller.h), and compare before and after: the Run setup's scenario on
// the calibration's valves, once with the catalogue maps and once with the calibrated ones,
// side by side in Compare.
import { api, get, post } from "./api.js";
import { emit, FLOWMAPS_CHANGED, MEASUREMENTS_CHANGED, on, RUN_STARTED, UNITS_CHANGED } from "./events.js";
import { fmt, runLabel } from "./labels.js";
import { alignXY, fmtTick, makePlot, PALETTE } from "./plots.js";
import { collect } from "./runform.js";
import { units } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
export const FINISHED = ["done", "failed", "cancelled"];
const pct = (v) => (v == null ? null : 100 * v);
/** The preset's excitation runs: DRC at these speeds over this range, auto and standard modes. */
const PRESET = { speedsRadS: [0.4, 1.0], fromRad: -0.4, toRad: 0.65 };

export function cellRow(values) {
  const tr = document.createElement("tr");
  for (const v of values) {
    const td = document.createElement("td");
    td.textContent = v == null ? "–" : typeof v === "number" ? fmtTick(v) : String(v);
    tr.append(td);
  }
  return tr;
}

export function showError(box, err) {
  box.hidden = !err;
  box.textContent = err ? err.message || String(err) : "";
}

export async function waitFor(url, onUpdate, everyMs = 300) {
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
  $("#cal-refresh", el).addEventListener("click", () => Promise.all([refreshRunPicker(), refreshLogPicker()]));
  $("#cal-start", el).addEventListener("click", () => startCalibration(pickedRuns(), pickedLogs()));
  $("#cal-preset", el).addEventListener("click", presetRuns);
  $("#cal-valve", el).addEventListener("change", drawCurves);
  $("#cal-dp", el).addEventListener("change", drawCurves);
  $("#cal-use", el).addEventListener("click", compareBeforeAfter);
  on(RUN_STARTED, () => refreshRunPicker());
  on(MEASUREMENTS_CHANGED, () => refreshLogPicker());
  on(UNITS_CHANGED, () => {
    presetHelp();
    if (lastCal) showCalibration(lastCal);
  });
  presetHelp();
  refreshRunPicker();
  refreshLogPicker();
  refreshCalList();
  logDefaults();
}

function pickedRuns() {
  return [...calRoot.querySelectorAll("#cal-runs input:checked")].map((c) => c.value);
}

function pickedLogs() {
  return [...calRoot.querySelectorAll("#cal-logs input:checked")].map((c) => c.value);
}

/** The valves' lag and play assumed for a log when left blank: the API's defaults. */
async function logDefaults() {
  try {
    const doc = await get("/openapi.json");
    const props = doc.components.schemas.CalibrationIn.properties;
    $("#cal-lag-ms", calRoot).placeholder = `default ${props.lag_s.default * 1e3}`;
    $("#cal-play-pct", calRoot).placeholder = `default ${props.hysteresis_pct.default}`;
  } catch (err) {
    console.warn(err);
  }
}

async function refreshLogPicker() {
  const tbody = $("#cal-logs tbody", calRoot);
  const keep = new Set(pickedLogs());
  const logs = (await api.measurements()).reverse();
  tbody.replaceChildren();
  for (const m of logs) tbody.append(pickRow(m.id, [m.name, m.duration_s, m.id], keep, `calibrate from log ${m.name} (${m.id})`));
}

/** What the preset does, in the page's angle unit. */
function presetHelp() {
  const a = (rad) => fmt(units.a(rad), 3);
  const [slow, fast] = PRESET.speedsRadS;
  $("#cal-preset-help", calRoot).textContent =
    `The preset creates four DRC runs on the ideal plant (the paper's model, without the rig's valve lag, ` +
    `sensor noise and friction: a calibration from runs reads their exact states) at ${a(slow)} and ` +
    `${a(fast)} ${units.angleLabel(1)} over ${a(PRESET.fromRad)}…${a(PRESET.toRad)} ${units.angleLabel()}, ` +
    "with auto and standard modes and the valve errors of the Run setup form, then calibrates from them. " +
    "A real machine is calibrated from its measured log (Logs tab).";
}

/** A table row whose first cell is a checkbox for ``id`` (ticked when ``keep`` has it), named
 * after the row (``name``) for assistive technology. */
function pickRow(id, cells, keep, name) {
  const tr = cellRow(["", ...cells]);
  const box = document.createElement("input");
  box.type = "checkbox";
  box.value = id;
  box.checked = keep.has(id);
  box.setAttribute("aria-label", name);
  tr.firstChild.replaceChildren(box);
  return tr;
}

/** What a calibration was fitted to, in a few words. */
function sourceText(c) {
  if (c.measurement_ids?.length) {
    return `${c.measurement_ids.length > 1 ? "logs" : "log"} ${c.measurement_ids.join(", ")}`;
  }
  return `runs ${c.run_ids.join(", ")}`;
}

async function refreshRunPicker() {
  const tbody = $("#cal-runs tbody", calRoot);
  const keep = new Set(pickedRuns());
  const runs = await api.runs({ status: "done", limit: 50 });
  tbody.replaceChildren();
  for (const r of runs) tbody.append(pickRow(r.id, [runLabel(r), r.id], keep, `calibrate from run ${runLabel(r)} (${r.id})`));
}

async function refreshCalList() {
  const tbody = $("#cal-list tbody", calRoot);
  const cals = await get("/api/calibrations?limit=20");
  tbody.replaceChildren();
  for (const c of cals) {
    const n = c.measurement_ids?.length || 0;
    const tr = cellRow([c.id, n ? `${n} log${n > 1 ? "s" : ""}` : `${c.run_ids.length} runs`, c.status, ""]);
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
      for (const v of PRESET.speedsRadS) {
        const cfg = {
          controller: "drc",
          // calibration from runs reads their exact states through the ideal model; a rig is
          // calibrated from its measured log (docs/calibration.md)
          profile: "ideal",
          payload_kg: base.payload_kg ?? 25,
          modes,
          valves: base.valves,
          log_every: 1,
          trajectory: { ...(base.trajectory || {}), v_max_rad_s: v, q_start_rad: PRESET.fromRad, q_end_rad: PRESET.toRad },
        };
        if (base.flowmap_id) cfg.flowmap_id = base.flowmap_id;
        ids.push((await api.createRun(cfg)).id);
      }
    }
    status(`calibration runs ${ids.join(", ")} started on the ideal plant…`);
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

async function startCalibration(runIds, logIds = []) {
  const box = $("#cal-error", calRoot);
  showError(box, null);
  if (!runIds.length && !logIds.length) {
    showError(box, new Error("pick stored runs or measured logs"));
    return;
  }
  const body = {};
  if (runIds.length) body.run_ids = runIds;
  if (logIds.length) {
    body.measurement_ids = logIds;
    const lag = $("#cal-lag-ms", calRoot).value.trim();
    const play = $("#cal-play-pct", calRoot).value.trim();
    if (lag) body.lag_s = Number(lag) / 1e3;
    if (play) body.hysteresis_pct = Number(play);
  }
  const ma = Number($("#cal-max-ma", calRoot).value);
  if (ma > 0) body.max_current_ma = ma;
  try {
    const created = await post("/api/calibrations", body);
    status(`calibration ${created.id} running…`);
    const cal = await waitFor(`/api/calibrations/${created.id}`);
    status(cal.status === "done" ? "" : `calibration ${cal.status}: ${cal.error || ""}`);
    await refreshCalList();
    if (cal.status === "done") emit(FLOWMAPS_CHANGED, { from: "calibration" });
    await showCalibration(cal);
  } catch (err) {
    showError(box, err);
    status("");
  }
}

/** Per log of the calibration: its windows and, per valve, whether it alone identified it. */
async function showLogCoverage(cal) {
  const box = $("#cal-per-log", calRoot);
  const logs = cal.logs || [];
  box.hidden = logs.length === 0;
  const tbody = $("#cal-log-coverage tbody", calRoot);
  tbody.replaceChildren();
  if (!logs.length) return;
  const names = new Map((await api.measurements().catch(() => [])).map((m) => [m.id, m.name]));
  for (const log of logs) {
    const tr = cellRow([names.get(log.measurement_id) || log.measurement_id, log.n_windows,
      ...log.valves.map((v) => (v.identifiable ? "✓" : "—"))]);
    tr.dataset.id = log.measurement_id;
    log.valves.forEach((v, i) => {
      tr.children[i + 2].title = v.identifiable
        ? `${v.n_open_samples} open samples, ${fmtTick(v.command_range_pct[0])}–${fmtTick(v.command_range_pct[1])} %`
        : v.reason || "";
    });
    tbody.append(tr);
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
  $("#cal-title", calRoot).textContent = `${cal.id} — ${cal.status} (${sourceText(cal)})`;
  $("#cal-none", calRoot).hidden = true;
  $("#cal-deploy", calRoot).replaceChildren();
  $("#cal-use", calRoot).disabled = cal.status !== "done";
  if (cal.status !== "done") return;
  const truth = cal.true_valves;
  const est = $("#cal-estimates tbody", calRoot);
  est.replaceChildren();
  cal.valves.forEach((v, i) => {
    est.append(
      cellRow([
        v.valve,
        v.identified ? "yes" : `no: ${v.reason || ""}`,
        v.identified ? `${fmtTick(pct(v.gain_error))} ± ${fmtTick(pct(v.gain_error_std))}` : null,
        truth ? pct(truth[i].gain_error) : null,
        v.identified ? `${fmtTick(v.deadband_shift_pct)} ± ${fmtTick(v.deadband_shift_std_pct)}` : null,
        truth ? truth[i].deadband_shift_pct : null,
        `${fmtTick(units.p(v.dp_range_bar[0] * 1e5))}–${fmtTick(units.p(v.dp_range_bar[1] * 1e5))}`,
        `${fmtTick(v.command_range_pct[0])}–${fmtTick(v.command_range_pct[1])}`,
        v.n_open_samples,
        cal.flowmap_ids[i] || "catalogue",
      ]),
    );
  });
  showPlant(cal.plant);
  showLogCoverage(cal);
  const amp = $("#cal-amp tbody", calRoot);
  amp.replaceChildren();
  for (const a of cal.amplifier_settings) {
    amp.append(
      cellRow([a.valve, a.threshold_pct, a.max_pct, units.q(a.rated_flow_lpm * (1e-3 / 60)), units.p(a.rated_dp_bar * 1e5),
        a.rated_command_pct, a.threshold_ma, a.max_ma, a.rated_command_ma]),
    );
  }
  $("#cal-amp-csv", calRoot).href = `/api/calibrations/${encodeURIComponent(cal.id)}/amplifier.csv`;
  deployLinks($("#cal-deploy", calRoot), `/api/calibrations/${encodeURIComponent(cal.id)}`, cal.id, "calibration");
  const cat = await catalogueMap(cal);
  const dpSel = $("#cal-dp", calRoot);
  const keep = dpSel.value;
  dpSel.replaceChildren();
  (cat?.grid.dp_pa || []).forEach((dp, i) => dpSel.append(new Option(`${fmtTick(units.p(dp))} ${units.label("pressure")}`, String(i))));
  calRoot.querySelectorAll("[data-unit-kind]").forEach((s) => {
    s.textContent = units.label(s.dataset.unitKind);
  });
  if ([...dpSel.options].some((o) => o.value === keep)) dpSel.value = keep;
  else if (dpSel.options.length) dpSel.value = String(Math.floor(dpSel.options.length / 2));
  await drawCurves();
}

/** The plant parameters a calibration from a measured log fitted (hidden for one from runs). */
function showPlant(plant) {
  $("#cal-plant-box", calRoot).hidden = !plant;
  const body = $("#cal-plant tbody", calRoot);
  body.replaceChildren();
  if (!plant) return;
  const P = units.label("pressure");
  const rows = [
    ["effective bulk modulus β_e", units.p(plant.beta_e_pa), units.p(plant.beta_e_std_pa), P],
    ["entrained air (at 1 atm)", 100 * plant.air_fraction, 100 * plant.air_fraction_std, "%"],
    ["leakage across the piston", plant.leakage_m3_s_pa * 1e5 * 6e4, plant.leakage_std_m3_s_pa * 1e5 * 6e4, "L/min per bar"],
    ["sensor delay", 1e3 * plant.sensor_delay_s, 1e3 * plant.sensor_delay_std_s, "ms"],
    ["valve lag (assumed)", 1e3 * plant.lag_s, null, "ms"],
    ["valve play (assumed)", plant.hysteresis_pct, null, "%"],
  ];
  for (const [name, v, std, unit] of rows) body.append(cellRow([name, v, std, unit]));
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
    { x: cat.grid.command_pct, y: cat.grid.q_m3_s[row].map(units.q) },
    { x: calMap.grid.command_pct, y: calMap.grid.q_m3_s[Math.min(row, calMap.grid.q_m3_s.length - 1)].map(units.q) },
  ];
  curvePlot?.destroy();
  curvePlot = makePlot($("#cal-plot", calRoot), {
    key: "cal-curves",
    fileName: `${cal.id}-valve-${valve}`,
    title: `valve ${valve} at ${fmtTick(units.p(cat.grid.dp_pa[row]))} ${units.label("pressure")}`,
    xLabel: "command (%)",
    yLabel: `Q (${units.label("flow")})`,
    series: [
      { label: "catalogue", stroke: PALETTE[0], dash: [6, 4], spanGaps: true },
      { label: calId ? "estimated" : "estimated (not identified)", stroke: PALETTE[1], spanGaps: true },
    ],
    data: alignXY(curves),
    height: 260,
  });
}

/** Links to a finished calibration's or tuning's deployable parameter set, with what each
 * file holds (``base``: its API path, ``kind``: "calibration" or "tuning"). */
export function deployLinks(box, base, id, kind) {
  const link = (file, title) => {
    const a = document.createElement("a");
    a.className = "btn small deploy-link";
    a.href = `${base}/${file}`;
    a.download = `${id}-${file}`;
    a.textContent = file;
    a.title = title;
    a.dataset.file = file;
    return a;
  };
  const head = document.createElement("h3");
  head.textContent = "Deployable parameter set";
  const row = document.createElement("div");
  row.className = "row";
  row.append(
    link("controller.json", "everything the controller on the machine needs, with units and provenance"),
    link("controller.h", "the same tables as a C99 header"),
  );
  const note = document.createElement("p");
  note.className = "small muted deploy-note";
  const maps = kind === "calibration"
    ? "per valve its flow map (the calibrated one, or the catalogue's where a valve was not identified)"
    : "the scenario's catalogue map for every valve";
  const gains = kind === "calibration"
    ? "the gains and adaptation rates of its runs (the defaults when they differ)"
    : "the tuned gains and adaptation rates";
  const plant = kind === "calibration" ? ", and from a log the plant fitted with the valves (β_e, air, leakage, sensor delay)" : "";
  const amp = kind === "calibration"
    ? "The amplifier settings alone, as a technician enters them, are the CSV of the Amplifier settings table above."
    : "The amplifier settings of calibrated valves come with a calibration (Calibration tab, its Amplifier settings CSV).";
  note.textContent =
    `controller.json holds ${maps}, the amplifier settings, ${gains}, the bounds of the estimates${plant}, ` +
    "each number with its unit, and where it all came from. controller.h holds the same tables for the " +
    `controller's firmware: static const double arrays and #defines, in C99. ${amp}`;
  box.replaceChildren(head, row, note);
}

/** The valves a calibration came from: the true valves of its runs, or of its logs when they
 * record them (a simulated practice log), else its own estimates. */
async function calibrationValves(cal) {
  if (cal.true_valves?.length) return { valves: cal.true_valves, from: "the true valves of its runs" };
  if (cal.measurement_ids?.length) {
    const logs = await Promise.all(cal.measurement_ids.map((id) => api.measurement(id).catch(() => null)));
    const known = logs.map((m) => m?.true_valves);
    if (known.every((v) => Array.isArray(v) && JSON.stringify(v) === JSON.stringify(known[0]))) {
      return { valves: known[0], from: "the true valves of its log" };
    }
  }
  const valves = cal.valves.map((v) => (v.identified
    ? { gain_error: v.gain_error, deadband_shift_pct: v.deadband_shift_pct }
    : { gain_error: 0, deadband_shift_pct: 0 }));
  return { valves, from: "the valves as the calibration estimated them (the machine's true valves are not known; a valve it did not identify is taken as the catalogue says)" };
}

/** Before and after: the Run setup's scenario on the calibration's valves, once with the
 * catalogue maps and once with the calibrated maps; the two runs side by side in Compare. */
async function compareBeforeAfter() {
  const box = $("#cal-error", calRoot);
  showError(box, null);
  const cal = lastCal;
  if (!cal || cal.status !== "done") {
    showError(box, new Error("show a finished calibration first"));
    return;
  }
  try {
    const base = collect();
    const { valves, from } = await calibrationValves(cal);
    const scenario = {
      ...base,
      valves: valves.map((v, i) => ({
        ...(base.valves?.[i] || {}), gain_error: v.gain_error, deadband_shift_pct: v.deadband_shift_pct,
      })),
    };
    delete scenario.flowmap_id;
    if (cal.flowmap_id) scenario.flowmap_id = cal.flowmap_id; // the catalogue map it started from
    const before = await api.createRun({ ...scenario, name: `${cal.id} before: catalogue maps` });
    const after = await api.createRun({
      ...scenario, valve_flowmap_ids: cal.flowmap_ids, name: `${cal.id} after: calibrated maps`,
    });
    emit(RUN_STARTED);
    const what = `the Run setup's scenario on ${from}`;
    status(`runs ${before.id} (catalogue maps) and ${after.id} (calibrated maps) started: ${what}`);
    await calOpts.onCompare?.([before.id, after.id], `Before and after calibration ${cal.id}: ${what}.`);
  } catch (err) {
    showError(box, err);
  }
}
