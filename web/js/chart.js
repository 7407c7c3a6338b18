// Flow maps panel, "from a chart": a datasheet page (a PDF, vector or scanned, or a PNG/JPEG)
// rendered by the server (POST /api/flowmaps/chart/render, so the browser needs no PDF library),
// two reference points per axis clicked on it and their values typed (linear or log axes), each
// curve clicked and the value it is held at typed. "Read the curves" asks for a dry run of
// POST /api/flowmaps/chart and draws the points read over the page and the map they make beside
// it; "Store the map" stores it. A refusal is drawn on the page: the curve, and the region (the
// columns) at fault. Every position can be typed too, and the page takes the keyboard: the arrow
// keys move a cross (Shift: ten times farther), Enter places the point being picked, Escape stops.
// Positions are page units, as the API has them: PDF points or image pixels from the top-left.
import { ApiError, auth, upload } from "./api.js";
import { fmt } from "./labels.js";
import { PALETTE } from "./plots.js";

const SVG = "http://www.w3.org/2000/svg";
const $ = (sel, root = document) => root.querySelector(sel);

const UNITS = {
  command: [["pct", "%"], ["ma", "mA"]],
  dp: [["bar", "bar"], ["psi", "psi"], ["mpa", "MPa"]],
  flow: [["lpm", "L/min"], ["gpm", "gpm"]],
};
const REF_NAMES = { x0: "x₁", x1: "x₂", y0: "y₁", y1: "y₂" };

let root;
let hooks;
let maxBytes = null;
const st = {
  file: null,
  page: null, // {url, width, height, unit, scale, count, type, naturalWidth}
  refs: { x0: null, x1: null, y0: null, y1: null }, // page positions [x, y]
  curves: [], // {at: [x, y] | null}
  armed: null, // "x0" … "y1", or "c<i>"
  cursor: null, // the keyboard's cross, page units
  preview: null, // the dry run's answer
  stored: null, // the preview last stored
  errors: [], // the 422 items of the last refusal
};

/** Wire the chart section of the Flow maps tab; hooks: drawFamily(fm, el, key), onStored(fm). */
export function initChart(el, h) {
  root = el;
  hooks = h;
  $("#fm-chart-file", root).addEventListener("change", (e) => {
    const f = e.target.files?.[0];
    if (f) chooseFile(f);
  });
  $("#fm-chart-show", root).addEventListener("click", () => showPage());
  $("#fm-chart-close", root).addEventListener("click", () => {
    $("#fm-chart", root).hidden = true;
  });
  $("#fm-chart-add", root).addEventListener("click", () => addCurve(true));
  $("#fm-chart-read", root).addEventListener("click", () => send(true));
  $("#fm-chart-store", root).addEventListener("click", () => send(false));
  for (const axis of ["x", "y"]) {
    const box = $(`#fm-chart-${axis}`, root);
    box.querySelectorAll("select, input").forEach((input) => input.addEventListener("change", () => {
      if (input.dataset.k === "quantity") fillUnits(axis);
      axisChanged();
    }));
    fillUnits(axis);
    buildRefRows(axis);
  }
  $("#fm-chart-held-unit", root).addEventListener("change", axisChanged);
  $("#fm-chart-ma", root).addEventListener("change", stale);
  $("#fm-chart-cracking", root).addEventListener("change", stale);
  $("#fm-chart-mode", root).addEventListener("change", stale);
  const stage = $("#fm-chart-stage", root);
  stage.addEventListener("click", (e) => placeAt(pagePoint(e)));
  stage.addEventListener("keydown", onKey);
  stage.addEventListener("mousemove", (e) => {
    if (st.armed) showHint(`${armedName()}: ${positionText(pagePoint(e))}`);
  });
  $("#fm-chart-img", root).addEventListener("load", () => {
    st.page.naturalWidth = $("#fm-chart-img", root).naturalWidth;
    draw();
  });
  addCurve(false);
  axisChanged();
}

/** The server's limit on chart files, for a refusal before sending (GET /api/health). */
export function setChartLimit(bytes) {
  maxBytes = bytes || null;
}

// -- the page ------------------------------------------------------------------------------------

function chooseFile(file) {
  st.file = file;
  $("#fm-chart-pagenum", root).value = "1";
  const name = $("#fm-chart-name", root);
  if (!name.value.trim() || name.dataset.auto === "1") {
    name.value = file.name.replace(/\.[^.]+$/, "");
    name.dataset.auto = "1";
  }
  showPage();
}

async function showPage() {
  clearError();
  if (!st.file) {
    showError([{ msg: "Choose a chart file (PDF, PNG or JPEG) first." }]);
    $("#fm-chart", root).hidden = false;
    return;
  }
  if (maxBytes != null && st.file.size > maxBytes) {
    $("#fm-chart", root).hidden = false;
    showError([{ msg: `the file is ${st.file.size} bytes, more than the limit of ${maxBytes} bytes` }]);
    return;
  }
  const page = Math.max(1, parseInt($("#fm-chart-pagenum", root).value, 10) || 1);
  const form = new FormData();
  form.append("file", st.file, st.file.name);
  form.append("page", String(page));
  const btn = $("#fm-chart-show", root);
  btn.disabled = true;
  showHint("rendering the page…");
  $("#fm-chart", root).hidden = false;
  try {
    const resp = await fetch("/api/flowmaps/chart/render", { method: "POST", body: form, headers: auth.headers() });
    if (!resp.ok) {
      const body = (resp.headers.get("content-type") || "").includes("json") ? await resp.json() : { detail: await resp.text() };
      throw new ApiError(resp.status, body.detail);
    }
    const blob = await resp.blob();
    if (st.page?.url) URL.revokeObjectURL(st.page.url);
    const h = (k) => resp.headers.get(k);
    st.page = {
      url: URL.createObjectURL(blob),
      number: page,
      width: Number(h("x-page-width")),
      height: Number(h("x-page-height")),
      unit: h("x-page-unit"),
      scale: Number(h("x-page-scale")),
      count: Number(h("x-page-count")),
      type: h("x-file-type"),
      naturalWidth: 0,
    };
    st.refs = { x0: null, x1: null, y0: null, y1: null };
    st.curves.forEach((c) => {
      c.at = null;
    });
    st.cursor = null;
    stale();
    for (const axis of ["x", "y"]) buildRefRows(axis);
    buildCurveRows();
    $("#fm-chart-pagenum", root).max = String(st.page.count);
    const unit = st.page.unit === "pt" ? "PDF points" : "pixels";
    $("#fm-chart-what", root).textContent =
      `${st.file.name}: page ${page} of ${st.page.count} (${st.page.type.toUpperCase()}, ${fmt(st.page.width, 4)} × ${fmt(st.page.height, 4)} ${unit})`;
    $("#fm-chart-img", root).src = st.page.url;
    showHint("Pick x₁ and click the chart where the x axis reads a value you know; then x₂, y₁ and y₂.");
  } catch (err) {
    showHint("");
    showError(err instanceof ApiError && err.items.length ? err.items : [{ msg: err.message || String(err) }]);
  } finally {
    btn.disabled = false;
  }
}

/** Page position of a mouse event on the stage. */
function pagePoint(e) {
  const img = $("#fm-chart-img", root);
  const r = img.getBoundingClientRect();
  const k = perDisplayPx();
  return [(e.clientX - r.left) * k, (e.clientY - r.top) * k];
}

/** Page units per displayed pixel. */
function perDisplayPx() {
  const img = $("#fm-chart-img", root);
  const shown = img.getBoundingClientRect().width || 1;
  return (img.naturalWidth || shown) / shown / (st.page?.scale || 1);
}

function positionText(p) {
  return `(${fmt(p[0], 5)}, ${fmt(p[1], 5)})`;
}

// -- picking -------------------------------------------------------------------------------------

function armedName() {
  if (!st.armed) return "";
  return st.armed.startsWith("c") ? `curve ${Number(st.armed.slice(1)) + 1}` : REF_NAMES[st.armed];
}

function arm(key) {
  st.armed = st.armed === key ? null : key;
  root.querySelectorAll("#fm-chart .pick").forEach((b) => {
    b.setAttribute("aria-pressed", String(b.dataset.key === st.armed));
  });
  if (st.armed) {
    showHint(`${armedName()}: click it on the chart, or move the cross with the arrow keys and press Enter.`);
    if (!st.cursor && st.page) st.cursor = [st.page.width / 2, st.page.height / 2];
    $("#fm-chart-stage", root).focus({ preventScroll: true });
  } else {
    showHint("");
  }
  draw();
}

function placeAt(p) {
  if (!st.armed || !st.page) return;
  const key = st.armed;
  setPoint(key, p);
  st.armed = null;
  root.querySelectorAll("#fm-chart .pick").forEach((b) => b.setAttribute("aria-pressed", "false"));
  showHint(`${key.startsWith("c") ? `curve ${Number(key.slice(1)) + 1}` : REF_NAMES[key]} at ${positionText(p)}: type its value.`);
  const row = rowOf(key);
  row?.querySelector("input.val")?.focus();
}

function setPoint(key, p) {
  if (key.startsWith("c")) st.curves[Number(key.slice(1))].at = p;
  else st.refs[key] = p;
  const row = rowOf(key);
  if (row) {
    row.querySelector("input.at-x").value = p ? fmt(p[0], 6) : "";
    row.querySelector("input.at-y").value = p ? fmt(p[1], 6) : "";
  }
  stale();
  draw();
}

function rowOf(key) {
  return root.querySelector(`#fm-chart tr[data-key="${key}"]`);
}

function onKey(e) {
  if (!st.page) return;
  const moves = { ArrowLeft: [-1, 0], ArrowRight: [1, 0], ArrowUp: [0, -1], ArrowDown: [0, 1] };
  if (moves[e.key]) {
    e.preventDefault();
    const step = perDisplayPx() * (e.shiftKey ? 10 : 1);
    const c = st.cursor || [st.page.width / 2, st.page.height / 2];
    st.cursor = [
      Math.min(st.page.width, Math.max(0, c[0] + moves[e.key][0] * step)),
      Math.min(st.page.height, Math.max(0, c[1] + moves[e.key][1] * step)),
    ];
    showHint(`${st.armed ? `${armedName()}: ` : "cross at "}${positionText(st.cursor)}`);
    draw();
  } else if ((e.key === "Enter" || e.key === " ") && st.armed && st.cursor) {
    e.preventDefault();
    placeAt(st.cursor);
  } else if (e.key === "Escape" && st.armed) {
    arm(st.armed);
  }
}

// -- the controls --------------------------------------------------------------------------------

function axisSpec(axis) {
  const box = $(`#fm-chart-${axis}`, root);
  const v = (k) => box.querySelector(`[data-k="${k}"]`)?.value;
  return { quantity: axis === "y" ? "flow" : v("quantity"), unit: v("unit"), scale: v("scale") };
}

function fillUnits(axis) {
  const box = $(`#fm-chart-${axis}`, root);
  const quantity = axis === "y" ? "flow" : box.querySelector('[data-k="quantity"]').value;
  const sel = box.querySelector('[data-k="unit"]');
  const was = sel.value;
  sel.replaceChildren(...UNITS[quantity].map(([value, label]) => new Option(label, value)));
  if (UNITS[quantity].some(([value]) => value === was)) sel.value = was;
  if (axis === "x") {
    const held = $("#fm-chart-held-unit", root);
    const other = quantity === "command" ? "dp" : "command";
    const before = held.value;
    held.replaceChildren(...UNITS[other].map(([value, label]) => new Option(label, value)));
    if (UNITS[other].some(([value]) => value === before)) held.value = before;
  }
}

function unitLabel(quantity, unit) {
  return (UNITS[quantity].find(([v]) => v === unit) || [unit, unit])[1];
}

function axisChanged() {
  const x = axisSpec("x");
  const heldUnit = $("#fm-chart-held-unit", root).value;
  const other = x.quantity === "command" ? "dp" : "command";
  $("#fm-chart-held", root).textContent =
    other === "dp" ? "Each curve is held at a pressure drop Δp" : "Each curve is held at a command";
  const needsMa = x.unit === "ma" || (other === "command" && heldUnit === "ma");
  $("#fm-chart-ma", root).closest(".field").hidden = !needsMa;
  // flow against Δp: the command at and below which the valve is closed, if the chart says
  $("#fm-chart-cracking", root).closest(".field").hidden = other !== "command";
  for (const axis of ["x", "y"]) {
    const a = axisSpec(axis);
    $(`#fm-chart-${axis} th.val-head`, root).textContent = `value (${unitLabel(a.quantity, a.unit)})`;
  }
  $("#fm-chart-curves th.val-head", root).textContent =
    `${other === "dp" ? "Δp" : "command"} (${unitLabel(other, heldUnit)})`;
  stale();
  draw();
}

function coordInputs(tr, key, label) {
  for (const [cls, i] of [["at-x", 0], ["at-y", 1]]) {
    const input = tr.querySelector(`input.${cls}`);
    input.setAttribute("aria-label", `${label}: page ${i ? "y" : "x"}`);
    input.addEventListener("change", () => {
      const other = tr.querySelector(`input.${i ? "at-x" : "at-y"}`).value;
      const a = parseFloat(input.value);
      const b = parseFloat(other);
      if (Number.isFinite(a) && Number.isFinite(b)) setPoint(key, i ? [b, a] : [a, b]);
      else if (!input.value.trim()) setPoint(key, null);
    });
  }
}

function rowHtml() {
  return `<th scope="row"></th><td><button class="btn small pick" type="button" aria-pressed="false">Pick</button></td>
    <td><input class="at-x num" inputmode="decimal" size="6"></td><td><input class="at-y num" inputmode="decimal" size="6"></td>
    <td><input class="val num" inputmode="decimal" size="7"></td>`;
}

function buildRefRows(axis) {
  const tbody = $(`#fm-chart-${axis} tbody`, root);
  const kept = [0, 1].map((i) => tbody.querySelector(`tr[data-key="${axis}${i}"] input.val`)?.value ?? "");
  tbody.replaceChildren();
  for (const i of [0, 1]) {
    const key = `${axis}${i}`;
    const tr = document.createElement("tr");
    tr.dataset.key = key;
    tr.innerHTML = rowHtml();
    tr.querySelector("th").textContent = REF_NAMES[key];
    const pick = tr.querySelector(".pick");
    pick.dataset.key = key;
    pick.setAttribute("aria-label", `pick ${REF_NAMES[key]} on the chart`);
    pick.addEventListener("click", () => arm(key));
    coordInputs(tr, key, REF_NAMES[key]);
    const val = tr.querySelector("input.val");
    val.value = kept[i];
    val.setAttribute("aria-label", `${REF_NAMES[key]}: value on the ${axis} axis`);
    val.addEventListener("change", stale);
    const p = st.refs[key];
    if (p) {
      tr.querySelector("input.at-x").value = fmt(p[0], 6);
      tr.querySelector("input.at-y").value = fmt(p[1], 6);
    }
    tbody.append(tr);
  }
}

function addCurve(armIt) {
  st.curves.push({ at: null });
  buildCurveRows();
  if (armIt) arm(`c${st.curves.length - 1}`);
}

function buildCurveRows() {
  const tbody = $("#fm-chart-curves tbody", root);
  const kept = [...tbody.querySelectorAll("tr")].map((tr) => tr.querySelector("input.val").value);
  tbody.replaceChildren();
  st.curves.forEach((c, i) => {
    const key = `c${i}`;
    const tr = document.createElement("tr");
    tr.dataset.key = key;
    tr.innerHTML = `${rowHtml()}<td><button class="btn small danger remove" type="button">Remove</button></td>`;
    const th = tr.querySelector("th");
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = curveColour(i);
    th.append(sw, document.createTextNode(String(i + 1)));
    const pick = tr.querySelector(".pick");
    pick.dataset.key = key;
    pick.setAttribute("aria-label", `pick curve ${i + 1} on the chart`);
    pick.addEventListener("click", () => arm(key));
    coordInputs(tr, key, `curve ${i + 1}`);
    const val = tr.querySelector("input.val");
    val.value = kept[i] ?? "";
    val.setAttribute("aria-label", `curve ${i + 1}: held at`);
    val.addEventListener("change", stale);
    const remove = tr.querySelector(".remove");
    remove.setAttribute("aria-label", `remove curve ${i + 1}`);
    remove.addEventListener("click", () => {
      const values = [...tbody.querySelectorAll("input.val")].map((x) => x.value);
      values.splice(i, 1);
      st.curves.splice(i, 1);
      tbody.querySelectorAll("input.val").forEach((x, j) => {
        x.value = values[j] ?? "";
      });
      buildCurveRows();
      stale();
      draw();
    });
    if (c.at) {
      tr.querySelector("input.at-x").value = fmt(c.at[0], 6);
      tr.querySelector("input.at-y").value = fmt(c.at[1], 6);
    }
    tbody.append(tr);
  });
}

/** The colour a curve was read in (after a reading), else the palette's. */
function curveColour(i) {
  const read = st.preview?.provenance?.curves?.find((c) => c.index === i)?.color;
  return /^#[0-9a-f]{6}$/i.test(read || "") ? read : PALETTE[i % PALETTE.length];
}

function stale() {
  if (st.preview) {
    st.preview = null;
    $("#fm-chart-notes", root).replaceChildren();
  }
  $("#fm-chart-store", root).disabled = true;
}

// -- the request ---------------------------------------------------------------------------------

function number(input) {
  const v = parseFloat(String(input?.value ?? "").replace(",", "."));
  return Number.isFinite(v) ? v : null;
}

/** The chart spec of the controls, or the list of what is missing (as 422-like items). */
function buildSpec() {
  const missing = [];
  const ma = number($("#fm-chart-ma", root));
  const axes = {};
  for (const axis of ["x", "y"]) {
    const a = axisSpec(axis);
    const ref = [0, 1].map((i) => {
      const key = `${axis}${i}`;
      const value = number(rowOf(key).querySelector("input.val"));
      if (!st.refs[key]) missing.push({ msg: `pick ${REF_NAMES[key]} on the chart`, key });
      else if (value == null) missing.push({ msg: `type the value of ${REF_NAMES[key]}`, key });
      return { at: st.refs[key], value };
    });
    axes[axis] = { ...a, ref };
    if (a.unit === "ma") axes[axis].max_current_ma = ma;
  }
  const other = axes.x.quantity === "command" ? "dp" : "command";
  const heldUnit = $("#fm-chart-held-unit", root).value;
  const curves = [];
  st.curves.forEach((c, i) => {
    const value = number(rowOf(`c${i}`).querySelector("input.val"));
    if (!c.at) missing.push({ msg: `pick curve ${i + 1} on the chart`, key: `c${i}`, curve: i });
    else if (value == null) missing.push({ msg: `type what curve ${i + 1} is held at`, key: `c${i}`, curve: i });
    curves.push({ fixed: { quantity: other, value, unit: heldUnit }, pick: { point: c.at } });
  });
  if (!st.curves.length) missing.push({ msg: "add a curve and pick it on the chart" });
  if ((axes.x.unit === "ma" || heldUnit === "ma") && ma == null) {
    missing.push({ msg: "type the full-scale coil current (mA)", key: "ma" });
  }
  const spec = { page: st.page?.number ?? 1, x: axes.x, y: axes.y, curves, mode: $("#fm-chart-mode", root).value };
  if (other === "command" && heldUnit === "ma") spec.max_current_ma = ma;
  const cracking = number($("#fm-chart-cracking", root));
  if (other === "command" && cracking != null) spec.cracking = { quantity: "command", value: cracking, unit: heldUnit };
  return { spec, missing };
}

async function send(dryRun) {
  clearError();
  if (!st.file || !st.page) {
    showError([{ msg: "Show a chart page first." }]);
    return;
  }
  const { spec, missing } = buildSpec();
  if (missing.length) {
    showError(missing);
    return;
  }
  const form = new FormData();
  form.append("file", st.file, st.file.name);
  form.append("spec", JSON.stringify(spec));
  const name = $("#fm-chart-name", root).value.trim();
  if (name) form.append("name", name);
  if (dryRun) form.append("dry_run", "true");
  const btn = $(dryRun ? "#fm-chart-read" : "#fm-chart-store", root);
  btn.disabled = true;
  showHint(dryRun ? "reading the curves…" : "storing…");
  try {
    const out = await upload("/api/flowmaps/chart", form);
    if (dryRun) {
      st.preview = out;
      showHint(`read ${out.provenance.curves.length} curve(s) as ${out.provenance.mode}: ${out.n_dp} curves × ${out.n_u} commands. Check them, then store the map.`);
      hooks.drawFamily?.(out, $("#fm-chart-plot", root), "flowmap.chart");
      showNotes(out.warnings);
      buildCurveRows();
      $("#fm-chart-store", root).disabled = false;
    } else {
      showHint(`stored “${out.name}” (${out.n_dp} curves × ${out.n_u} commands)`);
      st.stored = st.preview;
      await hooks.onStored?.(out);
    }
    draw();
  } catch (err) {
    showHint("");
    if (err instanceof ApiError && err.status === 409 && err.body?.existing) {
      const box = $("#fm-chart-error", root);
      box.hidden = false;
      box.classList.add("exists");
      const head = document.createElement("div");
      head.className = "error-head";
      head.textContent = `${err.message}. Nothing new was stored.`;
      const show = document.createElement("button");
      show.className = "btn small";
      show.textContent = `Show “${err.body.existing.name}”`;
      show.addEventListener("click", () => hooks.onShow?.(err.body.existing.id));
      box.append(head, show);
    } else if (err instanceof ApiError && err.items.length) {
      showError(err.items);
    } else {
      showError([{ msg: err.message || String(err) }]);
    }
  } finally {
    $("#fm-chart-read", root).disabled = false;
    $("#fm-chart-store", root).disabled = !st.preview || st.stored === st.preview;
  }
}

// -- messages ------------------------------------------------------------------------------------

function showHint(text) {
  $("#fm-chart-hint", root).textContent = text;
}

function clearError() {
  st.errors = [];
  const box = $("#fm-chart-error", root);
  box.hidden = true;
  box.classList.remove("exists");
  box.replaceChildren();
  root.querySelectorAll("#fm-chart input.invalid").forEach((i) => i.classList.remove("invalid"));
  draw();
}

/** Which control a refusal names: a reference ("x1"), a curve ("c2"), or none. */
function keyOf(item) {
  if (item.key) return item.key;
  const f = item.field || (item.loc || []).join(".");
  const ref = /spec\.([xy])\.ref\[(\d)\]/.exec(f) || /spec,([xy]),ref,(\d)/.exec(f);
  if (ref) return `${ref[1]}${ref[2]}`;
  if (Number.isInteger(item.curve)) return `c${item.curve}`;
  const c = /spec\.curves\[(\d+)\]/.exec(f);
  return c ? `c${c[1]}` : null;
}

function showError(items) {
  st.errors = items;
  const box = $("#fm-chart-error", root);
  box.hidden = false;
  for (const item of items) {
    const key = keyOf(item);
    const head = document.createElement("div");
    head.className = "error-head";
    if (key) {
      const badge = document.createElement("span");
      badge.className = "badge bad";
      badge.textContent = key.startsWith("c") ? `curve ${Number(key.slice(1)) + 1}` : REF_NAMES[key] || key;
      head.append(badge, document.createTextNode(" "));
      const row = rowOf(key);
      const wrong = /value|held|type/.test(item.msg) || /\.value$/.test(item.field || "") ? "input.val" : "input.at-x";
      row?.querySelector(wrong)?.classList.add("invalid");
    } else if (/max_current_ma$/.test(item.field || "") || item.key === "ma") {
      $("#fm-chart-ma", root).classList.add("invalid");
    } else if (/^spec\.cracking/.test(item.field || "")) {
      $("#fm-chart-cracking", root).classList.add("invalid");
    }
    head.append(document.createTextNode(item.msg));
    box.append(head);
  }
  draw();
}

function showNotes(warnings) {
  const box = $("#fm-chart-notes", root);
  box.replaceChildren(
    ...warnings.map((w) => {
      const div = document.createElement("div");
      div.className = "warning";
      div.textContent = `⚠ ${w}`;
      return div;
    }),
  );
}

// -- the overlay ---------------------------------------------------------------------------------

function svgEl(tag, attrs, text) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  if (text != null) el.textContent = text;
  return el;
}

/** Redraw what lies over the page: references, picks, the cross, the points read, refusals. */
function draw() {
  const svg = $("#fm-chart-overlay", root);
  if (!st.page || !svg) return;
  const img = $("#fm-chart-img", root);
  const w = (img.naturalWidth || st.page.width * st.page.scale) / st.page.scale;
  const h = (img.naturalHeight || st.page.height * st.page.scale) / st.page.scale;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.setAttribute("preserveAspectRatio", "none");
  svg.replaceChildren();
  const px = perDisplayPx(); // page units per screen pixel: marks keep their size on screen
  const bad = new Set(st.errors.map(keyOf).filter(Boolean));
  // the points read, per curve, in the colour traced
  for (const c of st.preview?.provenance?.curves || []) {
    const colour = curveColour(c.index);
    const pts = c.page_xy.map(([x, y]) => `${x},${y}`).join(" ");
    svg.append(svgEl("polyline", { points: pts, class: "read", stroke: colour, "stroke-width": 2 * px, fill: "none" }));
    if (c.page_xy.length <= 200) {
      for (const [x, y] of c.page_xy) svg.append(svgEl("circle", { cx: x, cy: y, r: 2.5 * px, class: "read-pt", fill: colour }));
    }
  }
  // the reference points
  for (const [key, p] of Object.entries(st.refs)) {
    if (!p) continue;
    const cls = `ref${bad.has(key) ? " bad" : ""}`;
    svg.append(svgEl("circle", { cx: p[0], cy: p[1], r: 5 * px, class: cls, "stroke-width": 2 * px }));
    svg.append(svgEl("text", { x: p[0] + 7 * px, y: p[1] - 7 * px, class: cls, "font-size": 13 * px }, REF_NAMES[key]));
  }
  // the curve picks
  st.curves.forEach((c, i) => {
    if (!c.at) return;
    const cls = `pick${bad.has(`c${i}`) ? " bad" : ""}`;
    svg.append(svgEl("rect", { x: c.at[0] - 4 * px, y: c.at[1] - 4 * px, width: 8 * px, height: 8 * px, class: cls, stroke: curveColour(i), "stroke-width": 2 * px }));
    svg.append(svgEl("text", { x: c.at[0] + 7 * px, y: c.at[1] + 14 * px, class: cls, "font-size": 13 * px }, String(i + 1)));
  });
  // refusals with a region of the page: drawn where they are, with what is wrong
  for (const item of st.errors) {
    if (!Array.isArray(item.region)) continue;
    const [x0, y0, x1, y1] = item.region.map(Number);
    svg.append(svgEl("rect", { x: x0, y: y0, width: Math.max(x1 - x0, 2 * px), height: Math.max(y1 - y0, 2 * px), class: "err-region", "stroke-width": 2 * px }));
    const key = keyOf(item);
    const label = `${key?.startsWith("c") ? `curve ${Number(key.slice(1)) + 1}: ` : ""}${item.msg}`;
    svg.append(svgEl("text", { x: x0, y: Math.max(y0 - 4 * px, 12 * px), class: "err-text", "font-size": 12 * px }, label.length > 140 ? `${label.slice(0, 137)}…` : label));
  }
  if (st.cursor && document.activeElement === $("#fm-chart-stage", root)) {
    const [x, y] = st.cursor;
    svg.append(svgEl("path", { d: `M${x - 10 * px},${y}H${x + 10 * px}M${x},${y - 10 * px}V${y + 10 * px}`, class: "cross", "stroke-width": 1.5 * px }));
  }
}

window.addEventListener("resize", () => draw());
document.addEventListener("focusin", () => draw());
