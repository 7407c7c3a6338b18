// progvalve dashboard: tabs and the wiring between the panels (no build step, ES modules).
import { api, auth } from "./js/api.js";
import { initBatches } from "./js/batches.js";
import { initCalibration, initTuning } from "./js/calibration.js";
import { initCompare, refreshList as refreshCompare } from "./js/compare.js";
import { initFlowmaps } from "./js/flowmaps.js";
import { initRunForm } from "./js/runform.js";
import { initRunList } from "./js/runs.js";
import { currentRun, initRunView, showRun } from "./js/runview.js";
import { initScene, loadInScene } from "./js/scene.js";

const $ = (sel) => document.querySelector(sel);

function showTab(name) {
  document.querySelectorAll("nav.tabs button").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  document.querySelectorAll("section.tab").forEach((s) => {
    s.hidden = s.id !== `tab-${name}`;
  });
  if (name === "compare") refreshCompare();
}

function showAuth(note) {
  $("#auth-box").hidden = false;
  $("#auth-token").value = auth.token;
  $("#auth-note").textContent = note || "";
  if (note) $("#auth-token").focus();
}

async function viewRun(id) {
  showTab("run");
  await showRun(id);
}

async function sceneRun(id) {
  showTab("run");
  await Promise.all([loadInScene(id), currentRun()?.id === id ? null : showRun(id)]);
}

async function main() {
  document.querySelectorAll("nav.tabs button").forEach((b) => b.addEventListener("click", () => showTab(b.dataset.tab)));
  api.health().then((h) => {
    $("#version").textContent = `v${h.version}`;
    if (h.auth) showAuth(auth.token ? "" : "starting runs and uploads needs the server's token");
  }).catch(() => {
    $("#version").textContent = "server unreachable";
  });
  document.addEventListener("pv:auth-required", (e) => showAuth(e.detail.message));
  $("#auth-save").addEventListener("click", () => {
    auth.token = $("#auth-token").value.trim();
    $("#auth-note").textContent = auth.token ? "saved" : "cleared";
  });
  await initScene($("#scene-pane"));
  initRunView($("#run-view"), { onScene: sceneRun });
  initRunList($("#run-list"), { onView: viewRun, onScene: sceneRun });
  await initRunForm($("#run-setup"), {
    onStarted: async (id) => {
      document.dispatchEvent(new CustomEvent("pv:run-started", { detail: id }));
      if ($("#rf-follow-3d").checked) loadInScene(id);
      await showRun(id);
    },
  });
  initFlowmaps($("#tab-flowmaps"));
  initCompare($("#tab-compare"));
  initBatches($("#tab-batches"));
  initCalibration($("#tab-calibration"), { onRunStarted: viewRun });
  initTuning($("#tab-tuning"));
  const m = location.hash.match(/^#run=(.+)$/);
  showTab(location.hash.startsWith("#tab=") ? location.hash.slice(5) : "run");
  if (m) await showRun(decodeURIComponent(m[1]));
  window.pv.ready = true;
}

main().catch((err) => {
  console.error(err);
  $("#fatal").hidden = false;
  $("#fatal").textContent = `The dashboard failed to start: ${err.message}`;
});
