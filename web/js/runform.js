// Run setup form. Every input carries data-field (the run-config path the API names in its 422
// errors, e.g. valves[2].gain_error), data-scale (shown = SI × scale) or data-angle (an angle or
// its 1st/2nd/3rd time derivative, shown in the page's angle unit). Defaults come from
// /openapi.json, presets from /api/vocabulary.
//
// Exact configs: each input keeps the exact SI value it shows (data-si) next to the text shown
// (data-shown); while the text is untouched the exact value is sent, so the untouched form sends
// the API's defaults to the last digit. The form is kept per tab (sessionStorage) and as the
// starting point of new tabs (localStorage), so a reload keeps it.
//
// Shown values are rounded to 4 significant digits (the exact value stays in data-si); the
// gains and rates are shown in the units of js/gains.js, their SI value in the title. The
// preset select says "custom" once the form no longer is the preset (a field edited, tuned
// gains applied).
import { api, ApiError, runDefaults } from "./api.js";
import { FLOWMAPS_CHANGED, on, UNITS_CHANGED } from "./events.js";
import { GAIN_FIELDS, RATE_FIELDS, shownAs, siTitle } from "./gains.js";
import { escapeHtml, percentMessage, vocab } from "./labels.js";
import { units } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);
const STORE_KEY = "pv.runSetup";
const CUSTOM = "custom";

let root;
let defaults;

/** Split "valves[2].gain_error" into ["valves", 2, "gain_error"]. */
export function pathParts(path) {
  return path.split(".").flatMap((p) => {
    const m = p.match(/^([^[]+)((\[\d+\])*)$/);
    if (!m) return [p];
    const idx = [...m[2].matchAll(/\[(\d+)\]/g)].map((x) => Number(x[1]));
    return [m[1], ...idx];
  });
}

function getPath(obj, parts) {
  return parts.reduce((o, k) => (o == null ? undefined : o[k]), obj);
}

function setPath(obj, parts, value) {
  let o = obj;
  parts.slice(0, -1).forEach((k, i) => {
    if (o[k] == null) o[k] = typeof parts[i + 1] === "number" ? [] : {};
    o = o[k];
  });
  o[parts.at(-1)] = value;
}

function fullDefaults() {
  const d = structuredClone(defaults);
  const cfg = { ...d, valves: Array.from({ length: vocab.valves.length || 5 }, () => ({ ...d.valve })) };
  delete cfg.valve;
  return cfg;
}

/** A value as the form shows it: 4 significant digits (the exact value is kept apart). */
function roundShow(v) {
  if (typeof v !== "number") return v;
  const r = Number(v.toPrecision(4));
  if (r !== 0 && (Math.abs(r) >= 1e6 || Math.abs(r) < 1e-4)) return r.toExponential();
  return String(r);
}

/** Factor from SI to the shown value of an input (with the angle unit it was shown in). */
function scaleOf(input, angleUnit = units.chosen.angle) {
  if (input.dataset.angle != null) return angleUnit === "deg" ? 180 / Math.PI : 1;
  return Number(input.dataset.scale || 1);
}

/** Show the SI value `si` in `input`, remembering it exactly. */
function setValue(input, si) {
  if (input.tagName === "SELECT") {
    input.value = si ?? "";
    return;
  }
  if (si == null || si === "") {
    input.value = "";
    input.dataset.si = "";
    input.dataset.shown = "";
    return;
  }
  input.dataset.si = String(si);
  input.dataset.angleUnit = units.chosen.angle;
  input.value = typeof si === "number" ? roundShow(si * scaleOf(input)) : String(si);
  input.dataset.shown = input.value;
  showSi(input);
}

/** The SI value of a gain or rate in its title (shown in an engineering unit). */
function showSi(input) {
  if (input.dataset.siTitle == null) return;
  const v = readValue(input);
  input.title = typeof v === "number" ? siTitle(input.dataset.field, v) : "";
}

/** The SI value of an input: exact while untouched, else the typed value converted. */
function readValue(input) {
  const raw = input.value.trim();
  if (input.tagName === "SELECT") return raw || null;
  if (raw === "") return undefined;
  if (input.value === input.dataset.shown && input.dataset.si !== "") {
    const exact = Number(input.dataset.si);
    if (Number.isFinite(exact)) return exact;
  }
  const v = Number(raw.replace(",", "."));
  if (!Number.isFinite(v)) return raw; // the server names the field and the bad value
  return v / scaleOf(input, input.dataset.angleUnit || units.chosen.angle);
}

function buildValves() {
  const tbody = $("#rf-valves tbody", root);
  tbody.replaceChildren();
  vocab.valves.forEach((name, i) => {
    const tr = document.createElement("tr");
    tr.innerHTML = `
      <td>${escapeHtml(name)}</td>
      <td><input class="num" data-field="valves[${i}].gain_error" data-scale="100" inputmode="decimal" aria-label="valve ${i + 1} gain error (%)">
          <div class="field-error" data-for="valves[${i}].gain_error"></div></td>
      <td><input class="num" data-field="valves[${i}].deadband_shift_pct" inputmode="decimal" aria-label="valve ${i + 1} deadband shift (%)">
          <div class="field-error" data-for="valves[${i}].deadband_shift_pct"></div></td>`;
    tbody.append(tr);
  });
}

/** The gains and rates: one field each, named and scaled as js/gains.js shows them. */
function buildGains() {
  const field = (f) => {
    const { name, unit, scale } = shownAs(f.path);
    const label = document.createElement("label");
    label.className = "field";
    label.innerHTML = `<span>${escapeHtml(name)}${unit ? ` (${escapeHtml(unit)})` : ""}</span>
      <input data-field="${escapeHtml(f.path)}" data-scale="${scale}" data-si-title="" inputmode="decimal" class="num">
      <span class="field-error" data-for="${escapeHtml(f.path)}"></span>`;
    return label;
  };
  $("#rf-gains", root).replaceChildren(...GAIN_FIELDS.map(field));
  $("#rf-rates", root).prepend(...RATE_FIELDS.map(field));
}

export async function initRunForm(el, { onStarted }) {
  root = el;
  buildValves();
  buildGains();
  defaults = await runDefaults();
  const presetSel = $("#rf-preset", root);
  for (const p of vocab.presets) presetSel.append(new Option(p.label, p.key));
  presetSel.append(new Option("custom (edited)", CUSTOM));
  presetSel.addEventListener("change", () => {
    if (presetSel.value === CUSTOM) return; // what the form holds is the custom setup
    applyPreset(presetSel.value);
    save();
  });
  await refreshFlowmapOptions();
  if (!restore()) applyPreset("reference");
  api.health().then((h) => {
    const max = h.limits?.max_duration_s;
    if (max != null) $("#rf-duration-limit", root).textContent = `> 0 s and at most ${max} s on this server`;
  }).catch(() => {});
  root.querySelectorAll("[data-field]").forEach((input) => {
    input.addEventListener("input", () => {
      clearFieldError(input.dataset.field);
      showSi(input);
      markCustom();
      save();
    });
    input.addEventListener("change", () => save());
  });
  $("#rf-name", root).addEventListener("input", () => save());
  on(UNITS_CHANGED, () => {
    redisplay();
    save();
  });
  updateAngleLabels();
  on(FLOWMAPS_CHANGED, () => refreshFlowmapOptions());
  $("#rf-form", root).addEventListener("submit", async (e) => {
    e.preventDefault();
    await submit(onStarted);
  });
}

/** Show every number again in the current units (exact values kept). */
function redisplay() {
  root.querySelectorAll("input[data-field]").forEach((input) => {
    const v = readValue(input);
    if (typeof v === "number") setValue(input, v); // a typed value is kept at full precision
  });
  updateAngleLabels();
}

function updateAngleLabels() {
  root.querySelectorAll("[data-angle-label]").forEach((span) => {
    span.textContent = units.angleLabel(Number(span.dataset.angleLabel));
  });
}

export function applyPreset(key) {
  const cfg = fullDefaults();
  const preset = vocab.presets.find((p) => p.key === key);
  for (const [k, v] of Object.entries(preset?.config || {})) cfg[k] = structuredClone(v);
  const keepFlowmap = $('[data-field="flowmap_id"]', root)?.value;
  fill(cfg);
  if (keepFlowmap) $('[data-field="flowmap_id"]', root).value = keepFlowmap;
  $("#rf-preset", root).value = key;
  clearAllErrors();
}

/** The form no longer is its preset: the preset select says "custom". */
export function markCustom() {
  $("#rf-preset", root).value = CUSTOM;
}

/** Put a run config (SI) into the form. */
export function fill(cfg) {
  root.querySelectorAll("[data-field]").forEach((input) => {
    const v = getPath(cfg, pathParts(input.dataset.field));
    if (v === undefined) return;
    setValue(input, v);
  });
}

/** The form as a run config in SI units (blank fields are left to the server's defaults). */
export function collect() {
  const cfg = {};
  root.querySelectorAll("[data-field]").forEach((input) => {
    const v = readValue(input);
    if (v === undefined) return;
    if (input.dataset.field === "flowmap_id" && !v) return;
    setPath(cfg, pathParts(input.dataset.field), v);
  });
  if (cfg.valves) {
    // only the settings the form shows: a valve's other fields keep the API's own defaults
    cfg.valves = Array.from({ length: vocab.valves.length }, (_, i) => ({ ...(cfg.valves[i] || {}) }));
  }
  if (cfg.adaptation?.gamma) {
    cfg.adaptation.gamma = defaults.adaptation.gamma.map((g, i) => cfg.adaptation.gamma[i] ?? g);
  }
  return cfg;
}

/** The name typed for the next run ("" = the default label). */
export function runName() {
  return $("#rf-name", root).value.trim();
}

// ------------------------------------------------------------------ kept across reloads

function save() {
  const fields = {};
  root.querySelectorAll("[data-field]").forEach((input) => {
    fields[input.dataset.field] = {
      value: input.value,
      si: input.dataset.si ?? null,
      shown: input.dataset.shown ?? null,
      unit: input.dataset.angleUnit ?? null,
    };
  });
  const state = JSON.stringify({ fields, name: $("#rf-name", root).value, preset: $("#rf-preset", root).value });
  sessionStorage.setItem(STORE_KEY, state);
  localStorage.setItem(STORE_KEY, state);
}

function restore() {
  let state;
  try {
    state = JSON.parse(sessionStorage.getItem(STORE_KEY) || localStorage.getItem(STORE_KEY) || "null");
  } catch {
    state = null;
  }
  if (!state?.fields) return false;
  applyPreset(state.preset && state.preset !== CUSTOM ? state.preset : "reference");
  root.querySelectorAll("[data-field]").forEach((input) => {
    const f = state.fields[input.dataset.field];
    if (!f) return;
    if (input.tagName === "SELECT") {
      if ([...input.options].some((o) => o.value === f.value)) input.value = f.value;
      return;
    }
    input.value = f.value;
    input.dataset.si = f.si ?? "";
    input.dataset.shown = f.shown ?? "";
    if (f.unit) input.dataset.angleUnit = f.unit;
  });
  $("#rf-name", root).value = state.name || "";
  if (state.preset === CUSTOM) markCustom();
  redisplay();
  return true;
}

// ------------------------------------------------------------------ flow maps, errors, submit

async function refreshFlowmapOptions() {
  const sel = $('[data-field="flowmap_id"]', root);
  const keep = sel.value;
  const maps = await api.flowmaps("catalogue");
  sel.replaceChildren(new Option("library default (generic-poppet-30lpm)", ""));
  for (const fm of maps) sel.append(new Option(`${fm.name} (${fm.id})`, fm.id));
  if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
}

/** Choose a catalogue map in the form (after the Flow maps panel offers it). */
export async function useFlowmap(id) {
  await refreshFlowmapOptions();
  $('[data-field="flowmap_id"]', root).value = id;
  save();
}

function clearFieldError(field) {
  const slot = root.querySelector(`.field-error[data-for="${CSS.escape(field)}"]`);
  if (slot) slot.textContent = "";
  root.querySelector(`[data-field="${CSS.escape(field)}"]`)?.classList.remove("invalid");
}

function clearAllErrors() {
  root.querySelectorAll(".field-error").forEach((s) => {
    s.textContent = "";
  });
  root.querySelectorAll(".invalid").forEach((s) => s.classList.remove("invalid"));
  const box = $("#rf-error", root);
  box.hidden = true;
  box.textContent = "";
}

/** Show 422 items next to their fields (in the field's unit); the rest above the Start button. */
export function showErrors(err) {
  clearAllErrors();
  const loose = [];
  const items = err instanceof ApiError && err.items.length ? err.items : [{ msg: err.message }];
  for (const item of items) {
    const field = item.field || (item.loc || []).slice(1).join(".");
    const input = field ? root.querySelector(`[data-field="${CSS.escape(field)}"]`) : null;
    const slot = field ? root.querySelector(`.field-error[data-for="${CSS.escape(field)}"]`) : null;
    if (input && slot) {
      input.classList.add("invalid");
      let msg = item.msg;
      if (input.dataset.scale === "100") msg = percentMessage(msg);
      else if (input.dataset.siTitle != null && input.dataset.scale !== "1") msg += ` (the API value is in ${shownAs(field).siUnit})`;
      else if (input.dataset.angle != null && units.chosen.angle === "deg" && !msg.includes("°")) msg += " (the API value is in rad)";
      slot.textContent = msg;
      input.closest("details")?.setAttribute("open", "");
    } else {
      loose.push(field ? `${field}: ${item.msg}` : item.msg);
    }
  }
  if (loose.length) {
    const box = $("#rf-error", root);
    box.hidden = false;
    box.textContent = loose.join("\n");
  }
}

async function submit(onStarted) {
  const btn = $("#rf-start", root);
  btn.disabled = true;
  clearAllErrors();
  const cfg = collect();
  const name = runName();
  try {
    const created = await api.createRun(name ? { ...cfg, name } : cfg);
    onStarted?.(created.id, cfg);
  } catch (err) {
    showErrors(err);
  } finally {
    btn.disabled = false;
  }
}
