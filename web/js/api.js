// HTTP client of the progvalve API (same origin, JSON, SI units).
// Errors come back as ApiError with the server's `detail`: a 422 detail is a list of
// {loc, msg, type, field?, line?, column?} (see /openapi.json and README "Errors").

import { AUTH_REQUIRED, emit } from "./events.js";

export class ApiError extends Error {
  constructor(status, detail) {
    super(ApiError.describe(status, detail));
    this.status = status;
    this.detail = detail;
  }

  /** The 422 items (possibly empty). */
  get items() {
    return Array.isArray(this.detail) ? this.detail : [];
  }

  static describe(status, detail) {
    if (typeof detail === "string") return detail;
    if (Array.isArray(detail)) {
      return detail.map((d) => `${d.field ?? (d.loc || []).slice(1).join(".")}: ${d.msg}`).join("; ");
    }
    return `HTTP ${status}`;
  }
}

// The API token (PROGVALVE_API_TOKEN): only needed when GET /api/health says "auth": true.
// Kept in this browser's localStorage and sent on POST and DELETE.
export const auth = {
  get token() {
    return localStorage.getItem("pv.token") || "";
  },
  set token(value) {
    if (value) localStorage.setItem("pv.token", value);
    else localStorage.removeItem("pv.token");
  },
  headers() {
    return this.token ? { authorization: `Bearer ${this.token}` } : {};
  },
};

async function parse(resp) {
  const type = resp.headers.get("content-type") || "";
  const body = type.includes("application/json") ? await resp.json() : await resp.text();
  if (!resp.ok) {
    const err = new ApiError(resp.status, body && typeof body === "object" ? body.detail : body);
    err.body = body;
    if (resp.status === 401) emit(AUTH_REQUIRED, err);
    throw err;
  }
  return body;
}

export async function get(path) {
  return parse(await fetch(path, { headers: { accept: "application/json" } }));
}

export async function post(path, body) {
  return parse(
    await fetch(path, {
      method: "POST",
      headers: { "content-type": "application/json", accept: "application/json", ...auth.headers() },
      body: JSON.stringify(body ?? {}),
    }),
  );
}

export async function del(path) {
  return parse(await fetch(path, { method: "DELETE", headers: auth.headers() }));
}

export async function upload(path, formData) {
  return parse(await fetch(path, { method: "POST", body: formData, headers: auth.headers() }));
}

// ------------------------------------------------------------------ resources

export const api = {
  health: () => get("/api/health"),
  flowmaps: (kind) => get(kind ? `/api/flowmaps?kind=${kind}` : "/api/flowmaps"),
  flowmap: (id) => get(`/api/flowmaps/${encodeURIComponent(id)}`),
  uploadFlowmap: (form) => upload("/api/flowmaps", form),
  deleteFlowmap: (id) => del(`/api/flowmaps/${encodeURIComponent(id)}`),
  flowmapCsvUrl: (id) => `/api/flowmaps/${encodeURIComponent(id)}/csv`,
  runs: (params = {}) => get(`/api/runs?${new URLSearchParams(params)}`),
  run: (id) => get(`/api/runs/${encodeURIComponent(id)}`),
  createRun: (config) => post("/api/runs", config),
  cancelRun: (id) => post(`/api/runs/${encodeURIComponent(id)}/cancel`),
  series: (id, { fields, every } = {}) => {
    const q = new URLSearchParams();
    if (fields) q.set("fields", fields.join(","));
    if (every) q.set("every", String(every));
    return get(`/api/runs/${encodeURIComponent(id)}/series?${q}`);
  },
  seriesCsvUrl: (id) => `/api/runs/${encodeURIComponent(id)}/series.csv`,
  seriesMatUrl: (id) => `/api/runs/${encodeURIComponent(id)}/series.mat`,
  liveSeries: (id) => get(`/api/runs/${encodeURIComponent(id)}/live/series`),
  reference: (id) => get(`/api/runs/${encodeURIComponent(id)}/reference`),
  liveUrl: (id) => `/api/runs/${encodeURIComponent(id)}/live`,
  batches: () => get("/api/batches"),
  batch: (id) => get(`/api/batches/${encodeURIComponent(id)}`),
  createBatch: (body) => post("/api/batches", body),
  batchCsvUrl: (id) => `/api/batches/${encodeURIComponent(id)}/table.csv`,
  scene: () => get("/api/scene"),
  measurements: () => get("/api/measurements"),
  measurement: (id) => get(`/api/measurements/${encodeURIComponent(id)}`),
  uploadMeasurement: (form) => upload("/api/measurements", form),
  inspectMeasurement: (form) => upload("/api/log-channels", form),
  deleteMeasurement: (id) => del(`/api/measurements/${encodeURIComponent(id)}`),
  measurementSeries: (id, { fields, every } = {}) => {
    const q = new URLSearchParams();
    if (fields) q.set("fields", fields.join(","));
    if (every) q.set("every", String(every));
    return get(`/api/measurements/${encodeURIComponent(id)}/series?${q}`);
  },
  measurementMatUrl: (id) => `/api/measurements/${encodeURIComponent(id)}/series.mat`,
  excitationCsvUrl: (durationS) => `/api/excitation.csv?${new URLSearchParams({ duration_s: String(durationS) })}`,
  validate: (body) => post("/api/validations", body),
  calibrations: (limit = 50) => get(`/api/calibrations?limit=${limit}`),
};

/** Thin factor that keeps a series response near `points` samples per run. */
export function everyFor(durationS, points = 3000, dtS = 0.001) {
  return Math.max(1, Math.floor(durationS / dtS / points));
}

// ------------------------------------------------------------------ OpenAPI defaults

function propsDefaults(schema) {
  const out = {};
  for (const [k, v] of Object.entries(schema?.properties || {})) {
    if ("default" in v) out[k] = v.default;
  }
  return out;
}

function component(doc, ref) {
  return ref ? doc.components.schemas[ref.split("/").at(-1)] : null;
}

/**
 * Run-config defaults as documented in /openapi.json (the library's own defaults, exact):
 * the top-level defaults, each nested object's defaults, and `valve` (one entry of `valves`).
 */
export async function runDefaults() {
  const doc = await get("/openapi.json");
  const body = doc.paths["/api/runs"].post.requestBody.content["application/json"].schema;
  const out = {};
  for (const [k, v] of Object.entries(body.properties || {})) {
    if (k === "name") continue; // a label, not a setting
    if ("default" in v) out[k] = structuredClone(v.default);
    else if (v.$ref) out[k] = propsDefaults(component(doc, v.$ref));
    else if (k === "valves" && v.items?.$ref) out.valve = propsDefaults(component(doc, v.items.$ref));
  }
  return out;
}
