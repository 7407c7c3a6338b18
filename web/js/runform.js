// Run setup form: every input carries data-field (the run-config path the API names in its
// 422 errors, e.g. valves[2].gain_error), data-scale (shown = SI × scale) or data-angle (an
// angle or its 1st/2nd/3rd time derivative, shown in ° or rad). Defaults come from /openapi.json.
import { api, ApiError, runDefaults } from "./api.js";
import { angle, escapeHtml, VALVES } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);

export const FIG3_VALVES = [
  { gain_error: 0.12, deadband_shift_pct: 3 },
  { gain_error: -0.15, deadband_shift_pct: 4 },
  { gain_error: 0.1, deadband_shift_pct: -2 },
  { gain_error: -0.1, deadband_shift_pct: 3 },
  { gain_error: 0.15, deadband_shift_pct: -3 },
];

export const PRESETS = {
  reference: { label: "Reference run (all defaults)", apply: () => ({}) },
  fig3_25: {
    label: "Paper Fig. 3 — valve errors of SPEC §8, 25 kg",
    apply: () => ({ payload_kg: 25, valves: FIG3_VALVES }),
  },
  fig3_0: {
    label: "Paper Fig. 3 — valve errors of SPEC §8, 0 kg",
    apply: () => ({ payload_kg: 0, valves: FIG3_VALVES }),
  },
  quick: { label: "Quick check (3 s, fig. 3 errors, 25 kg)", apply: () => ({ duration_s: 3, payload_kg: 25, valves: FIG3_VALVES }) },
  standard: {
    label: "Standard modes only (no regeneration), fig. 3 errors",
    apply: () => ({ modes: "standard", valves: FIG3_VALVES }),
  },
};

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
  return {
    controller: d.controller,
    payload_kg: d.payload_kg,
    duration_s: d.duration_s,
    modes: d.modes,
    gains: d.gains,
    adaptation: d.adaptation,
    trajectory: d.trajectory,
    valves: Array.from({ length: 5 }, () => ({ ...d.valve })),
  };
}

function displayValue(input, si) {
  if (si == null || si === "") return "";
  if (input.dataset.angle != null) return roundShow(angle.show(si));
  const scale = Number(input.dataset.scale || 1);
  return roundShow(si * scale);
}

function roundShow(v) {
  if (typeof v !== "number") return v;
  if (v !== 0 && (Math.abs(v) >= 1e6 || Math.abs(v) < 1e-4)) return v.toExponential();
  return String(Number(v.toPrecision(8)));
}

function siValue(input) {
  const raw = input.value.trim();
  if (input.tagName === "SELECT") return raw || null;
  if (raw === "") return undefined;
  const v = Number(raw.replace(",", "."));
  if (!Number.isFinite(v)) return raw; // the server names the field and the bad value
  if (input.dataset.angle != null) return angle.si(v);
  return v / Number(input.dataset.scale || 1);
}

function buildValves() {
  const tbody = $("#rf-valves tbody", root);
  tbody.replaceChildren();
  VALVES.forEach((name, i) => {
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

export async function initRunForm(el, { onStarted }) {
  root = el;
  buildValves();
  defaults = await runDefaults();
  const presetSel = $("#rf-preset", root);
  for (const [key, p] of Object.entries(PRESETS)) {
    presetSel.append(new Option(p.label, key));
  }
  presetSel.addEventListener("change", () => applyPreset(presetSel.value));
  applyPreset("reference");
  root.querySelectorAll("[data-field]").forEach((input) => {
    input.addEventListener("input", () => clearFieldError(input.dataset.field));
  });
  root.querySelectorAll('input[name="angle-unit"]').forEach((r) => {
    r.checked = r.value === angle.unit;
    r.addEventListener("change", () => {
      const cfg = collect();
      angle.set(r.value);
      fill(cfg);
      updateAngleLabels();
    });
  });
  updateAngleLabels();
  await refreshFlowmapOptions();
  document.addEventListener("pv:flowmaps-changed", () => refreshFlowmapOptions());
  $("#rf-form", root).addEventListener("submit", async (e) => {
    e.preventDefault();
    await submit(onStarted);
  });
}

function updateAngleLabels() {
  root.querySelectorAll("[data-angle-label]").forEach((span) => {
    span.textContent = angle.label(Number(span.dataset.angleLabel));
  });
}

export function applyPreset(key) {
  const cfg = fullDefaults();
  const over = PRESETS[key]?.apply() || {};
  for (const [k, v] of Object.entries(over)) cfg[k] = structuredClone(v);
  const keepFlowmap = $('[data-field="flowmap_id"]', root)?.value;
  fill(cfg);
  if (keepFlowmap) $('[data-field="flowmap_id"]', root).value = keepFlowmap;
  clearAllErrors();
}

/** Put a run config (SI) into the form. */
export function fill(cfg) {
  root.querySelectorAll("[data-field]").forEach((input) => {
    const v = getPath(cfg, pathParts(input.dataset.field));
    if (v === undefined) return;
    if (input.tagName === "SELECT") input.value = v ?? "";
    else input.value = displayValue(input, v);
  });
}

/** The form as a run config in SI units (blank fields are left to the server's defaults). */
export function collect() {
  const cfg = {};
  root.querySelectorAll("[data-field]").forEach((input) => {
    const v = siValue(input);
    if (v === undefined) return;
    if (input.dataset.field === "flowmap_id" && !v) return;
    setPath(cfg, pathParts(input.dataset.field), v);
  });
  if (cfg.valves) {
    cfg.valves = Array.from({ length: 5 }, (_, i) => ({ ...defaults.valve, ...(cfg.valves[i] || {}) }));
  }
  if (cfg.adaptation?.gamma) {
    cfg.adaptation.gamma = [0, 1, 2, 3].map((i) => cfg.adaptation.gamma[i] ?? defaults.adaptation.gamma[i]);
  }
  return cfg;
}

async function refreshFlowmapOptions() {
  const sel = $('[data-field="flowmap_id"]', root);
  const keep = sel.value;
  const maps = await api.flowmaps();
  sel.replaceChildren(new Option("library default (generic-poppet-30lpm)", ""));
  for (const fm of maps) sel.append(new Option(`${fm.name} (${fm.id})`, fm.id));
  if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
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

/** Show 422 items next to their fields; the rest above the Start button. */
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
      let note = "";
      if (input.dataset.scale === "100") note = " (the API takes a fraction: 12 % = 0.12)";
      else if (input.dataset.angle != null && angle.unit === "deg") note = " (the API value is in rad)";
      slot.textContent = item.msg + note;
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
  try {
    const created = await api.createRun(cfg);
    onStarted?.(created.id, cfg);
  } catch (err) {
    showErrors(err);
  } finally {
    btn.disabled = false;
  }
}
