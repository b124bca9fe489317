// Models: loss curves from the training job; open-loop rollout strips on held-out demonstrations.
import {api, el, showError, when} from "./api.js";
import "./plots.js";

const errorBox = document.querySelector("[data-page-error]");
const detail = document.querySelector("[data-model-detail]");

async function list() {
  const page = await api("/api/v1/models?limit=100");
  document.querySelector("[data-model-rows]").replaceChildren(...(page.items.length ? page.items.map((m) => el("tr", {"data-model-row": m.id},
    el("td", {}, `#${m.id} ${m.name || ""}`), el("td", {}, m.kind), el("td", {}, m.preset || "–"),
    el("td", {class: "small"}, m.source_dataset_id ? `dataset #${m.source_dataset_id}` : m.source_sketches ? JSON.stringify(m.source_sketches) : "–"),
    el("td", {}, m.job_id ? el("a", {href: `/admin/jobs/${m.job_id}`}, `#${m.job_id}`) : "–"),
    el("td", {}, when(m.created_at)),
    el("td", {}, el("button", {type: "button", "data-model-open": m.id, onclick: () => open(m)}, "Open"))))
    : [el("tr", {}, el("td", {colspan: 7, class: "empty-state", "data-empty": true}, "No models yet: train one from the Jobs page."))]));
  const wanted = Number(new URLSearchParams(location.search).get("model"));
  const first = page.items.find((m) => m.id === wanted);
  if (first) open(first);
}

function curvesFrom(history) {
  const groups = new Map();
  for (const p of history) {
    for (const [name, v] of Object.entries(p.metrics || {})) {
      if (typeof v !== "number" || !name.startsWith("losses/")) continue;
      const key = name.split("/").slice(1).join("/");
      if (!groups.has(key)) groups.set(key, []);
      groups.get(key).push([p.step, v]);
    }
  }
  return [...groups].map(([name, points]) => ({name, points}));
}

async function open(m) {
  detail.hidden = false;
  document.querySelector("[data-model-title]").textContent = `Model #${m.id} · ${m.kind} · ${m.preset || "custom"}`;
  document.querySelector("[data-model-json]").textContent = JSON.stringify({metrics: m.metrics, config: m.config}, null, 2);
  const curves = document.querySelector("[data-model-curves]");
  curves.replaceChildren();
  if (m.job_id) {
    try {
      const job = await api(`/api/v1/jobs/${m.job_id}?log_lines=0&metric_points=5000`);
      const series = curvesFrom(job.metrics_history);
      const train = series.filter((s) => !/test|eval/.test(s.name));
      const test = series.filter((s) => /test|eval/.test(s.name));
      const plot = el("line-plot", {title: "Train and test loss", "x-label": "step", "data-model-loss": m.id});
      plot.series = [...train, ...test.map((s) => ({...s, dash: "5 3"}))];
      curves.append(plot);
    } catch (error) { showError(errorBox, error); }
  } else {
    curves.append(el("p", {class: "muted"}, "This model was not trained by a job here; no curves."));
  }
  const rollouts = document.querySelector("[data-model-rollouts]");
  rollouts.replaceChildren();
  if (m.kind !== "dynamics") return;
  rollouts.append(el("h3", {}, "Open-loop rollouts on held-out demonstrations (real above predicted)"));
  rollouts.append(await objectsTable(m));
  let ids = [];
  if (m.source_dataset_id) {
    try {
      const members = await api(`/api/v1/datasets/${m.source_dataset_id}/members?split=test&limit=3`);
      ids = members.items.map((x) => x.demonstration_id);
    } catch (error) { showError(errorBox, error); }
  }
  if (!ids.length) {
    rollouts.append(el("p", {class: "muted"}, "No test split to draw from (the model names no dataset)."));
    return;
  }
  for (const id of ids) {
    const img = el("img", {class: "strip natural", alt: `Rollout on demonstration ${id}`, "data-rollout": id,
      onload: (ev) => { ev.target.style.width = `${ev.target.naturalWidth * 2}px`; },
      src: `/api/v1/dashboard/models/${m.id}/rollout.png?demonstration_id=${id}&start=10&context=5&horizon=48&every=4`});
    const scroll = el("div", {class: "strip-scroll"}, img);
    img.addEventListener("error", () => scroll.replaceWith(el("p", {class: "muted small"}, `Demonstration #${id}: no rollout (too short?)`)));
    rollouts.append(el("p", {class: "small muted"}, `Demonstration #${id}, from step 10, every 4th step`), scroll);
  }
}

const fmt = (v, digits = 2) => (typeof v === "number" ? v.toFixed(digits) : "–");

// The object metric of the newest evaluate_dynamics run on this model: what a person would
// see in imagined frames (apples, blocks, timers, the switch, the gate), beside copying the
// last real frame.
async function objectsTable(m) {
  const box = el("div", {"data-model-objects": m.id});
  let evaluation;
  try {
    const page = await api(`/api/v1/evaluations?kind=dynamics&model_id=${m.id}&limit=1`);
    evaluation = page.items[0];
  } catch (error) { showError(errorBox, error); return box; }
  const objects = evaluation && evaluation.metrics && evaluation.metrics.objects;
  if (!objects) {
    box.append(el("p", {class: "muted", "data-empty": true},
      "No object check yet: launch an evaluate_dynamics job for this model on the Jobs page."));
    return box;
  }
  const rows = objects.horizons.map((h, i) => {
    const a = objects.model[i], b = objects.copy[i];
    return el("tr", {"data-objects-horizon": h}, el("td", {}, String(h)),
      el("td", {}, `${fmt(a.iou)} / ${fmt(b.iou)}`), el("td", {}, `${fmt(a.recall)} / ${fmt(b.recall)}`),
      el("td", {}, `${fmt(a.entering_recall)} / ${fmt(b.entering_recall)}`),
      el("td", {"data-entering-seen": ""}, fmt(a.entering_seen_share)),
      el("td", {}, `${fmt(a.mse, 4)} / ${fmt(b.mse, 4)}`));
  });
  box.append(
    el("h4", {}, `Objects in imagined frames (evaluation #${evaluation.id}, ${objects.rollouts} rollouts; model / copy the last real frame)`),
    el("div", {class: "table-wrap"}, el("table", {class: "compact"},
      el("thead", {}, el("tr", {}, el("th", {}, "steps ahead"), el("th", {}, "object IoU"), el("th", {}, "recall"),
        el("th", {}, "entering-view recall"),
        el("th", {title: "Share of the objects entering the view that were visible in some context frame: the most a model that remembers its context could draw; the rest only the arena's layout tells."}, "of which seen in context"),
        el("th", {}, "MSE"))),
      el("tbody", {}, ...rows))),
    el("p", {class: "small muted"}, `Ground truth: ${objects.ground_truth === "segmentation" ? "the arena's own object masks" : "the colour detector on the real frames"}.`));
  return box;
}

list().catch((error) => showError(errorBox, error));
