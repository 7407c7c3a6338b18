// The viser 3D scene of this browser tab, embedded beside the plots.
//
// Every tab has a scene of its own: at start it asks for a tab id (POST /api/scene/tabs) and
// opens the scene's iframe at /viser/tab/<id>/; the service relays that iframe's websocket to
// this tab's viser client, and the REST calls below name the same id, so this tab's Load,
// Play or seek never moves another tab's boom. With an API token set on the server and none in
// this browser, the scene is a read-only view (it shows, but nothing here drives it).
//
// Two ways to drive it:
// * the 3D buttons (Recent runs, the run bar, the Logs list and detail) call loadInScene: the
//   run or log replays from its start (a running run is followed live);
// * "follow in 3D" (ticked by default, kept in localStorage): the scene follows the Run view.
//   The dashboard dispatches "progvalve:run" ({runId} or {measurementId}) when the Run view
//   shows a run or log, and "progvalve:cursor" ({..., tS}) when the plot cursor moves; the
//   scene then loads what is shown (paused) and seeks to the cursor. A run started from the
//   form is followed live and replayed once it has finished. Unticked, only the 3D buttons and
//   the scene's own panel move it.
//
// Every request to the tab goes through one queue, in order: a load asked for by a 3D button
// is never overtaken by the paused load that showing the same run in the Run view asks for
// (that one is dropped, as the scene already shows the run).
import { api, auth, get, post } from "./api.js";
import { on, RUN_FINISHED } from "./events.js";

const $ = (sel, root = document) => root.querySelector(sel);

const POLL_MS = 2000;
// Below about 600 px viser lays its panel out for phones, as a sheet over the bottom of the
// 3D view. A narrower iframe is therefore laid out at this width and scaled down to fit:
// the panel stays docked at the side, never over the boom.
const MIN_FRAME_PX = 640;
const FOLLOW_KEY = "pv.follow3d";

let root;
let enabled = true;
let tabId = null;
let control = false;
let shownRun = null; // key ("run:<id>" or "measurement:<id>") of what this tab's scene shows
let busy = false; // one request at a time, in order
let waiting = null; // the Run view's latest run or cursor move, not sent yet (only the latest)
const loads = []; // loads asked for by a 3D button: {src, resolve}, sent before `waiting`
let followBox = null; // the "follow in 3D" checkbox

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

/** Whether the scene follows the Run view ("follow in 3D", ticked unless unticked before). */
export function followsRunView() {
  return followBox ? followBox.checked : localStorage.getItem(FOLLOW_KEY) !== "0";
}

/** Wire the "follow in 3D" checkbox: its tick is kept in this browser (localStorage). */
function initFollowBox() {
  followBox = document.querySelector("#rf-follow-3d");
  if (!followBox) return;
  followBox.checked = localStorage.getItem(FOLLOW_KEY) !== "0";
  followBox.addEventListener("change", () => {
    localStorage.setItem(FOLLOW_KEY, followBox.checked ? "1" : "0");
    if (!followBox.checked) waiting = null; // what the Run view asked for is no longer wanted
  });
}

export async function initScene(el) {
  root = el;
  initFollowBox();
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
  // a run followed live replays from its start once it has finished
  on(RUN_FINISHED, (run) => {
    if (followsRunView() && run?.id && shownRun === `run:${run.id}`) loadInScene(run.id);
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
  if (!waiting && !busy && !loads.length) shownRun = keyOfState(s); // the panel's own Load may have changed it
  const id = s.source === "measurement" ? s.measurement_id : s.run_id;
  if (!id) {
    note(control ? "no run loaded; press 3D on a run" : "read-only 3D view: the server needs an API token");
    return;
  }
  const what = s.following ? "following live" : s.playing ? `replaying at ${s.speed}×` : `t = ${s.t_s.toFixed(2)} s`;
  note(`${s.label} · ${id} · ${what}${control ? "" : " · read-only"}`);
}

/** Show the run (or log) and time the Run view shows (coalesced: only the latest waiting
 * move is sent); nothing while "follow in 3D" is unticked. */
function follow(detail) {
  if (!enabled || !control || !sourceOf(detail) || !followsRunView()) return;
  waiting = detail;
  if (!busy) drain();
}

/** Send what is asked, in order: the 3D buttons' loads first, then the Run view's latest. */
async function drain() {
  busy = true;
  try {
    while (loads.length || waiting) {
      if (loads.length) {
        const { src, resolve } = loads.shift();
        try {
          const s = await post(`${tabPath()}/load`, { ...src.body, play: true });
          shownRun = src.key;
          showState(s);
          resolve(s);
        } catch (err) {
          note(`3D: ${err.message}`);
          resolve(null);
        }
        continue;
      }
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

/** Show a run in this tab's 3D scene: a finished one replays from its start, a running one is
 * followed live; kind "measurement": a stored measured log, replayed. Resolves to the tab's
 * state once the scene has it (null if refused). */
export function loadInScene(id, kind = "run") {
  if (!enabled) return Promise.resolve(null);
  if (!control) {
    note("read-only 3D view: enter the server's API token and reload to drive it");
    return Promise.resolve(null);
  }
  const src = sourceOf(kind === "measurement" ? { measurementId: id } : { runId: id });
  // from now on the scene shows this: the Run view's paused load of it is not needed, and a
  // cursor move from before the click would pause the replay
  shownRun = src.key;
  waiting = null;
  const done = new Promise((resolve) => loads.push({ src, resolve }));
  if (!busy) drain();
  $("#scene-frame", root).scrollIntoView({ block: "nearest", behavior: "smooth" });
  return done;
}
