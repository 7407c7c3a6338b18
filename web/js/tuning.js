// Tuning panel: POST /api/tunings from the Run setup form's scenario, follow the cost history,
// list the tuned gains and rates by name in the units the Run setup shows them (js/gains.js;
// the SI value in each cell's title), apply them to the Run setup form, and offer the
// deployable parameter set (controller.json, controller.h) of a finished tuning.
import { post } from "./api.js";
import { cellRow, deployLinks, FINISHED, showError, waitFor } from "./calibration.js";
import { GAIN_FIELDS, labelOf, RATE_FIELDS, shownAs, siTitle } from "./gains.js";
import { fmtTick, makePlot, PALETTE, redrawer } from "./plots.js";
import { collect, fill, markCustom, pathParts } from "./runform.js";

const $ = (sel, root = document) => root.querySelector(sel);

let tuneRoot;
let tunePlot = null;
let lastTuning = null;

export function initTuning(el) {
  tuneRoot = el;
  $("#tn-start", el).addEventListener("click", startTuning);
  $("#tn-cancel", el).addEventListener("click", async () => {
    if (lastTuning) await post(`/api/tunings/${encodeURIComponent(lastTuning.id)}/cancel`).catch(() => {});
  });
  $("#tn-apply", el).addEventListener("click", applyGains);
}

function num(sel) {
  const v = $(sel, tuneRoot).value.trim();
  return v === "" ? undefined : Number(v);
}

async function startTuning() {
  const box = $("#tn-error", tuneRoot);
  showError(box, null);
  const scenario = collect();
  const body = {
    scenario,
    weights: { tracking: num("#tn-w-tracking") ?? 1, energy: num("#tn-w-energy") ?? 0.2, chatter: num("#tn-w-chatter") ?? 0.2 },
    max_evals: num("#tn-max-evals") ?? 40,
    max_factor: num("#tn-max-factor") ?? 4,
  };
  const valPayload = num("#tn-validate-payload");
  if (valPayload !== undefined) body.validate_on = { ...scenario, payload_kg: valPayload };
  try {
    const created = await post("/api/tunings", body);
    $("#tn-none", tuneRoot).hidden = true;
    $("#tn-detail", tuneRoot).hidden = false;
    initPlot();
    const draw = redrawer(() => drawTuning(lastTuning));
    const job = await waitFor(`/api/tunings/${created.id}`, (t) => {
      lastTuning = t;
      draw();
    }, 250);
    lastTuning = job;
    drawTuning(job);
  } catch (err) {
    showError(box, err);
  }
}

function initPlot() {
  tunePlot?.destroy();
  tunePlot = makePlot($("#tn-plot", tuneRoot), {
    key: "tune-history",
    fileName: () => `${lastTuning?.id || "tuning"}-cost`,
    title: "cost per evaluation",
    xLabel: "evaluation",
    yLabel: "cost",
    series: [
      { label: "cost", stroke: PALETTE[0], points: { show: true, size: 4 } },
      { label: "best", stroke: PALETTE[1], width: 2 },
    ],
    height: 240,
  });
}

function drawTuning(t) {
  if (!t) return;
  window.pv.tuning = t;
  const p = t.progress || {};
  $("#tn-title", tuneRoot).textContent =
    `${t.id} — ${t.status}, evaluation ${p.evaluation ?? 0} of ${p.n ?? "?"}` +
    (p.best_cost != null ? `, best cost ${fmtTick(p.best_cost)}` : "") +
    (t.error ? ` (${t.error})` : "");
  $("#tn-progress", tuneRoot).value = p.n ? (p.evaluation || 0) / p.n : 0;
  const hist = t.history || [];
  const best = [];
  hist.forEach((c, i) => best.push(i ? Math.min(best[i - 1], c) : c));
  tunePlot?.u.setData([hist.map((_, i) => i + 1), hist, best]);
  const summary = $("#tn-summary", tuneRoot);
  summary.replaceChildren();
  if (t.cost != null) {
    summary.append(cellRow(["this scenario", t.default_cost, t.cost, `${fmtTick(100 * t.improvement)} %`]));
    if (t.validation) {
      const v = t.validation;
      summary.append(cellRow(["validation scenario", v.cost_default, v.cost_tuned,
        v.improvement == null ? null : `${fmtTick(100 * v.improvement)} %`]));
    }
  }
  const gains = $("#tn-gains tbody", tuneRoot);
  gains.replaceChildren();
  if (t.gains) {
    const cfg = collect();
    const tuned = { gains: t.gains, adaptation: t.adaptation || {} };
    for (const f of [...GAIN_FIELDS, ...RATE_FIELDS]) {
      const parts = pathParts(f.path);
      const after = valueAt(tuned, parts);
      if (typeof after !== "number") continue;
      const before = valueAt(cfg, parts);
      const { scale } = shownAs(f.path);
      const tr = cellRow([labelOf(f.path), typeof before === "number" ? before * scale : null, after * scale]);
      tr.dataset.path = f.path;
      tr.children[0].title = f.path; // the run-config path, for the API
      tr.children[1].title = siTitle(f.path, before);
      tr.children[2].title = siTitle(f.path, after);
      gains.append(tr);
    }
  }
  const deploy = $("#tn-deploy", tuneRoot);
  deploy.hidden = t.status !== "done" || !t.gains;
  if (!deploy.hidden) deployLinks(deploy, `/api/tunings/${encodeURIComponent(t.id)}`, t.id, "tuning");
  $("#tn-apply", tuneRoot).disabled = !t.gains;
  $("#tn-cancel", tuneRoot).disabled = FINISHED.includes(t.status);
}

function valueAt(obj, parts) {
  return parts.reduce((o, k) => (o == null ? undefined : o[k]), obj);
}

function applyGains() {
  if (!lastTuning?.gains) return;
  const cfg = collect();
  cfg.gains = { ...(cfg.gains || {}), ...lastTuning.gains };
  cfg.adaptation = { ...(cfg.adaptation || {}), ...lastTuning.adaptation };
  fill(cfg);
  markCustom();
  $("#tn-status", tuneRoot).textContent = "gains applied to the Run setup form";
}
