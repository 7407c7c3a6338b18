// HTTP client of the progvalve API (same origin, JSON, SI units).
// Errors come back as ApiError with the server's `detail`: a 422 detail is a list of
// {loc, msg, type, field?, line?, column?} (see /openapi.json and README "Errors").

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
    if (resp.status === 401) document.dispatchEvent(new CustomEvent("pv:auth-required", { detail: err }));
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
  flowmaps: () => get("/api/flowmaps"),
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
  liveUrl: (id) => `/api/runs/${encodeURIComponent(id)}/live`,
  batches: () => get("/api/batches"),
  batch: (id) => get(`/api/batches/${encodeURIComponent(id)}`),
  createBatch: (body) => post("/api/batches", body),
  batchCsvUrl: (id) => `/api/batches/${encodeURIComponent(id)}/table.csv`,
  scene: () => get("/api/scene"),
  sceneLoad: (runId, play = true) => post("/api/scene/load", { run_id: runId, play }),
  scenePlayback: (body) => post("/api/scene/playback", body),
};

/** Thin factor that keeps a series response near `points` samples per run. */
export function everyFor(durationS, points = 3000, dtS = 0.001) {
  return Math.max(1, Math.floor(durationS / dtS / points));
}

// ------------------------------------------------------------------ OpenAPI defaults

const FALLBACK = {
  controller: "arc",
  payload_kg: 0,
  duration_s: 12,
  modes: "auto",
  gains: { k1: 20, k2: 20, k3: 200, kp: 50, eps2: 200, eps3: 200, eps_p: 2e15 },
  adaptation: { gamma: [1, 1, 1e-7, 1e-7], gamma_q: 1e-20, theta0: [1, 0, 0, 0] },
  trajectory: {
    q_start_rad: -0.3, q_end_rad: 0.5, v_max_rad_s: 1, a_max_rad_s2: 2,
    jerk_max_rad_s3: 20, dwell_s: 1.5, hold_s: 0.5,
  },
  valve: { gain_error: 0, deadband_shift_pct: 0 },
};

function propsDefaults(schema) {
  const out = {};
  for (const [k, v] of Object.entries(schema?.properties || {})) {
    if ("default" in v) out[k] = v.default;
  }
  return out;
}

/** Run-config defaults as documented in /openapi.json (the library's own defaults). */
export async function runDefaults() {
  try {
    const doc = await get("/openapi.json");
    const body = doc.paths["/api/runs"].post.requestBody.content["application/json"].schema;
    const comps = doc.components.schemas;
    const top = propsDefaults(body);
    return {
      controller: top.controller ?? FALLBACK.controller,
      payload_kg: top.payload_kg ?? FALLBACK.payload_kg,
      duration_s: top.duration_s ?? FALLBACK.duration_s,
      modes: top.modes ?? FALLBACK.modes,
      gains: { ...FALLBACK.gains, ...propsDefaults(comps.Gains) },
      adaptation: { ...FALLBACK.adaptation, ...propsDefaults(comps.Adaptation) },
      trajectory: { ...FALLBACK.trajectory, ...propsDefaults(comps.TrajectoryParams) },
      valve: { ...FALLBACK.valve, ...propsDefaults(comps.ValveDeviation) },
    };
  } catch (err) {
    console.warn("OpenAPI defaults unavailable, using built-in ones", err);
    return structuredClone(FALLBACK);
  }
}
