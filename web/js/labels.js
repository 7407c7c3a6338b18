// Shared labels and formatting. The vocabulary (mode names, valve labels, series quantities,
// units of gains and rates, presets, the paper's Fig. 3 valve errors) is the API's
// GET /api/vocabulary, loaded once by loadVocabulary() before the panels start.
import { get } from "./api.js";

export const vocab = {
  modes: [],
  valves: [],
  series: [],
  fieldUnits: {},
  presets: [],
  fig3Valves: [],
};

/** Fetch the vocabulary (call once, before any panel is built). */
export async function loadVocabulary() {
  const v = await get("/api/vocabulary");
  vocab.modes = v.modes;
  vocab.valves = v.valves.map((x) => x.label);
  vocab.series = v.series;
  vocab.quantity = Object.fromEntries(v.series.map((s) => [s.name, s.quantity]));
  vocab.fieldUnits = v.field_units;
  vocab.presets = v.presets;
  vocab.fig3Valves = v.fig3_valves;
  return vocab;
}

/** Short mode name of a logged mode value, e.g. 2 → "HSRE". */
export function modeName(value) {
  return vocab.modes.find((m) => m.value === value)?.name ?? (value == null ? "–" : String(value));
}

/** Full mode name, e.g. 2 → "high-side regeneration extension". */
export function modeTitle(value) {
  return vocab.modes.find((m) => m.value === value)?.title ?? "";
}

/** A number for a table cell or card (about 4 significant digits, no exponent if avoidable). */
export function fmt(v, digits = 4) {
  if (v == null || Number.isNaN(v)) return "–";
  if (typeof v !== "number") return String(v);
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e5 || a < 1e-3) return v.toExponential(digits - 1);
  return Number(v.toPrecision(digits)).toString();
}

export function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

/** Local wall-clock time of an ISO timestamp, e.g. "14:03:27". */
export function clock(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? "" : d.toLocaleTimeString([], { hour12: false });
}

/** A run's label: its name, else the API's default label and the time it was created. */
export function runLabel(run) {
  if (run.name) return run.name;
  const base = run.label || `${(run.controller || "?").toUpperCase()} · ${fmt(run.payload_kg ?? 0, 3)} kg`;
  const t = clock(run.created_at);
  return t ? `${base} · ${t}` : base;
}

/** A batch's label: its name, else its size and time. */
export function batchLabel(b) {
  return b.name || `${b.n_runs} runs · ${clock(b.created_at)}`;
}

/** A message for a field shown in %, whose API value is a fraction ("in [-0.9, 2.0], got 2.5"). */
export function percentMessage(msg) {
  return msg
    .replace(/\[(-?[\d.]+(?:e-?\d+)?), (-?[\d.]+(?:e-?\d+)?)\]/g, (_, a, b) => `[${pct(a)}, ${pct(b)}] %`)
    .replace(/got (-?[\d.]+(?:e[-+]?\d+)?)/g, (_, a) => `got ${pct(a)} %`);
}

function pct(s) {
  return String(Number((100 * Number(s)).toPrecision(10)));
}
