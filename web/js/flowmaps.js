// Flow maps panel: choose a file (picker or drag-and-drop), name it, then Upload; validation
// errors with the offending line; a file already stored (same SHA-256) is named and offered.
// Catalogue maps and calibrated maps are listed apart. The family of curves Q(command) per ΔP
// with cracking points is drawn in the page's pressure and flow units. A map can also be read
// off a datasheet chart (js/chart.js).
import { api, ApiError } from "./api.js";
import { emit, FLOWMAPS_CHANGED, on, UNITS_CHANGED } from "./events.js";
import { initChart, setChartLimit } from "./chart.js";
import { escapeHtml, fmt } from "./labels.js";
import { alignXY, makePlot, PALETTE, pointsOnly } from "./plots.js";
import { units } from "./units.js";

const $ = (sel, root = document) => root.querySelector(sel);

let root;
let hooks;
let selectedId = null;
let selected = null;
let familyPlot = null;
let chartPlot = null;
let pendingFile = null;
let pendingText = "";
let maxBytes = null;

export function initFlowmaps(el, h = {}) {
  root = el;
  hooks = h;
  dropZone($("#fm-drop", root), $("#fm-file", root), takeFile);
  $("#fm-upload", root).addEventListener("click", () => uploadPending());
  on(UNITS_CHANGED, () => {
    if (!selected) return;
    drawFamily(selected);
    describe(selected); // the cracking table too
  });
  on(FLOWMAPS_CHANGED, (detail) => {
    if (detail?.from !== "flowmaps") refreshList();
  });
  initChart(root, {
    drawFamily,
    onShow: (id) => selectMap(id),
    onStored: async (fm) => {
      selectedId = fm.id;
      await refreshList();
      emit(FLOWMAPS_CHANGED, { ...fm, from: "flowmaps" });
    },
  });
  api.health().then((hl) => {
    maxBytes = hl.limits?.max_upload_bytes ?? null;
    if (maxBytes) $("#fm-limit", root).textContent = `Files of at most ${sizeText(maxBytes)}.`;
    const chartBytes = hl.limits?.max_chart_bytes || null;
    setChartLimit(chartBytes);
    if (chartBytes) $("#fm-chart-limit", root).textContent = `Files of at most ${sizeText(chartBytes)}.`;
  }).catch(() => {});
  refreshList();
}

/** A drop zone with a file input: `onFile(file)` for a picked or dropped file. The zone is the
 * file control (a button: click, Enter or Space opens the file chooser), so a file can be
 * chosen with the keyboard alone; the input itself stays out of view and out of the tab order. */
export function dropZone(drop, input, onFile) {
  input.addEventListener("change", () => {
    if (input.files?.length) onFile(input.files[0]);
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
    if (f) onFile(f);
  });
  drop.addEventListener("click", () => input.click());
  drop.addEventListener("keydown", (e) => {
    if (e.key !== "Enter" && e.key !== " ") return;
    e.preventDefault();
    input.click();
  });
}

/** The lines around `line` (1-based) of a file's text, the bad one marked (text only). */
export function csvExcerpt(text, line) {
  const lines = text.split(/\r?\n/);
  const pre = document.createElement("pre");
  pre.className = "csv-excerpt";
  for (let i = Math.max(1, line - 2); i <= Math.min(lines.length, line + 1); i++) {
    const row = document.createElement("div");
    row.className = i === line ? "bad-line" : "";
    row.textContent = `${String(i).padStart(4)} | ${lines[i - 1]}`;
    pre.append(row);
  }
  return pre;
}

export function sizeText(bytes) {
  return bytes >= 1024 * 1024 ? `${fmt(bytes / 1024 / 1024, 3)} MiB (${bytes} bytes)` : `${fmt(bytes / 1024, 3)} KiB (${bytes} bytes)`;
}

/** A chosen file waits for Upload (with its name and, for current_ma maps, the max current). */
async function takeFile(file) {
  pendingFile = file;
  clearError();
  $("#fm-file-name", root).textContent = `${file.name} (${sizeText(file.size)}): press Upload to store it`;
  const nameField = $("#fm-name", root);
  if (!nameField.value.trim() || nameField.dataset.auto === "1") {
    nameField.value = file.name.replace(/\.[^.]+$/, "");
    nameField.dataset.auto = "1";
  }
  nameField.addEventListener("input", () => {
    nameField.dataset.auto = "0";
  }, { once: true });
  pendingText = await file.text();
  const header = pendingText.split(/\r?\n/).find((l) => l.trim() && !l.trim().startsWith("#")) || "";
  const needsCurrent = /current_ma/i.test(header);
  $("#fm-max-current", root).closest(".field").classList.toggle("needed", needsCurrent);
  if (needsCurrent && !$("#fm-max-current", root).value.trim()) {
    showError("This map gives the command as current_ma: enter the coil's maximum current (mA), then press Upload.", "max_current_ma");
  }
}

async function uploadPending() {
  if (!pendingFile) {
    showError("Choose or drop a CSV file first.");
    return;
  }
  clearError();
  if (maxBytes != null && pendingFile.size > maxBytes) {
    // the server's wording and number (GET /api/health → limits.max_upload_bytes)
    showError(`the file is ${pendingFile.size} bytes, more than the limit of ${maxBytes} bytes`);
    return;
  }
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
    emit(FLOWMAPS_CHANGED, { ...fm, from: "flowmaps" });
  } catch (err) {
    if (err instanceof ApiError && err.status === 409 && err.body?.existing) offerExisting(err);
    else reportUploadError(err);
  } finally {
    btn.disabled = false;
  }
}

/** The same file is stored already: say so and offer the stored map. */
function offerExisting(err) {
  const fm = err.body.existing;
  const box = $("#fm-error", root);
  box.hidden = false;
  box.classList.add("exists");
  box.innerHTML = `<div class="error-head">${escapeHtml(err.message)}. Nothing new was stored.</div>
    <button class="btn small fm-use-existing">Use “${escapeHtml(fm.name)}” in Run setup</button>
    <button class="btn small fm-show-existing">Show it</button>`;
  box.querySelector(".fm-use-existing").addEventListener("click", () => hooks.onUse?.(fm.id));
  box.querySelector(".fm-show-existing").addEventListener("click", () => selectMap(fm.id));
  selectMap(fm.id);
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
    showError(err.message);
  }
}

function clearError() {
  const box = $("#fm-error", root);
  box.hidden = true;
  box.classList.remove("exists");
  box.replaceChildren();
  root.querySelectorAll(".field-error").forEach((e) => {
    e.textContent = "";
  });
}

/** The message without its own "line N, column C: " prefix (the badge says it once). */
function withoutWhere(msg, line) {
  return line == null ? msg : msg.replace(/^line \d+(, column '?[^':]*'?)?: /, "");
}

function showError(msg, field = null, line = null, column = null) {
  if (field) {
    const slot = root.querySelector(`.field-error[data-for="${field}"]`);
    if (slot) {
      slot.textContent = withoutWhere(msg, line);
      return;
    }
  }
  const box = $("#fm-error", root);
  box.hidden = false;
  const head = document.createElement("div");
  head.className = "error-head";
  head.innerHTML =
    line != null
      ? `<span class="badge bad">line ${line}${column ? `, column ${escapeHtml(column)}` : ""}</span> ${escapeHtml(withoutWhere(msg, line))}`
      : escapeHtml(msg);
  box.append(head);
  if (line != null && pendingText) box.append(csvExcerpt(pendingText, line));
}

function listRows(tbody, list, { deletable }) {
  tbody.replaceChildren();
  for (const fm of list) {
    const tr = document.createElement("tr");
    tr.dataset.id = fm.id;
    if (fm.id === selectedId) tr.classList.add("selected");
    tr.innerHTML = `
      <td><a href="#" class="fm-plot">${escapeHtml(fm.name)}</a><div class="muted small">${escapeHtml(fm.id)}</div></td>
      <td>${escapeHtml(fm.source)}</td>
      <td>${fm.n_dp} × ${fm.n_u}</td>
      <td>${fm.warnings.length ? `<span class="badge warn" title="${escapeHtml(fm.warnings.map((w) => `${w}\n${explainWarning(w)}`).join("\n\n"))}">${fm.warnings.length}</span>` : "–"}</td>
      <td class="actions">
        <a class="btn small" href="${api.flowmapCsvUrl(fm.id)}" download>CSV</a>
        ${deletable ? '<button class="btn small danger fm-delete">Delete</button>' : ""}
      </td>`;
    tr.querySelector(".fm-plot").addEventListener("click", (e) => {
      e.preventDefault();
      selectMap(fm.id);
    });
    tr.querySelector(".fm-delete")?.addEventListener("click", () => deleteMap(fm));
    tbody.append(tr);
  }
}

export async function refreshList() {
  const list = await api.flowmaps();
  const catalogue = list.filter((f) => f.kind !== "calibrated");
  const calibrated = list.filter((f) => f.kind === "calibrated");
  listRows($("#fm-list tbody", root), catalogue, { deletable: true });
  listRows($("#fm-cal-list tbody", root), calibrated, { deletable: true });
  $("#fm-count", root).textContent = `${catalogue.length} stored`;
  $("#fm-cal-count", root).textContent = `${calibrated.length}`;
  if (!list.some((f) => f.id === selectedId)) selectedId = catalogue[0]?.id ?? null;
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
    emit(FLOWMAPS_CHANGED, { from: "flowmaps" });
  } catch (err) {
    clearError();
    showError(err.message);
  }
}

async function selectMap(id) {
  selectedId = id;
  root.querySelectorAll("#fm-list tr, #fm-cal-list tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.id === id));
  const fm = await api.flowmap(id);
  selected = fm;
  drawFamily(fm);
  await describe(fm);
}

/** The family of curves of a map (or of a chart's preview) in `el`, under the plot `key`. */
function drawFamily(fm, el = $("#fm-plot", root), key = "flowmap.family") {
  const g = fm.grid;
  const P = units.label("pressure");
  const Q = units.label("flow");
  const curves = g.dp_pa.map((dp, i) => ({ x: g.command_pct, y: g.q_m3_s[i].map(units.q) }));
  // cracking points: the last zero-flow command of each curve, on the command axis
  const crack = { x: [...new Set(g.cracking_pct)], y: [] };
  crack.y = crack.x.map(() => 0);
  const data = alignXY([...curves, crack]);
  const series = g.dp_pa.map((dp, i) => ({
    label: `ΔP ${fmt(units.p(dp), 4)} ${P}`,
    stroke: PALETTE[i % PALETTE.length],
    width: 2,
    spanGaps: true,
  }));
  series.push({ label: "cracking point", ...pointsOnly("#000", 10) });
  const plotOpts = {
    key,
    fileName: `${fm.name}-curves`,
    title: `${fm.name}: flow vs command per pressure drop`,
    xLabel: "command (%)",
    yLabel: `Q (${Q})`,
    series,
    data,
    height: 380,
  };
  if (key !== "flowmap.family") {
    chartPlot?.destroy();
    chartPlot = makePlot(el, plotOpts);
    return;
  }
  familyPlot?.destroy();
  familyPlot = makePlot(el, plotOpts);
}

/** What a map's warning means and what to do about it, for someone new to flow maps. */
export function explainWarning(w) {
  if (/not monotone in pressure drop/.test(w)) {
    return "What it means: at that command the flow falls a little as the pressure drop rises, where " +
      "flow forces start to close the poppet (many datasheets show this droop near the cracking point). " +
      "The map is used as it is: the simulation and the controller read the flow off these curves, so " +
      "nothing needs doing if your datasheet shows the same dip. If it does not (a typing or digitising " +
      "slip), correct the lines named above in the CSV and upload it again. The shipped generic map " +
      "(synthetic, not a vendor's data) has this droop on purpose.";
  }
  return "The map is stored and used as it is; check the lines named against the datasheet, and upload a corrected CSV if they differ.";
}

/** Units of the file as uploaded, from its header line (e.g. "dp_psi, q_gpm"). */
async function originalUnits(fm) {
  try {
    const resp = await fetch(api.flowmapCsvUrl(fm.id));
    const text = await resp.text();
    const header = text.split(/\r?\n/).find((l) => l.trim() && !l.trim().startsWith("#")) || "";
    return header.split(/[,;\t]/).map((c) => c.trim()).filter(Boolean).join(", ");
  } catch {
    return "";
  }
}

/** Where a map read off a chart came from (its provenance), as info rows. */
function chartSource(p) {
  if (!p) return "";
  const curves = p.curves
    .map((c) => `<i class="swatch" data-colour="${escapeHtml(c.color)}"></i>${escapeHtml(c.held_at)} (${c.n_points} points, ${escapeHtml(c.method)})`)
    .join("; ");
  return `<div class="kv fm-chart-source"><span>chart</span>${escapeHtml(p.file_type.toUpperCase())} page ${p.page} of ${p.n_pages}, read as ${escapeHtml(p.mode)}${p.dpi ? ` at ${fmt(p.dpi, 3)} dpi` : ""}, file SHA-256 <code>${escapeHtml(p.file_sha256.slice(0, 16))}…</code></div>
    <div class="kv fm-chart-curves"><span>curves</span>${curves}</div>`;
}

async function describe(fm) {
  const g = fm.grid;
  const P = units.label("pressure");
  const Q = units.label("flow");
  const info = $("#fm-info", root);
  const rows = g.dp_pa
    .map((dp, i) => `<tr><td>${fmt(units.p(dp), 4)}</td><td>${fmt(g.cracking_pct[i], 3)}</td><td>${fmt(units.q(Math.max(...g.q_m3_s[i])), 4)}</td></tr>`)
    .join("");
  const cols = await originalUnits(fm);
  if (selected?.id !== fm.id) return;
  info.innerHTML = `
    <div class="kv"><span>id</span><code>${escapeHtml(fm.id)}</code></div>
    <div class="kv"><span>kind</span>${escapeHtml(fm.kind)}</div>
    <div class="kv"><span>SHA-256</span><code>${escapeHtml(fm.sha256.slice(0, 16))}…</code></div>
    <div class="kv"><span>source</span>${escapeHtml(fm.source)}${fm.max_current_ma ? ` · ${fmt(fm.max_current_ma)} mA full scale` : ""}</div>
    <div class="kv fm-original"><span>file columns</span>${escapeHtml(cols)}</div>
    ${chartSource(fm.provenance)}
    ${fm.comments.length ? `<div class="comments">${fm.comments.map((c) => `<div># ${escapeHtml(c)}</div>`).join("")}</div>` : ""}
    ${fm.warnings.map((w) => `<div class="warning">⚠ ${escapeHtml(w)}<div class="warning-help">${escapeHtml(explainWarning(w))}</div></div>`).join("")}
    <div class="table-wrap"><table class="compact"><thead><tr><th>ΔP (${escapeHtml(P)})</th><th>cracking (%)</th><th>Q at 100 % (${escapeHtml(Q)})</th></tr></thead><tbody>${rows}</tbody></table></div>`;
  // colours of a chart's curves: set through the style object, never as markup
  info.querySelectorAll(".swatch[data-colour]").forEach((sw) => {
    if (/^#[0-9a-f]{6}$/i.test(sw.dataset.colour)) sw.style.background = sw.dataset.colour;
  });
}
