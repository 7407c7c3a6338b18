// Flow maps panel: upload (file picker or drag-and-drop), inline validation errors with the
// offending line, the family of curves Q(command) per ΔP with cracking points, list/download/delete.
import { api, ApiError } from "./api.js";
import { makePlot, alignXY, pointsOnly, PALETTE } from "./plots.js";
import { escapeHtml, fmt } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);

let root;
let selectedId = null;
let familyPlot = null;
let lastFileText = "";

export function initFlowmaps(el) {
  root = el;
  const drop = $("#fm-drop", root);
  const input = $("#fm-file", root);
  input.addEventListener("change", () => {
    if (input.files?.length) takeFile(input.files[0]);
  });
  for (const ev of ["dragenter", "dragover"]) {
    drop.addEventListener(ev, (e) => {
      e.preventDefault();
      drop.classList.add("hover");
    });
  }
  for (const ev of ["dragleave", "drop"]) {
    drop.addEventListener(ev, (e) => {
      e.preventDefault();
      drop.classList.remove("hover");
    });
  }
  drop.addEventListener("drop", (e) => {
    const f = e.dataTransfer?.files?.[0];
    if (f) takeFile(f);
  });
  drop.addEventListener("click", (e) => {
    if (e.target === drop || e.target.classList.contains("drop-hint")) input.click();
  });
  $("#fm-upload", root).addEventListener("click", () => uploadPending());
  refreshList();
}

let pendingFile = null;

async function takeFile(file) {
  pendingFile = file;
  clearError();
  $("#fm-file-name", root).textContent = `${file.name} (${fmt(file.size / 1024, 3)} KiB)`;
  const nameField = $("#fm-name", root);
  if (!nameField.value.trim() || nameField.dataset.auto === "1") {
    nameField.value = file.name.replace(/\.[^.]+$/, "");
    nameField.dataset.auto = "1";
  }
  lastFileText = await file.text();
  const header = lastFileText.split(/\r?\n/).find((l) => l.trim() && !l.trim().startsWith("#")) || "";
  const needsCurrent = /current_ma/i.test(header);
  const current = $("#fm-max-current", root);
  current.closest(".field").classList.toggle("needed", needsCurrent);
  if (needsCurrent && !current.value.trim()) {
    showError(
      "This map gives the command as current_ma: enter the coil's maximum current (mA), then press Upload.",
      "max_current_ma",
    );
    current.focus();
    return;
  }
  await uploadPending();
}

async function uploadPending() {
  if (!pendingFile) {
    showError("Choose or drop a CSV file first.");
    return;
  }
  clearError();
  const form = new FormData();
  form.append("file", pendingFile, pendingFile.name);
  const name = $("#fm-name", root).value.trim();
  if (name) form.append("name", name);
  const maxMa = $("#fm-max-current", root).value.trim();
  if (maxMa) form.append("max_current_ma", maxMa);
  const btn = $("#fm-upload", root);
  btn.disabled = true;
  try {
    const fm = await api.uploadFlowmap(form);
    pendingFile = null;
    $("#fm-name", root).value = "";
    $("#fm-file", root).value = "";
    $("#fm-file-name", root).textContent = `stored “${fm.name}” (${fm.n_dp} ΔP curves × ${fm.n_u} commands)`;
    selectedId = fm.id;
    await refreshList();
    document.dispatchEvent(new CustomEvent("pv:flowmaps-changed", { detail: fm }));
  } catch (err) {
    reportUploadError(err);
  } finally {
    btn.disabled = false;
  }
}

function reportUploadError(err) {
  if (!(err instanceof ApiError)) {
    showError(String(err));
    return;
  }
  const item = err.items[0];
  if (item && item.line != null) {
    showError(item.msg, item.loc?.includes("max_current_ma") ? "max_current_ma" : null, item.line, item.column);
  } else if (item) {
    const field = (item.loc || []).at(-1);
    showError(item.msg, field === "max_current_ma" || field === "name" ? field : null);
  } else {
    showError(`${err.status === 413 ? "File too large: " : ""}${err.message}`);
  }
}

function clearError() {
  const box = $("#fm-error", root);
  box.hidden = true;
  box.replaceChildren();
  root.querySelectorAll(".field-error").forEach((e) => {
    e.textContent = "";
  });
}

function showError(msg, field = null, line = null, column = null) {
  if (field) {
    const slot = root.querySelector(`.field-error[data-for="${field}"]`);
    if (slot) {
      slot.textContent = msg;
      return;
    }
  }
  const box = $("#fm-error", root);
  box.hidden = false;
  const head = document.createElement("div");
  head.className = "error-head";
  head.innerHTML =
    line != null
      ? `<span class="badge bad">line ${line}${column ? `, column ${escapeHtml(column)}` : ""}</span> ${escapeHtml(msg)}`
      : escapeHtml(msg);
  box.append(head);
  if (line != null && lastFileText) {
    const lines = lastFileText.split(/\r?\n/);
    const pre = document.createElement("pre");
    pre.className = "csv-excerpt";
    for (let i = Math.max(1, line - 2); i <= Math.min(lines.length, line + 1); i++) {
      const row = document.createElement("div");
      row.className = i === line ? "bad-line" : "";
      row.textContent = `${String(i).padStart(4)} | ${lines[i - 1]}`;
      pre.append(row);
    }
    box.append(pre);
  }
}

export async function refreshList() {
  const list = await api.flowmaps();
  const tbody = $("#fm-list tbody", root);
  tbody.replaceChildren();
  for (const fm of list) {
    const tr = document.createElement("tr");
    tr.dataset.id = fm.id;
    if (fm.id === selectedId) tr.classList.add("selected");
    tr.innerHTML = `
      <td><a href="#" class="fm-plot">${escapeHtml(fm.name)}</a><div class="muted small">${fm.id}</div></td>
      <td>${fm.source}</td>
      <td>${fm.n_dp} × ${fm.n_u}</td>
      <td>${fm.warnings.length ? `<span class="badge warn" title="${escapeHtml(fm.warnings.join("\n"))}">${fm.warnings.length}</span>` : "–"}</td>
      <td class="actions">
        <a class="btn small" href="${api.flowmapCsvUrl(fm.id)}" download>CSV</a>
        <button class="btn small danger fm-delete">Delete</button>
      </td>`;
    tr.querySelector(".fm-plot").addEventListener("click", (e) => {
      e.preventDefault();
      selectMap(fm.id);
    });
    tr.querySelector(".fm-delete").addEventListener("click", () => deleteMap(fm));
    tbody.append(tr);
  }
  $("#fm-count", root).textContent = `${list.length} stored`;
  if (!list.some((f) => f.id === selectedId)) selectedId = list[0]?.id ?? null;
  if (selectedId) await selectMap(selectedId);
  else $("#fm-plot", root).replaceChildren();
  return list;
}

async function deleteMap(fm) {
  if (!confirm(`Delete flow map “${fm.name}”?`)) return;
  try {
    await api.deleteFlowmap(fm.id);
    if (selectedId === fm.id) selectedId = null;
    await refreshList();
    document.dispatchEvent(new CustomEvent("pv:flowmaps-changed"));
  } catch (err) {
    clearError();
    showError(err.message);
  }
}

async function selectMap(id) {
  selectedId = id;
  root.querySelectorAll("#fm-list tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.id === id));
  const fm = await api.flowmap(id);
  drawFamily(fm);
  describe(fm);
}

function drawFamily(fm) {
  const g = fm.grid;
  const curves = g.dp_bar.map((dp, i) => ({ x: g.command_pct, y: g.q_lpm[i] }));
  // cracking points: the last zero-flow command of each curve, on the command axis
  const crack = { x: [...new Set(g.cracking_pct)], y: [] };
  crack.y = crack.x.map(() => 0);
  const data = alignXY([...curves, crack]);
  const series = g.dp_bar.map((dp, i) => ({
    label: `ΔP ${fmt(dp, 4)} bar`,
    stroke: PALETTE[i % PALETTE.length],
    width: 2,
    spanGaps: true,
  }));
  series.push({ label: "cracking point", ...pointsOnly("#000", 10) });
  familyPlot?.destroy();
  familyPlot = makePlot($("#fm-plot", root), {
    key: "flowmap.family",
    title: `${fm.name}: flow vs command per pressure drop`,
    xLabel: "command (%)",
    yLabel: "Q (L/min)",
    series,
    data,
    height: 380,
  });
  familyPlot.u.axes[0].label = "command (%)";
}

function describe(fm) {
  const g = fm.grid;
  const info = $("#fm-info", root);
  const rows = g.dp_bar
    .map((dp, i) => `<tr><td>${fmt(dp, 4)}</td><td>${fmt(g.cracking_pct[i], 3)}</td><td>${fmt(Math.max(...g.q_lpm[i]), 4)}</td></tr>`)
    .join("");
  info.innerHTML = `
    <div class="kv"><span>id</span><code>${fm.id}</code></div>
    <div class="kv"><span>SHA-256</span><code>${fm.sha256.slice(0, 16)}…</code></div>
    <div class="kv"><span>source</span>${fm.source}${fm.max_current_ma ? ` · ${fmt(fm.max_current_ma)} mA full scale` : ""}</div>
    ${fm.comments.length ? `<div class="comments">${fm.comments.map((c) => `<div># ${escapeHtml(c)}</div>`).join("")}</div>` : ""}
    ${fm.warnings.map((w) => `<div class="warning">⚠ ${escapeHtml(w)}</div>`).join("")}
    <table class="compact"><thead><tr><th>ΔP (bar)</th><th>cracking (%)</th><th>Q at 100 % (L/min)</th></tr></thead><tbody>${rows}</tbody></table>`;
}
