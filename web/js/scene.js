// The viser 3D scene, embedded beside the plots. It is served same-origin at /viser/ (the
// service relays its websocket); which run it shows is set through POST /api/scene/load.
import { api } from "./api.js";

const $ = (sel, root = document) => root.querySelector(sel);

const POLL_MS = 2000;

let root;
let enabled = true;

export async function initScene(el) {
  root = el;
  const state = await api.scene().catch(() => ({ enabled: false }));
  enabled = state.enabled;
  if (!enabled) {
    $("#scene-frame", root).replaceWith(
      Object.assign(document.createElement("div"), {
        className: "scene-off",
        textContent: "The 3D scene is off on this server (PROGVALVE_SCENE=false).",
      }),
    );
    return;
  }
  showState(state);
  $("#scene-reload", root).addEventListener("click", () => {
    $("#scene-frame", root).src = "/viser/";
  });
  setInterval(() => {
    if (!document.hidden) api.scene().then(showState).catch(() => {});
  }, POLL_MS);
}

function showState(s) {
  const note = $("#scene-note", root);
  if (!s.run_id) {
    note.textContent = "no run loaded; press 3D on a run";
    return;
  }
  const what = s.following ? "following live" : s.playing ? `replaying at ${s.speed}×` : `t = ${s.t_s.toFixed(2)} s`;
  note.textContent = `${s.label} · ${s.run_id} · ${what}`;
}

/** Show a run in the 3D scene: a finished one replays, a running one is followed live. */
export async function loadInScene(runId) {
  if (!enabled) return null;
  try {
    const s = await api.sceneLoad(runId, true);
    showState(s);
    $("#scene-frame", root).scrollIntoView({ block: "nearest", behavior: "smooth" });
    return s;
  } catch (err) {
    $("#scene-note", root).textContent = `3D: ${err.message}`;
    return null;
  }
}
