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

/** The compiled engine's build while a run waits for it or goes on uncompiled (the API's
 * `engine` of an active run, docs/service/operations.md, §Cold start): a short text for a
 * badge or a table row, and a sentence saying what happens meanwhile. */
export function engineText(engine, status) {
  if (!engine) return { short: "", long: "" };
  const kernels = `${engine.kernels_done}/${engine.kernels_total || "?"} kernels`;
  const took = engine.expected_s != null
    ? `${Math.round(engine.elapsed_s)} s of about ${Math.round(engine.expected_s)} s`
    : `${Math.round(engine.elapsed_s)} s so far`;
  if (engine.state === "failed") {
    return { short: "engine build failed", long: `Compiling the engine failed (${engine.error ?? "no reason given"}); the run compiles it itself.` };
  }
  const meanwhile = status === "queued"
    ? "This run waits in the queue meanwhile."
    : "This run goes on uncompiled meanwhile: the same results, more slowly; it moves to the compiled engine as soon as it is built.";
  return {
    short: `compiling engine · ${kernels}`,
    long: `Compiling the simulation engine (once per install and version): ${kernels}, ${took}. ${meanwhile}`,
  };
}
