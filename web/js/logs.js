// Logs panel: the excitation plan to run on the machine (GET /api/excitation.csv), upload of a
// measured log (picker or drop zone, optional name, coil current and catalogue map; the
// server's refusal shown as it words it, with the offending lines of the file), the file's
// channels (POST /api/log-channels) mapped onto the project's quantities, prefilled
// from the mapping used for the last file with the same channels (localStorage) or the
// server's guess from their names and units, and sent as the upload's `channels`; the stored
// logs (View in the Run tab, 3D, .mat, Delete), and model validation of the selected log
// (POST /api/validations): predicted against measured P1 and P2 with the fit per chamber, what
// the fit means and what it judges, and how the replay started. With a calibration's maps the
// catalogue maps on the nominal plant are validated too and shown beside them; a calibration
// of the selected log is the first choice once it exists.
// Practice without a machine: the excitation plan run on the simulated rig and stored as a
// log (POST /api/measurements/practice), its true valves shown; a log's own calibration
// (POST /api/calibrations), then validation with it and its deployable parameter set
// (controller.json, controller.h).
// Text from the server or the file reaches the page only through textContent.
import { api, ApiError, get, post } from "./api.js";
import { waitFor } from "./calibration.js";
import { emit, FLOWMAPS_CHANGED, MEASUREMENTS_CHANGED, on, UNITS_CHANGED } from "./events.js";
import { saveBlob } from "./exports.js";
import { csvExcerpt, dropZone, sizeText } from "./flowmaps.js";
import { fmt, vocab } from "./labels.js";
import { makePlot } from "./plots.js";
import { units } from "./units.js";

const $ = (sel, el = root) => el.querySelector(sel);

/** Samples a validation asks for (the fit is computed on every sample regardless). */
const VALIDATION_POINTS = 3000;
/** After this long without an answer, the panel says why the first validation may take longer. */
const SLOW_VALIDATION_MS = 2500;

let root;
let hooks;
let pendingFile = null;
let maxLogBytes = null; // GET /api/health → limits.max_log_bytes
let pendingText = "";
let selected = null; // the log shown in the detail pane (GET /api/measurements/{id})
let valPlot = null;
let lastValidation = null; // {res, catalogue}: the chosen validation and, beside a calibration, the catalogue's
let inspected = null; // POST /api/log-channels of the pending file
let inspectSeq = 0;

window.pv = window.pv || {};

/** The quantities of a log: the project's name stem, a label, its units (the name's suffix). */
const QUANTITIES = [
  ["t", "time", ["s", "ms"]],
  ["q", "boom angle", ["deg", "rad"]],
  ["x", "or the cylinder length", ["mm", "m"]],
  ["p1", "head pressure P1", ["bar", "psi", "mpa", "pa"]],
  ["p2", "rod pressure P2", ["bar", "psi", "mpa", "pa"]],
  ["ps", "supply pressure Ps", ["bar", "psi", "mpa", "pa"]],
  ["pr", "tank pressure Pr", ["bar", "psi", "mpa", "pa"]],
  ...[1, 2, 3, 4, 5].map((k) => [`u${k}`, `valve ${k} command`, ["pct", "ma"]]),
  ["mode", "working mode", [""]],
];
const UNIT_LABELS = { pct: "%", ma: "mA", mpa: "MPa", pa: "Pa", deg: "°" };
const MAP_STORE = "pv.logs.channelMaps";

/** The key a file's mapping is remembered under: its sorted channel names. */
function channelSetKey(channels) {
  return JSON.stringify(channels.map((c) => c.name).sort());
}

function rememberedMaps() {
  try {
    return JSON.parse(localStorage.getItem(MAP_STORE) || "{}") || {};
  } catch {
    return {};
  }
}

function remember(channels, map) {
  const all = rememberedMaps();
  all[channelSetKey(channels)] = map;
  const keys = Object.keys(all);
  for (const k of keys.slice(0, Math.max(0, keys.length - 20))) delete all[k]; // the last 20
  try {
    localStorage.setItem(MAP_STORE, JSON.stringify(all));
  } catch (err) {
    console.warn(err);
  }
}

/** [stem, unit] of a project name such as ``p1_bar`` or ``mode``. */
function splitKey(key) {
  if (key === "mode") return ["mode", ""];
  const i = key.indexOf("_");
  return i < 0 ? [key, ""] : [key.slice(0, i), key.slice(i + 1)];
}

export function initLogs(el, h = {}) {
  root = el;
  hooks = h;
  dropZone($("#lg-drop"), $("#lg-file"), takeFile);
  $("#lg-upload").addEventListener("click", () => uploadPending());
  $("#lg-store-again").addEventListener("click", () => uploadPending({ allowDuplicate: true }));
  $("#lg-open-existing").addEventListener("click", async () => {
    const id = $("#lg-open-existing").dataset.id;
    clearUploadErrors();
    if (id) await selectLog(id);
  });
  $("#lg-refresh").addEventListener("click", () => refreshList());
  $("#lg-excitation").addEventListener("click", () => downloadExcitation());
  $("#lg-view").addEventListener("click", () => selected && hooks.onView?.(selected.id));
  $("#lg-3d").addEventListener("click", () => selected && hooks.onScene?.(selected.id));
  $("#lg-validate").addEventListener("click", () => validate());
  $("#lg-practice").addEventListener("click", () => practise());
  $("#lg-calibrate").addEventListener("click", () => calibrateSelected());
  $("#lg-val-maps").addEventListener("change", () => showExport());
  $("#lg-name").addEventListener("input", () => {
    $("#lg-name").dataset.auto = "0";
  });
  on(FLOWMAPS_CHANGED, () => {
    refreshMaps();
    if (selected) refreshValidationMaps();
  });
  on(UNITS_CHANGED, () => {
    if (lastValidation) showValidation(lastValidation.res, lastValidation.catalogue);
  });
  api.health().then((hl) => {
    maxLogBytes = hl.limits?.max_log_bytes ?? null;
    if (maxLogBytes) $("#lg-limit").textContent = `Logs of at most ${sizeText(maxLogBytes)}.`;
  }).catch(() => {});
  refreshMaps();
  refreshList();
}

function make(tag, props = {}, children = []) {
  const node = Object.assign(document.createElement(tag), props);
  node.append(...children);
  return node;
}

function errorBox(id, text) {
  const box = $(id);
  box.replaceChildren();
  box.hidden = !text;
  if (text) box.textContent = text;
  return box;
}

// ------------------------------------------------------------------ excitation plan

async function downloadExcitation() {
  errorBox("#lg-exc-error", null);
  const raw = $("#lg-exc-duration").value.trim();
  const url = api.excitationCsvUrl(raw === "" ? "40" : raw);
  try {
    const resp = await fetch(url);
    if (!resp.ok) {
      const body = await resp.json().catch(() => null);
      throw new ApiError(resp.status, body?.detail);
    }
    saveBlob(await resp.blob(), "excitation.csv");
    window.pv.excitationUrl = url; // read by the browser tests
  } catch (err) {
    errorBox("#lg-exc-error", err.message);
  }
}

// ------------------------------------------------------------------ practice

/** A form field's value: a number when it reads as one, else the text (the server names it). */
function numberOr(id) {
  const raw = $(id).value.trim();
  const v = Number(raw);
  return raw !== "" && Number.isFinite(v) ? v : raw;
}

/** The request of the practice form (also read by the browser tests). */
function practiceBody() {
  const choice = $("#lg-pr-valves").value;
  const valves =
    choice === "fig3"
      ? vocab.fig3Valves.map((v) => ({ gain_error: v.gain_error, deadband_shift_pct: v.deadband_shift_pct }))
      : choice === "exact"
        ? Array.from({ length: 5 }, () => ({ gain_error: 0, deadband_shift_pct: 0 }))
        : null;
  return {
    duration_s: numberOr("#lg-pr-duration"),
    payload_kg: numberOr("#lg-pr-payload"),
    valve_seed: numberOr("#lg-pr-valve-seed"),
    seed: numberOr("#lg-pr-seed"),
    valves,
  };
}

async function practise() {
  const box = errorBox("#lg-pr-error", null);
  root.querySelectorAll("#lg-pr-form .field-error").forEach((e) => {
    e.textContent = "";
  });
  const status = $("#lg-pr-status");
  const btn = $("#lg-practice");
  const body = practiceBody();
  btn.disabled = true;
  status.textContent = "running the plan on the simulated rig… (a fresh server first compiles its engine: a minute or two)";
  try {
    const m = await post("/api/measurements/practice", body);
    window.pv.practice = { body, log: m }; // read by the browser tests
    status.textContent = `stored “${m.name}”: ${m.n_rows} rows at ${fmt(m.sample_rate_hz, 4)} Hz`;
    await refreshList();
    await selectLog(m.id);
    emit(MEASUREMENTS_CHANGED, m);
  } catch (err) {
    const existing = err instanceof ApiError && err.status === 409 ? err.body?.existing : null;
    if (existing) {
      status.textContent = `this practice log is already stored as “${existing.name}”: shown on the right`;
      await selectLog(existing.id);
      return;
    }
    status.textContent = "";
    const items = err instanceof ApiError ? err.items : [];
    const rest = [];
    for (const item of items) {
      const field = (item.loc || []).filter((x) => x !== "body")[0];
      const slot = root.querySelector(`#lg-pr-form .field-error[data-pr="${field}"]`);
      if (slot) slot.textContent = item.msg;
      else rest.push(item.msg);
    }
    if (!items.length) rest.push(err.message || String(err));
    if (rest.length) {
      box.textContent = rest.join("\n");
      box.hidden = false;
    }
  } finally {
    btn.disabled = false;
  }
}

/** The true valves of a practice log, with a calibration's estimates beside them when given. */
function showTruth(m, cal = null) {
  const truth = m.practice?.valves;
  $("#lg-truth").hidden = !truth;
  if (!truth) return;
  const est = cal?.valves || [];
  const pct = (v) => (v == null ? "–" : (100 * v).toFixed(2));
  const num = (v) => (v == null ? "–" : v.toFixed(2));
  $("#lg-truth-table tbody").replaceChildren(
    ...truth.map((v, i) => {
      const e = est.find((x) => x.valve === i + 1);
      const ok = e?.identified;
      return make("tr", {}, [
        make("td", { textContent: String(i + 1) }),
        make("td", { className: "num", textContent: pct(v.gain_error) }),
        make("td", { className: "num lg-est-gain", textContent: ok ? pct(e.gain_error) : e ? "not identified" : "–" }),
        make("td", { className: "num", textContent: num(v.deadband_shift_pct) }),
        make("td", { className: "num lg-est-shift", textContent: ok ? num(e.deadband_shift_pct) : "–" }),
      ]);
    }),
  );
}

// ------------------------------------------------------------------ calibration of one log

async function calibrateSelected() {
  if (!selected) return;
  const m = selected;
  errorBox("#lg-cal-error", null);
  const status = $("#lg-cal-status");
  const btn = $("#lg-calibrate");
  btn.disabled = true;
  status.textContent = "calibrating: fitting the five valves and the plant to the log…";
  try {
    const created = await post("/api/calibrations", { measurement_ids: [m.id] });
    const cal = await waitFor(`/api/calibrations/${encodeURIComponent(created.id)}`, (job) => {
      status.textContent = `calibration ${job.id}: ${job.status}…`;
    });
    if (cal.status !== "done") throw new Error(`calibration ${cal.id} ${cal.status}: ${cal.error || ""}`);
    window.pv.logCalibration = cal; // read by the browser tests
    const n = cal.valves.filter((v) => v.identified).length;
    status.textContent = `calibration ${cal.id} done: ${n} of 5 valves identified; validate with it below`;
    if (selected?.id !== m.id) return;
    await refreshValidationMaps();
    $("#lg-val-maps").value = `cal:${cal.id}`;
    showExport();
    showTruth(m, cal);
  } catch (err) {
    status.textContent = "";
    errorBox("#lg-cal-error", err.message || String(err));
  } finally {
    btn.disabled = false;
  }
}

/** The download links of the chosen calibration's parameter set. */
function showExport() {
  const choice = $("#lg-val-maps").value;
  const id = choice.startsWith("cal:") ? choice.slice(4) : null;
  $("#lg-export").hidden = !id;
  if (!id) return;
  const base = `/api/calibrations/${encodeURIComponent(id)}`;
  $("#lg-export-cal").textContent = `calibration ${id}`;
  $("#lg-export-json").href = `${base}/controller.json`;
  $("#lg-export-json").setAttribute("download", `${id}-controller.json`);
  $("#lg-export-h").href = `${base}/controller.h`;
  $("#lg-export-h").setAttribute("download", `${id}-controller.h`);
}

// ------------------------------------------------------------------ upload

async function refreshMaps() {
  const sel = $("#lg-flowmap");
  const keep = sel.value;
  let maps = [];
  try {
    maps = await api.flowmaps("catalogue");
  } catch (err) {
    console.warn(err);
  }
  sel.replaceChildren(make("option", { value: "", textContent: "not given (the library's default map)" }));
  for (const fm of maps) sel.append(make("option", { value: fm.id, textContent: fm.name }));
  if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
}

async function takeFile(file) {
  pendingFile = file;
  pendingText = "";
  inspected = null;
  clearUploadErrors();
  $("#lg-channels").hidden = true;
  $("#lg-file-name").textContent = `${file.name} (${sizeText(file.size)}): press Upload to store it`;
  const name = $("#lg-name");
  if (!name.value.trim() || name.dataset.auto === "1") {
    name.value = file.name.replace(/\.[^.]+$/, "");
    name.dataset.auto = "1";
  }
  if (maxLogBytes != null && file.size > maxLogBytes) return; // refused at Upload, unsent
  await inspect(file);
}

/** List the file's channels (nothing is stored) and offer their mapping. */
async function inspect(file) {
  const seq = ++inspectSeq;
  const form = new FormData();
  form.append("file", file, file.name);
  errorBox("#lg-map-error", null);
  let found;
  try {
    found = await api.inspectMeasurement(form);
  } catch (err) {
    if (seq === inspectSeq) errorBox("#lg-map-error", err.message);
    $("#lg-channels").hidden = false;
    $("#lg-map tbody").replaceChildren();
    return;
  }
  if (seq !== inspectSeq || pendingFile !== file) return; // another file was chosen meanwhile
  inspected = found;
  if (found.format === "csv") pendingText = await file.text(); // to show a refused line
  const saved = rememberedMaps()[channelSetKey(found.channels)];
  showChannels(found, saved || found.guess, Boolean(saved));
  window.pv.logChannels = { inspected: found, remembered: Boolean(saved) }; // read by the browser tests
}

function showChannels(found, map, remembered) {
  $("#lg-channels").hidden = false;
  $("#lg-format").textContent = `${found.format_name}, ${found.n_channels} channels`;
  $("#lg-map-note").textContent = remembered
    ? "The mapping used for the last file with these channels."
    : "Guessed from the channels' names and units: check each row, and its unit.";
  const byStem = {};
  for (const [key, channel] of Object.entries(map || {})) byStem[splitKey(key)[0]] = [channel, splitKey(key)[1]];
  const tbody = $("#lg-map tbody");
  tbody.replaceChildren();
  for (const [stem, label, unitsOf] of QUANTITIES) {
    const chan = make("select", { className: "lg-map-channel" });
    chan.dataset.stem = stem;
    chan.setAttribute("aria-label", `channel of the ${label}`);
    chan.append(make("option", { value: "", textContent: "—" }));
    for (const c of found.channels) {
      const extra = [c.unit, `${c.n_samples} samples`].filter(Boolean).join(", ");
      chan.append(make("option", { value: c.name, textContent: `${c.name} (${extra})` }));
    }
    const unit = make("select", { className: "lg-map-unit" });
    unit.dataset.stem = stem;
    unit.setAttribute("aria-label", `unit of the ${label}`);
    for (const u of unitsOf) unit.append(make("option", { value: u, textContent: UNIT_LABELS[u] ?? (u || "names or codes") }));
    const [channel, u] = byStem[stem] || ["", ""];
    if (found.channels.some((c) => c.name === channel)) chan.value = channel;
    if (unitsOf.includes(u)) unit.value = u;
    unit.disabled = stem === "mode";
    chan.addEventListener("change", () => markNeedsCurrent());
    unit.addEventListener("change", () => markNeedsCurrent());
    tbody.append(make("tr", {}, [make("td", { textContent: label }), make("td", {}, [chan]), make("td", {}, [unit])]));
  }
  markNeedsCurrent();
}

/** The mapping of the table: project name with its unit → the file's channel. */
export function channelMap() {
  const out = {};
  for (const sel of root.querySelectorAll("#lg-map .lg-map-channel")) {
    if (!sel.value) continue;
    const stem = sel.dataset.stem;
    const unit = root.querySelector(`#lg-map .lg-map-unit[data-stem="${stem}"]`).value;
    out[stem === "mode" ? "mode" : `${stem}_${unit}`] = sel.value;
  }
  return out;
}

function markNeedsCurrent() {
  const needsCurrent = Object.keys(channelMap()).some((k) => k.endsWith("_ma"));
  $("#lg-max-current").closest(".field").classList.toggle("needed", needsCurrent);
}

function clearUploadErrors() {
  errorBox("#lg-error", null);
  $("#lg-duplicate").hidden = true;
  root.querySelectorAll("aside .field-error").forEach((e) => {
    e.textContent = "";
  });
}

async function uploadPending({ allowDuplicate = false } = {}) {
  clearUploadErrors();
  if (!pendingFile) {
    errorBox("#lg-error", "Choose or drop a log file first.");
    return;
  }
  if (maxLogBytes != null && pendingFile.size > maxLogBytes) {
    // the server's own refusal (413), said before the file is sent
    errorBox("#lg-error", `the file is over the limit of ${maxLogBytes} bytes`);
    return;
  }
  const form = new FormData();
  form.append("file", pendingFile, pendingFile.name);
  const name = $("#lg-name").value.trim();
  if (name) form.append("name", name);
  const maxMa = $("#lg-max-current").value.trim();
  if (maxMa) form.append("max_current_ma", maxMa);
  const fm = $("#lg-flowmap").value;
  if (fm) form.append("flowmap_id", fm);
  if (allowDuplicate) form.append("allow_duplicate", "true");
  const map = inspected ? channelMap() : null;
  // only what the names alone would not say: a CSV named as the project names needs no map
  const renames = Object.fromEntries(Object.entries(map || {}).filter(([k, c]) => k !== c));
  if (Object.keys(renames).length) form.append("channels", JSON.stringify(renames));
  const btn = $("#lg-upload");
  btn.disabled = true;
  try {
    const m = await api.uploadMeasurement(form);
    if (map && inspected) remember(inspected.channels, map);
    // stored: the form is emptied for the next log (on a refusal it is kept as it was)
    pendingFile = null;
    pendingText = "";
    inspected = null;
    $("#lg-channels").hidden = true;
    $("#lg-file").value = "";
    $("#lg-name").value = "";
    $("#lg-name").dataset.auto = "0";
    $("#lg-file-name").textContent =
      `stored “${m.name}”: ${m.n_rows} rows, ${fmt(m.duration_s, 4)} s at ${fmt(m.sample_rate_hz, 4)} Hz`;
    await refreshList();
    await selectLog(m.id);
    emit(MEASUREMENTS_CHANGED, m);
  } catch (err) {
    reportUploadError(err);
  } finally {
    btn.disabled = false;
  }
}

/** The server's refusal as it words it: a form field's next to it, a file's with its lines. */
function reportUploadError(err) {
  const box = $("#lg-error");
  const existing = err instanceof ApiError && err.status === 409 ? err.body?.existing : null;
  $("#lg-duplicate").hidden = !existing;
  $("#lg-open-existing").dataset.id = existing?.id || "";
  if (!(err instanceof ApiError) || !err.items.length) {
    errorBox("#lg-error", err.message || String(err));
    return;
  }
  box.replaceChildren();
  for (const item of err.items) {
    const field = (item.loc || []).at(-1);
    const slot = root.querySelector(`aside .field-error[data-for="${field}"]`);
    if (slot && item.line == null) {
      slot.textContent = item.msg;
      continue;
    }
    box.append(make("div", { className: "error-head", textContent: item.msg }));
    if (item.line != null && pendingText) box.append(csvExcerpt(pendingText, item.line));
  }
  box.hidden = box.childElementCount === 0;
}

// ------------------------------------------------------------------ stored logs

function when(iso) {
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? "" : d.toLocaleString([], { hour12: false });
}

export async function refreshList() {
  const tbody = $("#lg-list tbody");
  errorBox("#lg-list-error", null);
  let logs;
  try {
    logs = (await api.measurements()).reverse(); // newest first
  } catch (err) {
    errorBox("#lg-list-error", err.message);
    return [];
  }
  tbody.replaceChildren();
  for (const m of logs) {
    const open = make("a", { href: "#", className: "lg-open", textContent: m.name });
    open.addEventListener("click", (e) => {
      e.preventDefault();
      selectLog(m.id);
    });
    const view = make("button", { className: "btn small lg-view", textContent: "View", title: "plots in the Run tab" });
    view.addEventListener("click", () => hooks.onView?.(m.id));
    const scene = make("button", { className: "btn small lg-3d", textContent: "3D", title: "replay in the 3D scene" });
    scene.addEventListener("click", () => hooks.onScene?.(m.id));
    const mat = make("a", { className: "btn small lg-mat", href: api.measurementMatUrl(m.id), textContent: ".mat" });
    mat.setAttribute("download", "");
    const drop = make("button", { className: "btn small danger lg-delete", textContent: "Delete" });
    drop.addEventListener("click", () => deleteLog(m));
    const tr = make("tr", {}, [
      make("td", {}, [
        make("div", { className: "run-label" }, [open]),
        make("div", { className: "muted small", textContent: m.id }),
        make("div", { className: "muted small lg-created", textContent: `created ${when(m.created_at)}` }),
        make("div", { className: "lg-actions" }, [view, scene, mat, drop]),
      ]),
      make("td", { className: "num", textContent: fmt(m.duration_s, 4) }),
      make("td", { className: "num", textContent: fmt(m.sample_rate_hz, 4) }),
      make("td", { className: "num", textContent: String(m.n_rows) }),
    ]);
    tr.dataset.id = m.id;
    if (m.id === selected?.id) tr.classList.add("selected");
    tbody.append(tr);
  }
  $("#lg-count").textContent = `${logs.length} stored`;
  if (selected && !logs.some((m) => m.id === selected.id)) showNone();
  return logs;
}

async function deleteLog(m) {
  if (!confirm(`Delete the measured log “${m.name}” (${m.id})?`)) return;
  try {
    await api.deleteMeasurement(m.id);
  } catch (err) {
    errorBox("#lg-list-error", err.message);
    return;
  }
  if (selected?.id === m.id) showNone();
  await refreshList();
  emit(MEASUREMENTS_CHANGED, { deleted: m.id });
}

function showNone() {
  selected = null;
  lastValidation = null;
  $("#lg-detail").hidden = true;
  $("#lg-none").hidden = false;
}

function kv(label, value) {
  return make("div", { className: "kv" }, [make("span", { textContent: label }), value]);
}

/** Show a stored log's metadata and its validation form. */
export async function selectLog(id) {
  const m = await api.measurement(id);
  if (selected?.id !== m.id) {
    lastValidation = null;
    valPlot?.destroy();
    valPlot = null;
    $("#lg-val-cards").replaceChildren();
    $("#lg-val-side").replaceChildren();
    $("#lg-val-explain").hidden = true;
    errorBox("#lg-val-error", null);
    $("#lg-val-status").textContent = "";
    $("#lg-cal-status").textContent = "";
    errorBox("#lg-cal-error", null);
  }
  selected = m;
  root.querySelectorAll("#lg-list tbody tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.id === m.id));
  $("#lg-none").hidden = true;
  $("#lg-detail").hidden = false;
  $("#lg-title").textContent = m.name;
  $("#lg-mat").href = api.measurementMatUrl(m.id);
  $("#lg-file-dl").href = `/api/measurements/${encodeURIComponent(m.id)}/file`;
  const sources = Object.entries(m.sources).map(([si, col]) => `${si} ← ${col}`).join(", ");
  const info = [
    kv("id", make("code", { textContent: m.id })),
    kv("samples", document.createTextNode(
      `${m.n_rows} over ${fmt(m.duration_s, 4)} s at ${fmt(m.sample_rate_hz, 4)} Hz${m.uniform ? "" : " (not uniform)"}`)),
    kv("format", document.createTextNode(m.format || "csv")),
    kv("columns", document.createTextNode(m.columns.join(", "))),
    kv("series", document.createTextNode(sources)),
    kv("mode", document.createTextNode(m.has_mode ? "logged" : "not logged (inferred from the commands)")),
    kv("flow map", document.createTextNode(m.flowmap_id || "not given (the library's default)")),
  ];
  const mapped = Object.entries(m.channel_map || {});
  if (mapped.length) info.push(kv("channel map", document.createTextNode(mapped.map(([k, c]) => `${k} ← ${c}`).join(", "))));
  if (m.max_current_ma) info.push(kv("coil", document.createTextNode(`${fmt(m.max_current_ma)} mA full scale`)));
  if (m.comments.length) info.push(make("div", { className: "comments" }, m.comments.map((c) => make("div", { textContent: `# ${c}` }))));
  for (const w of m.warnings) info.push(make("div", { className: "warning", textContent: `⚠ ${w}` }));
  if (m.practice) {
    const p = m.practice;
    const valves = p.valve_seed == null ? "valves as chosen" : `random valves of seed ${p.valve_seed}`;
    info.push(kv("practice", document.createTextNode(
      `made on the simulated ${p.profile} rig: the ${fmt(p.duration_s)} s excitation plan, payload ${fmt(p.payload_kg)} kg, ${valves}, sensor noise seed ${p.seed}`)));
  }
  $("#lg-info").replaceChildren(...info);
  showTruth(m);
  const cals = await refreshValidationMaps();
  if (m.practice) showTruth(m, ownCalibration(cals, m)); // its estimates, when it was calibrated
  showExport();
  return m;
}

// ------------------------------------------------------------------ validation

async function refreshValidationMaps() {
  const sel = $("#lg-val-maps");
  const keep = sel.dataset.log === selected?.id ? sel.value : null;
  const [maps, cals] = await Promise.all([
    api.flowmaps("catalogue").catch(() => []),
    api.calibrations().catch(() => []),
  ]);
  const own = maps.find((f) => f.id === selected?.flowmap_id);
  sel.replaceChildren(make("option", {
    value: "",
    textContent: `catalogue: the log's map (${own ? own.name : "the library's default"})`,
  }));
  for (const fm of maps) sel.append(make("option", { value: `fm:${fm.id}`, textContent: `catalogue: ${fm.name}` }));
  const done = cals.filter((x) => x.status === "done");
  for (const c of done) {
    const from = c.measurement_ids?.length ? `log ${c.measurement_ids.join(", ")}` : `${c.run_ids.length} runs`;
    sel.append(make("option", { value: `cal:${c.id}`, textContent: `calibration ${c.id} (from ${from})` }));
  }
  sel.dataset.log = selected?.id || "";
  if (keep != null && [...sel.options].some((o) => o.value === keep)) {
    sel.value = keep;
  } else {
    // a calibration of this very log, once there is one (the newest), else the log's own map
    const mine = done.find((c) => c.measurement_ids?.includes(selected?.id));
    sel.value = mine ? `cal:${mine.id}` : "";
  }
  return cals;
}

/** The newest finished calibration of this log alone (the list is newest first), or null. */
function ownCalibration(cals, m) {
  return cals.find((c) => c.status === "done" && c.measurement_ids?.length === 1 && c.measurement_ids[0] === m.id) || null;
}

/** The request body of the validation chosen in the form (also read by the browser tests). */
function validationBody() {
  const body = { measurement_id: selected.id };
  const choice = $("#lg-val-maps").value;
  if (choice.startsWith("fm:")) body.flowmap_id = choice.slice(3);
  else if (choice.startsWith("cal:")) body.calibration_id = choice.slice(4);
  if ($("#lg-val-profile").value === "ideal") body.profile = "ideal";
  const every = Math.max(1, Math.floor(selected.n_rows / VALIDATION_POINTS));
  if (every > 1) body.every = every;
  return body;
}

/** Beside a calibration: the same log through the catalogue map it started from, on the
 * nominal plant (the calibration's own plant is what it fitted). */
async function catalogueBody(body) {
  const cal = await get(`/api/calibrations/${encodeURIComponent(body.calibration_id)}`);
  const out = { measurement_id: body.measurement_id };
  if (cal.flowmap_id) out.flowmap_id = cal.flowmap_id;
  if (body.profile) out.profile = body.profile;
  if (body.every) out.every = body.every;
  return out;
}

async function validate() {
  if (!selected) return;
  errorBox("#lg-val-error", null);
  const body = validationBody();
  const status = $("#lg-val-status");
  status.textContent = "replaying the log through the model…";
  // the first validation after the service starts waits for the model's kernels to be
  // compiled (or loaded from the cache): say so if the answer is slow to come
  const slow = setTimeout(() => {
    status.textContent = "replaying the log through the model… The first validation after the server " +
      "starts also waits for the model to be compiled (up to a minute on a fresh install; the server " +
      "begins it at start).";
  }, SLOW_VALIDATION_MS);
  const btn = $("#lg-validate");
  btn.disabled = true;
  try {
    const [res, catalogue] = await Promise.all([
      api.validate(body),
      body.calibration_id ? catalogueBody(body).then((b) => api.validate(b)) : null,
    ]);
    if (res.measurement_id !== selected?.id) return;
    lastValidation = { res, catalogue };
    window.pv.validation = { body, result: res, catalogue }; // read by the browser tests
    showValidation(res, catalogue);
    status.textContent = `${res.n_samples} samples replayed`;
  } catch (err) {
    status.textContent = "";
    errorBox("#lg-val-error", err.message);
  } finally {
    clearTimeout(slow);
    btn.disabled = false;
  }
}

function card(id, label, value, exact, unit) {
  const v = make("div", { className: "card-value" }, [
    make("span", { id, textContent: value }),
    make("span", { className: "unit", textContent: ` ${unit}` }),
  ]);
  v.firstChild.dataset.value = exact == null ? "" : String(exact);
  return make("div", { className: "card" }, [make("div", { className: "card-label", textContent: label }), v]);
}

const pct = (v) => (v == null ? "–" : v.toFixed(2));

/** Catalogue and calibrated side by side: fit and rms error per chamber. */
function sideBySide(res, catalogue) {
  const P = units.label("pressure");
  const rows = [
    ["fit P1 (head)", "%", (r) => pct(r.fit_p1_pct)],
    ["fit P2 (rod)", "%", (r) => pct(r.fit_p2_pct)],
    ["rms error P1", P, (r) => fmt(units.p(r.rmse_p1_pa), 4)],
    ["rms error P2", P, (r) => fmt(units.p(r.rmse_p2_pa), 4)],
    ["plant", "", (r) => `${r.plant.profile}, ${r.plant.source}`],
  ];
  const th = (text) => make("th", { textContent: text });
  const head = make("tr", {}, [th(""), th("catalogue maps, nominal plant"), th(`calibration ${res.calibration_id}: its maps and plant`)]);
  const body = rows.map(([label, unit, f]) => make("tr", {}, [
    make("th", { scope: "row", textContent: unit ? `${label} (${unit})` : label }),
    make("td", { className: "num", textContent: f(catalogue) }),
    make("td", { className: "num", textContent: f(res) }),
  ]));
  return make("table", { className: "compact metrics", id: "lg-val-compare" }, [
    make("thead", {}, [head]), make("tbody", {}, body),
  ]);
}

/** How the replay started, in the page's units: the log's first sample (server's words). */
function initialText(res) {
  const s = res.initial_state;
  if (!s) return "";
  const P = units.label("pressure");
  const a = `${fmt(units.a(s.q_rad), 4)} ${units.angleLabel()}`;
  const p = (v) => `${fmt(units.p(v), 4)} ${P}`;
  return `The replay starts at the log's first sample, t = ${fmt(s.t_s, 4)} s: q = ${a}, ` +
    `P1 = ${p(s.p1_pa)}, P2 = ${p(s.p2_pa)}${s.ps_pa != null ? `, P_s = ${p(s.ps_pa)}` : ""}. ${s.method}`;
}

function showValidation(res, catalogue = null) {
  const P = units.label("pressure");
  $("#lg-val-cards").replaceChildren(
    card("lg-fit-p1", "fit P1 (head)", pct(res.fit_p1_pct), res.fit_p1_pct, "%"),
    card("lg-fit-p2", "fit P2 (rod)", pct(res.fit_p2_pct), res.fit_p2_pct, "%"),
    card("lg-rmse-p1", "rms error P1", fmt(units.p(res.rmse_p1_pa), 4), res.rmse_p1_pa, P),
    card("lg-rmse-p2", "rms error P2", fmt(units.p(res.rmse_p2_pa), 4), res.rmse_p2_pa, P),
    card("lg-val-maps-used", "maps", [...new Set(res.maps.map((m) => m.source))].join(", "), null, ""),
    card("lg-val-plant", "plant", `${res.plant.profile}, ${res.plant.source}`, null, ""),
  );
  $("#lg-val-side").replaceChildren(...(catalogue ? [sideBySide(res, catalogue)] : []));
  const negative = [res.fit_p1_pct, res.fit_p2_pct].some((f) => f != null && f < 0);
  const plant = res.plant.profile === "ideal"
    ? "the ideal model (eq. (2)–(3) alone: no valve lag, entrained air or leakage)"
    : res.plant.source === "calibration"
      ? "the plant the calibration fitted with them (β_e, entrained air, leakage, sensor delay)"
      : "the nominal plant (the boom's β_e, the rig profile's default air, leakage and valve lag, no sensor delay)";
  $("#lg-val-judged").textContent =
    `Judged here: the whole model, the valves' maps and ${plant}, not the valves alone.` +
    (res.plant.source === "calibration" ? "" : " Before a calibration fits the plant, its mismatch alone can make a fit negative: " +
      "calibrate from this log (Calibration tab) and validate again to see the calibrated maps and plant beside the catalogue.");
  $("#lg-val-negative").hidden = !negative;
  $("#lg-val-initial").textContent = initialText(res);
  $("#lg-val-explain").hidden = false;
  const c = res.columns;
  const series = [
    { label: `P1 measured (${P})`, stroke: "#b2182b", width: 1.5 },
    { label: `P1 predicted (${P})`, stroke: "#f4a582", width: 2, dash: [6, 4] },
    { label: `P2 measured (${P})`, stroke: "#2166ac", width: 1.5 },
    { label: `P2 predicted (${P})`, stroke: "#92c5de", width: 2, dash: [6, 4] },
  ];
  const data = [c.t_s, ...["p1_meas_pa", "p1_pred_pa", "p2_meas_pa", "p2_pred_pa"].map((k) => c[k].map(units.p))];
  if (catalogue) {
    series[1].label = `P1 predicted, calibrated (${P})`;
    series[3].label = `P2 predicted, calibrated (${P})`;
    series.push(
      { label: `P1 predicted, catalogue (${P})`, stroke: "#e08214", width: 1.5, dash: [2, 3] },
      { label: `P2 predicted, catalogue (${P})`, stroke: "#5aae61", width: 1.5, dash: [2, 3] },
    );
    const k = catalogue.columns;
    data.push(k.p1_pred_pa.map(units.p), k.p2_pred_pa.map(units.p));
  }
  valPlot?.destroy();
  valPlot = makePlot($("#lg-val-plot"), {
    key: "log.validation",
    fileName: `${selected?.name || res.measurement_id}-validation`,
    title: "chamber pressures: measured and predicted by the model",
    yLabel: `P (${P})`,
    series,
    data,
    height: 320,
  });
}
