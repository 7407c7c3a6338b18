// progvalve dashboard: tabs, display units and the wiring between the panels (no build step,
// ES modules; one module per panel in js/, shared labels in js/labels.js, units in js/units.js).
import { api, auth } from "./js/api.js";
import { initBatches } from "./js/batches.js";
import { initCalibration } from "./js/calibration.js";
import { compareRuns, initCompare, refreshList as refreshCompare } from "./js/compare.js";
import { AUTH_REQUIRED, emit, on, RUN_STARTED } from "./js/events.js";
import { initFlowmaps } from "./js/flowmaps.js";
import { loadVocabulary } from "./js/labels.js";
import { initLogs } from "./js/logs.js";
import { initRunForm, useFlowmap } from "./js/runform.js";
import { initRunList } from "./js/runs.js";
import { currentRun, initRunView, showMeasurement, showRun } from "./js/runview.js";
import { followsRunView, initScene, loadInScene } from "./js/scene.js";
import { initTuning } from "./js/tuning.js";
import { units } from "./js/units.js";

const $ = (sel) => document.querySelector(sel);

function showTab(name) {
  document.querySelectorAll("nav.tabs button").forEach((b) => {
    const active = b.dataset.tab === name;
    b.classList.toggle("active", active);
    b.setAttribute("aria-selected", String(active));
    b.tabIndex = active ? 0 : -1; // one tab stop for the whole tab list; the arrows move in it
  });
  document.querySelectorAll("section.tab").forEach((s) => {
    s.hidden = s.id !== `tab-${name}`;
  });
  if (name === "compare") refreshCompare();
}

/** The tab list as a tab list: arrow keys (and Home, End) move to a tab and show it. */
function initTabs() {
  const buttons = [...document.querySelectorAll("nav.tabs button")];
  buttons.forEach((b, i) => {
    b.addEventListener("click", () => showTab(b.dataset.tab));
    b.addEventListener("keydown", (e) => {
      const to = { ArrowRight: i + 1, ArrowLeft: i - 1, Home: 0, End: buttons.length - 1 }[e.key];
      if (to === undefined) return;
      e.preventDefault();
      const next = buttons[(to + buttons.length) % buttons.length];
      showTab(next.dataset.tab);
      next.focus();
    });
  });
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

/** A measured log in the Run view's plots (and, through its events, in the 3D scene). */
async function viewLog(id) {
  showTab("run");
  await showMeasurement(id);
}

async function sceneLog(id) {
  showTab("run");
  await Promise.all([loadInScene(id, "measurement"), currentRun()?.id === id ? null : showMeasurement(id)]);
}

function initUnits() {
  for (const kind of ["pressure", "flow", "angle", "error"]) {
    const sel = $(`#unit-${kind}`);
    sel.value = units.chosen[kind];
    sel.addEventListener("change", () => units.set(kind, sel.value));
  }
}

/** The 3D pane can be folded away; the plots then take the whole width (kept per browser). */
function initSceneToggle() {
  const grid = $("#run-view .top-grid");
  const btn = $("#scene-toggle");
  const apply = (hidden) => {
    grid.classList.toggle("scene-hidden", hidden);
    btn.setAttribute("aria-expanded", String(!hidden));
    localStorage.setItem("pv.sceneHidden", hidden ? "1" : "0");
  };
  apply(localStorage.getItem("pv.sceneHidden") === "1");
  btn.addEventListener("click", () => apply(!grid.classList.contains("scene-hidden")));
}

async function main() {
  initTabs();
  api.health().then((h) => {
    $("#version").textContent = `v${h.version}`;
    if (h.auth) showAuth(auth.token ? "" : "starting runs and uploads needs the server's token");
  }).catch(() => {
    $("#version").textContent = "server unreachable";
  });
  on(AUTH_REQUIRED, (detail) => showAuth(detail.message));
  $("#auth-save").addEventListener("click", () => {
    auth.token = $("#auth-token").value.trim();
    $("#auth-note").textContent = auth.token ? "saved" : "cleared";
  });
  await loadVocabulary();
  initUnits();
  initSceneToggle();
  await initScene($("#scene-pane"));
  initRunView($("#run-view"), { onScene: (id, kind) => (kind === "measurement" ? sceneLog(id) : sceneRun(id)) });
  initRunList($("#run-list"), { onView: viewRun, onScene: sceneRun });
  await initRunForm($("#run-setup"), {
    onStarted: async (id) => {
      emit(RUN_STARTED, id);
      if (followsRunView()) loadInScene(id);
      await showRun(id);
    },
  });
  initFlowmaps($("#tab-flowmaps"), {
    onUse: async (id) => {
      await useFlowmap(id);
      showTab("run");
    },
  });
  initLogs($("#tab-logs"), { onView: viewLog, onScene: sceneLog });
  initCompare($("#tab-compare"));
  initBatches($("#tab-batches"), { onView: viewRun });
  initCalibration($("#tab-calibration"), {
    onRunStarted: viewRun,
    onCompare: async (ids, what) => {
      showTab("compare");
      await compareRuns(ids, what);
    },
  });
  initTuning($("#tab-tuning"));
  const m = location.hash.match(/^#run=(.+)$/);
  const log = location.hash.match(/^#log=(.+)$/);
  showTab(location.hash.startsWith("#tab=") ? location.hash.slice(5) : "run");
  if (m) await showRun(decodeURIComponent(m[1]));
  else if (log) await showMeasurement(decodeURIComponent(log[1])).catch((err) => console.warn(err));
  window.pv.ready = true;
}

main().catch((err) => {
  console.error(err);
  $("#fatal").hidden = false;
  $("#fatal").textContent = `The dashboard failed to start: ${err.message}`;
});
