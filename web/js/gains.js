// The controller's gains and adaptation rates as the page shows them: one name each, and the
// unit it is shown in. The API keeps SI (GET /api/vocabulary, field_units); where the SI
// number is unwieldy (ε_p = 2·10¹⁵ Pa²/s) the page shows an engineering unit instead, with the
// SI value in the field's title. shown = SI × scale.
import { vocab } from "./labels.js";

/** (L/min per m³/s)² and bar² per Pa²: the factors of the flow and pressure units below. */
const LPM2 = (60 * 1e3) ** 2;
const BAR2 = 1e-10;

export const GAIN_FIELDS = [
  { path: "gains.k1", name: "k1" },
  { path: "gains.k2", name: "k2" },
  { path: "gains.k3", name: "k3" },
  { path: "gains.kp", name: "kp, off-side pressure" },
  { path: "gains.eps2", name: "ε2, robust motion" },
  { path: "gains.eps3", name: "ε3, robust force" },
  { path: "gains.eps_p", name: "ε_p, robust pressure", unit: "MPa²/s", scale: 1e-12 },
];

export const RATE_FIELDS = [
  { path: "adaptation.gamma[0]", name: "γ1, θ1 payload" },
  { path: "adaptation.gamma[1]", name: "γ2, θ2 disturbance" },
  { path: "adaptation.gamma[2]", name: "γ3, θ3 head flow", unit: "(L/min)²/s²", scale: LPM2 },
  { path: "adaptation.gamma[3]", name: "γ4, θ4 rod flow", unit: "(L/min)²/s²", scale: LPM2 },
  { path: "adaptation.gamma_q", name: "γ_Q, θ_Q off-side", unit: "(L/min)²/(bar²·s²)", scale: LPM2 / BAR2 },
];

const BY_PATH = new Map([...GAIN_FIELDS, ...RATE_FIELDS].map((f) => [f.path, f]));

/** How the field at `path` is shown: {name, unit, scale, siUnit}. */
export function shownAs(path) {
  const f = BY_PATH.get(path) || { name: path };
  const siUnit = vocab.fieldUnits[path] || "";
  return { name: f.name, unit: f.unit ?? siUnit, scale: f.scale ?? 1, siUnit };
}

/** The name of a field with its shown unit, e.g. "ε_p, robust pressure (MPa²/s)". */
export function labelOf(path) {
  const s = shownAs(path);
  return s.unit ? `${s.name} (${s.unit})` : s.name;
}

/** The SI value for a title, e.g. "SI: 2e+15 Pa²/s". */
export function siTitle(path, si) {
  if (typeof si !== "number") return "";
  const s = shownAs(path);
  const v = Number(si.toPrecision(12)); // no float noise from a typed value's conversion
  const a = Math.abs(v);
  const text = a >= 1e5 || (a !== 0 && a < 1e-3) ? v.toExponential() : String(v);
  return `SI: ${text}${s.siUnit ? ` ${s.siUnit}` : ""}`;
}
