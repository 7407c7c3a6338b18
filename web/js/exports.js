// Downloads made in the page: series CSV in the displayed units, a run's config as JSON,
// tables as CSV (plots as PNG: plots.js). (The .mat file is the API's
// GET /api/runs/{id}/series.mat.)
import { api } from "./api.js";
import { vocab } from "./labels.js";
import { seriesUnit } from "./units.js";

/** Save `blob` as `filename` through a temporary link. */
export function saveBlob(blob, filename) {
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

/** One CSV cell: numbers as they are, text quoted; a leading =, +, -, @ of text is defused. */
function cell(v) {
  if (v == null) return "";
  if (typeof v === "number") return Number.isFinite(v) ? String(v) : "";
  let s = String(v);
  if (/^[=+\-@\t\r]/.test(s)) s = `'${s}`;
  return /[",\n\r]/.test(s) ? `"${s.replace(/"/g, '""')}"` : s;
}

/** CSV text of a header and rows (arrays of cells). */
export function toCsv(header, rows) {
  return [header, ...rows].map((r) => r.map(cell).join(",")).join("\r\n") + "\r\n";
}

export function saveCsv(header, rows, filename) {
  saveBlob(new Blob([toCsv(header, rows)], { type: "text/csv" }), filename);
}

/** Column name of a series in display units: p1_pa → p1_psi, theta3_hat → theta3_hat_lpm. */
export function csvName(name, slug) {
  const base = name.replace(/_(pa|m3_s|rad_s|rad|pct|n|s)$/, "");
  if (name === "mode" || !slug) return name;
  return `${base}_${slug}`;
}

const MAX_VALUES = 4_000_000;

/** Every logged series of a finished run as CSV in the displayed units. */
export async function saveSeriesCsv(run) {
  const names = vocab.series.map((s) => s.name);
  const n = Math.max(1, Math.round((run.config?.duration_s ?? 12) / (run.config?.dt_control_s ?? 1e-3)));
  const every = Math.max(1, Math.ceil((n * names.length) / MAX_VALUES));
  const s = await api.series(run.id, { every });
  const fields = s.fields;
  const conv = fields.map((f) => seriesUnit(vocab.quantity[f]));
  const header = fields.map((f, i) => csvName(f, conv[i].slug));
  const rows = [];
  for (let i = 0; i < s.length; i++) rows.push(fields.map((f, j) => conv[j].conv(s.columns[f][i])));
  saveCsv(header, rows, `${run.id}-series.csv`);
}

/** The run's config (and its name and label) as JSON, ready for POST /api/runs. */
export function saveConfigJson(run) {
  const body = { ...run.config };
  if (run.name) body.name = run.name;
  saveBlob(new Blob([JSON.stringify(body, null, 2) + "\n"], { type: "application/json" }), `${run.id}-config.json`);
}
