// Engineer units at the edge of the page; the API speaks SI (rad, Pa, m³/s, J, fractions).

export const PA_PER_BAR = 1e5;
export const M3_S_PER_LPM = 1e-3 / 60;
export const DEG_PER_RAD = 180 / Math.PI;

export const MODE_NAMES = ["HOLD", "SE", "HSRE", "SR", "LSRR"];
export const MODE_TITLES = {
  HOLD: "hold",
  SE: "standard extension",
  HSRE: "high-side regeneration extension",
  SR: "standard retraction",
  LSRR: "low-side regeneration retraction",
};
export const VALVES = [
  "1 head → tank",
  "2 supply → head",
  "3 head ↔ rod (cross-port)",
  "4 supply → rod",
  "5 rod → tank",
];

export const bar = (pa) => (pa == null ? null : pa / PA_PER_BAR);
export const lpm = (m3s) => (m3s == null ? null : m3s / M3_S_PER_LPM);
export const mrad = (rad) => (rad == null ? null : rad * 1e3);
export const deg = (rad) => (rad == null ? null : rad * DEG_PER_RAD);

/** Angle unit of the page: "deg" or "rad" (the toggle in the run setup). */
export const angle = {
  unit: localStorage.getItem("pv.angleUnit") || "deg",
  set(u) {
    this.unit = u;
    localStorage.setItem("pv.angleUnit", u);
    document.dispatchEvent(new CustomEvent("pv:angle-unit", { detail: u }));
  },
  /** Display value of an SI angle (or angular rate, acceleration, jerk). */
  show(rad) {
    return rad == null ? null : this.unit === "deg" ? rad * DEG_PER_RAD : rad;
  },
  /** SI value of a displayed one. */
  si(v) {
    return this.unit === "deg" ? v / DEG_PER_RAD : v;
  },
  label(power = 0) {
    const u = this.unit === "deg" ? "°" : "rad";
    return power === 0 ? u : `${u}/s${power > 1 ? (power === 2 ? "²" : "³") : ""}`;
  },
};

/** A number for a table cell or card (about 4 significant digits, no exponent if avoidable). */
export function fmt(v, digits = 4) {
  if (v == null || Number.isNaN(v)) return "–";
  if (typeof v !== "number") return String(v);
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e5 || a < 1e-3) return v.toExponential(digits - 1);
  return Number(v.toPrecision(digits)).toString();
}

/** Metric definitions shown as cards and table columns: SI name → label, unit, converter. */
export const METRICS = [
  { key: "e_max_rad", label: "max |e|", unit: "mrad", conv: mrad },
  { key: "e_final_rad", label: "final |e| (last 0.5 s)", unit: "mrad", conv: mrad },
  { key: "e_rms_rad", label: "rms e", unit: "mrad", conv: mrad },
  { key: "energy_j", label: "supply energy", unit: "kJ", conv: (j) => (j == null ? null : j / 1e3) },
  {
    key: "pump_volume_m3",
    label: "pump volume",
    unit: "L",
    conv: (v) => (v == null ? null : v * 1e3),
  },
  { key: "duration_s", label: "duration", unit: "s", conv: (s) => s },
];

export function runLabel(run) {
  const c = (run.controller || run.config?.controller || "?").toUpperCase();
  const kg = run.payload_kg ?? run.config?.payload_kg ?? 0;
  return `${c} ${fmt(kg, 3)} kg`;
}

export function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}
