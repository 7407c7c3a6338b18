// The viser 3D scene of this browser tab, embedded beside the plots.
//
// Every tab has a scene of its own: at start it asks for a tab id (POST /api/scene/tabs) and
// opens the scene's iframe at /viser/tab/<id>/; the service relays that iframe's websocket to
// this tab's viser client, and the REST calls below name the same id, so this tab's Load,
// Play or seek never moves another tab's boom. The 3D time follows the plots: the dashboard
// dispatches "progvalve:cursor" ({runId, tS}) when the plot cursor moves and "progvalve:run"
// ({runId}) when the Run view shows a run; a measured log shown there names itself as
// {measurementId} instead and loads through the same call ({"measurement_id"}). With an API
// token set on the server and none in this browser, the scene is a read-only view (it shows,
// but nothing here drives it).
import { api, auth, get, post } from "./api.js";

const $ = (sel, root = document) => root.querySelector(sel);

const POLL_MS = 2000;
// Below about 600 px viser lays its panel out for phones, as a sheet over the bottom of the
// 3D view. A narrower iframe is therefore laid out at this width and scaled down to fit:
// the panel stays docked at the side (and starts minimized), never over the boom.
const MIN_FRAME_PX = 640;

let root;
let enabled = true;
let tabId = null;
let control = false;
let shownRun = null; // key ("run:<id>" or "measurement:<id>") of what this tab's scene shows
let busy = false; // one cursor request at a time; later cursor moves replace the waiting one
let waiting = null;

const tabPath = () => `/api/scene/tabs/${encodeURIComponent(tabId)}`;

/** What an event names: a run or a measured log, its key and the body of a load. */
function sourceOf(detail) {
  if (detail?.measurementId) {
    return { key: `measurement:${detail.measurementId}`, body: { measurement_id: detail.measurementId } };
  }
  if (detail?.runId) return { key: `run:${detail.runId}`, body: { run_id: detail.runId } };
  return null;
}

function keyOfState(s) {
  if (s.source === "measurement") return `measurement:${s.measurement_id}`;
  return s.run_id ? `run:${s.run_id}` : null;
}

function randomId() {
  const bytes = crypto.getRandomValues(new Uint8Array(12));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

async function openTab() {
  const health = await api.health().catch(() => ({}));
  if (!health.auth || auth.token) {
    try {
      const t = await post("/api/scene/tabs");
      return { id: t.tab_id, control: t.control };
    } catch {
      // fall through: a view of its own that cannot be driven from here
    }
  }
  return { id: `ro-${randomId()}`, control: false };
}

export async function initScene(el) {
  root = el;
  const state = await get("/api/scene").catch(() => ({ enabled: false }));
  enabled = state.enabled;
  const frame = $("#scene-frame", root);
  if (!enabled) {
    frame.replaceWith(
      Object.assign(document.createElement("div"), {
        className: "scene-off",
        textContent: "The 3D scene is off on this server (PROGVALVE_SCENE=false).",
      }),
    );
    return;
  }
  ({ id: tabId, control } = await openTab());
  fitFrame(frame);
  new ResizeObserver(() => fitFrame(frame)).observe(frame.parentElement);
  frame.dataset.tab = tabId;
  frame.src = `/viser/tab/${encodeURIComponent(tabId)}/`;
  window.pv = window.pv || {};
  window.pv.scene = { tabId, control };
  note(control ? "no run loaded; press 3D on a run" : "read-only 3D view: the server needs an API token");
  $("#scene-reload", root).addEventListener("click", () => {
    frame.src = `/viser/tab/${encodeURIComponent(tabId)}/`;
  });
  window.addEventListener("progvalve:cursor", (e) => follow(e.detail));
  window.addEventListener("progvalve:run", (e) => {
    if (sourceOf(e.detail)) follow({ ...e.detail, tS: null });
  });
  setInterval(() => {
    if (!document.hidden) get(tabPath()).then(showState).catch(() => {});
  }, POLL_MS);
}

let fittedFor = null;

/** Lay the iframe out at least MIN_FRAME_PX wide, scaled to the width it has. */
function fitFrame(frame) {
  const pane = frame.parentElement;
  const style = getComputedStyle(pane);
  const width = pane.clientWidth - parseFloat(style.paddingLeft) - parseFloat(style.paddingRight);
  if (!(width > 0) || width === fittedFor) return;
  fittedFor = width;
  Object.assign(frame.style, { width: "", height: "", transform: "", marginRight: "", marginBottom: "" });
  if (width >= MIN_FRAME_PX) {
    frame.dataset.scale = "1";
    return;
  }
  const scale = width / MIN_FRAME_PX;
  const height = frame.getBoundingClientRect().height;
  Object.assign(frame.style, {
    width: `${MIN_FRAME_PX}px`,
    height: `${height / scale}px`,
    transformOrigin: "0 0",
    transform: `scale(${scale})`,
    // the layout box keeps the scaled size: nothing overflows the column
    marginRight: `${width - MIN_FRAME_PX}px`,
    marginBottom: `${height - height / scale}px`,
  });
  frame.dataset.scale = scale.toFixed(4);
}

function note(text) {
  $("#scene-note", root).textContent = text;
}

function showState(s) {
  if (!waiting && !busy) shownRun = keyOfState(s); // the panel's own Load may have changed it
  const id = s.source === "measurement" ? s.measurement_id : s.run_id;
  if (!id) {
    note(control ? "no run loaded; press 3D on a run" : "read-only 3D view: the server needs an API token");
    return;
  }
  const what = s.following ? "following live" : s.playing ? `replaying at ${s.speed}×` : `t = ${s.t_s.toFixed(2)} s`;
  note(`${s.label} · ${id} · ${what}${control ? "" : " · read-only"}`);
}

/** Show the run (or log) and time of the plot cursor (coalesced: only the latest waiting move
 * is sent). */
function follow(detail) {
  if (!enabled || !control || !sourceOf(detail)) return;
  waiting = detail;
  if (!busy) drain();
}

async function drain() {
  busy = true;
  try {
    while (waiting) {
      const { tS } = waiting;
      const src = sourceOf(waiting);
      waiting = null;
      try {
        let s = null;
        if (src.key !== shownRun) {
          s = await post(`${tabPath()}/load`, { ...src.body, play: false });
          shownRun = src.key;
        }
        if (Number.isFinite(tS)) s = await post(`${tabPath()}/playback`, { t_s: tS, playing: false });
        if (s) showState(s);
      } catch (err) {
        note(`3D: ${err.message}`);
      }
    }
  } finally {
    busy = false;
  }
}

/** Show a run in this tab's 3D scene: a finished one replays, a running one is followed live;
 * kind "measurement": a stored measured log, replayed. */
export async function loadInScene(id, kind = "run") {
  if (!enabled) return null;
  if (!control) {
    note("read-only 3D view: enter the server's API token and reload to drive it");
    return null;
  }
  const src = sourceOf(kind === "measurement" ? { measurementId: id } : { runId: id });
  try {
    const s = await post(`${tabPath()}/load`, { ...src.body, play: true });
    shownRun = src.key;
    showState(s);
    $("#scene-frame", root).scrollIntoView({ block: "nearest", behavior: "smooth" });
    return s;
  } catch (err) {
    note(`3D: ${err.message}`);
    return null;
  }
}
