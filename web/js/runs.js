// Recent runs: status at a glance, and buttons to view a run's plots or load it into the 3D scene.
import { api } from "./api.js";
import { on, RUN_FINISHED, RUN_STARTED, UNITS_CHANGED } from "./events.js";
import { engineText, escapeHtml, fmt, runLabel } from "./labels.js";
import { units } from "./units.js";

const POLL_MS = 2000;

let root;
let tbody;
let hooks;
let timer = null;

export function initRunList(el, h) {
  root = el;
  tbody = el.querySelector("tbody");
  hooks = h;
  el.querySelector(".refresh").addEventListener("click", () => refresh());
  refresh();
  on(RUN_STARTED, () => refresh());
  on(RUN_FINISHED, () => refresh());
  on(UNITS_CHANGED, () => refresh());
  document.addEventListener("visibilitychange", () => {
    if (!document.hidden) refresh();
  });
}

export async function refresh() {
  clearTimeout(timer);
  let runs = [];
  try {
    runs = await api.runs({ limit: 25 });
  } catch (err) {
    console.warn(err);
  }
  root.querySelector(".rl-unit").textContent = units.eLabel();
  tbody.replaceChildren();
  for (const r of runs) {
    const tr = document.createElement("tr");
    tr.dataset.id = r.id;
    const pct = r.status === "running" ? ` ${Math.round(100 * r.progress)}%` : "";
    const engine = engineText(r.engine, r.status);
    const engineRow = r.engine
      ? `<div class="muted small rl-engine" title="${escapeHtml(engine.long)}">${escapeHtml(engine.short)}</div>`
      : "";
    tr.innerHTML = `
      <td><div class="run-label">${escapeHtml(runLabel(r))}${r.batch_id ? ' <span class="muted small">batch</span>' : ""}</div>
          <div class="muted small">${escapeHtml(r.id)}</div></td>
      <td><span class="badge st-${r.status}">${r.status}${pct}</span>${engineRow}</td>
      <td class="num">${fmt(units.e(r.metrics?.e_final_rad), 3)}</td>
      <td class="actions"><button class="btn small rl-view">View</button><button class="btn small rl-3d" title="load into the 3D scene">3D</button></td>`;
    tr.querySelector(".rl-view").addEventListener("click", () => hooks.onView(r.id));
    tr.querySelector(".rl-3d").addEventListener("click", () => hooks.onScene(r.id));
    tbody.append(tr);
  }
  if (runs.some((r) => r.status === "queued" || r.status === "running")) {
    timer = setTimeout(refresh, POLL_MS);
  }
}
