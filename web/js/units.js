// Display units. The API speaks SI (rad, Pa, m³/s, J, fractions); the page shows the units
// chosen in the header (pressure bar/psi/MPa, flow L/min/gpm, angle deg/rad, the tracking
// error in the angle unit or in mrad), kept in this
// browser's localStorage. Every panel and the CSV export convert through `units`.
// Conversion factors: 1 bar = 1e5 Pa, 1 psi = 6894.757293168 Pa, 1 US gal = 3.785411784 L
// (exact, as progvalve.units).

import { emit, UNITS_CHANGED } from "./events.js";

export const CHOICES = {
  pressure: {
    bar: { label: "bar", slug: "bar", si: 1e5 },
    psi: { label: "psi", slug: "psi", si: 6894.757293168 },
    MPa: { label: "MPa", slug: "mpa", si: 1e6 },
  },
  flow: {
    lpm: { label: "L/min", slug: "lpm", si: 1e-3 / 60 },
    gpm: { label: "gpm", slug: "gpm", si: 3.785411784e-3 / 60 },
  },
  angle: {
    deg: { label: "°", slug: "deg", si: Math.PI / 180 },
    rad: { label: "rad", slug: "rad", si: 1 },
  },
  // the tracking error: in the angle unit, or in mrad (the paper's unit)
  error: {
    angle: { label: "like angles" },
    mrad: { label: "mrad", si: 1e-3 },
  },
};

const DEFAULTS = { pressure: "bar", flow: "lpm", angle: "deg", error: "angle" };
const KEY = "pv.units";

function load() {
  try {
    const saved = JSON.parse(localStorage.getItem(KEY) || "{}");
    const out = { ...DEFAULTS };
    for (const k of Object.keys(DEFAULTS)) if (CHOICES[k][saved[k]]) out[k] = saved[k];
    return out;
  } catch {
    return { ...DEFAULTS };
  }
}

const POW = ["", "/s", "/s²", "/s³"];

export const units = {
  chosen: load(),
  /** Choose a unit ("pressure", "psi"); panels redraw on UNITS_CHANGED (events.js). */
  set(kind, key) {
    if (!CHOICES[kind]?.[key]) return;
    this.chosen = { ...this.chosen, [kind]: key };
    localStorage.setItem(KEY, JSON.stringify(this.chosen));
    emit(UNITS_CHANGED, this.chosen);
  },
  def(kind) {
    return CHOICES[kind][this.chosen[kind]];
  },
  /** Display value of an SI value of `kind`. */
  show(kind, si) {
    return si == null ? null : si / this.def(kind).si;
  },
  /** SI value of a displayed one. */
  si(kind, shown) {
    return shown * this.def(kind).si;
  },
  label(kind) {
    return this.def(kind).label;
  },
  p: (pa) => units.show("pressure", pa),
  q: (m3s) => units.show("flow", m3s),
  /** An angle or its 1st/2nd/3rd time derivative in the display unit. */
  a: (rad) => units.show("angle", rad),
  angleLabel(power = 0) {
    return `${this.label("angle")}${POW[power]}`;
  },
  /** The tracking error (a small angle): in the page's angle unit, or in mrad if chosen. */
  e(rad) {
    if (rad == null) return null;
    return this.chosen.error === "mrad" ? rad / CHOICES.error.mrad.si : units.a(rad);
  },
  eLabel() {
    return this.chosen.error === "mrad" ? "mrad" : this.angleLabel();
  },
};

/** Conversion of one logged series by its quantity (from the vocabulary): value and unit. */
export function seriesUnit(quantity) {
  switch (quantity) {
    case "pressure": return { conv: units.p, unit: units.label("pressure"), slug: units.def("pressure").slug };
    case "flow": return { conv: units.q, unit: units.label("flow"), slug: units.def("flow").slug };
    case "angle": return { conv: units.a, unit: units.angleLabel(0), slug: units.def("angle").slug };
    case "angular_rate": return { conv: units.a, unit: units.angleLabel(1), slug: `${units.def("angle").slug}_s` };
    case "angular_accel": return { conv: units.a, unit: units.angleLabel(2), slug: `${units.def("angle").slug}_s2` };
    case "force": return { conv: (v) => v, unit: "N", slug: "n" };
    case "time": return { conv: (v) => v, unit: "s", slug: "s" };
    case "command": return { conv: (v) => v, unit: "%", slug: "pct" };
    default: return { conv: (v) => v, unit: "", slug: "" };
  }
}

/** Metrics shown as cards and table columns: SI name → label, unit, converter (display units);
 * `better: "lower"` where a smaller value is the better one (Compare marks it per column). */
export function metricDefs() {
  return [
    { key: "e_max_rad", label: "max |e|", unit: units.eLabel(), conv: (v) => units.e(v), better: "lower" },
    { key: "e_final_rad", label: "final |e| (last 0.5 s)", unit: units.eLabel(), conv: (v) => units.e(v), better: "lower" },
    { key: "e_rms_rad", label: "rms e", unit: units.eLabel(), conv: (v) => units.e(v), better: "lower" },
    { key: "energy_j", label: "supply energy", unit: "kJ", conv: (j) => (j == null ? null : j / 1e3), better: "lower" },
    { key: "pump_volume_m3", label: "pump volume", unit: "L", conv: (v) => (v == null ? null : v * 1e3), better: "lower" },
    { key: "energy_rest_j", label: "energy at rest", unit: "kJ", conv: (j) => (j == null ? null : j / 1e3), better: "lower" },
    { key: "p_ripple_pa", label: "pressure ripple (rms)", unit: units.label("pressure"), conv: (v) => (v == null ? null : units.p(v)), better: "lower" },
    { key: "valve_travel_per_s", label: "busiest valve's travel", unit: "strokes/s", conv: (v) => v, better: "lower" },
    { key: "duration_s", label: "duration", unit: "s", conv: (s) => s },
  ];
}
