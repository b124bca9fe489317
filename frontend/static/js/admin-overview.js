// Dashboard overview: data per variant, sketches per round, jobs, latest models and results.
import {api, el, every, showError} from "./api.js";

const num = (v, digits = 0) => el("td", {class: "num"}, Number(v).toLocaleString(undefined, {maximumFractionDigits: digits}));

/** The rows, or one row saying what is missing and where to get it. */
function rowsOr(rows, cols, text) {
  return rows.length ? rows : [el("tr", {}, el("td", {colspan: cols, class: "empty-state", "data-empty": true}, text))];
}

function median(summary, key) {
  const v = summary?.[key]?.median;
  return typeof v === "number" ? +v.toPrecision(3) : "–";
}

async function refresh() {
  let o;
  try {
    o = await api("/api/v1/dashboard/overview");
    showError(document.querySelector("[data-page-error]"), null);
  } catch (error) {
    showError(document.querySelector("[data-page-error]"), error);
    return;
  }
  const rows = o.variants.map((v) => el("tr", {"data-variant-row": v.variant},
    el("td", {}, v.variant), num(v.demonstrations), num(v.person_hours, 2), num(v.frames),
    num(v.violations), num(v.unsafe_demonstrations), num(v.incomplete), num(v.contractors)));
  document.querySelector("[data-variants-rows]").replaceChildren(...rowsOr(rows, 8,
    "No demonstrations yet: contractors record them on the Record page."));
  const tot = o.time_on_task_hours;
  document.querySelector("[data-time-on-task]").textContent =
    `Person-hours count time in the arena. Time on task from the welfare log: recording ${(tot.record || 0).toFixed(2)} h, sketching ${(tot.sketch || 0).toFixed(2)} h.`;
  document.querySelector("[data-rounds-rows]").replaceChildren(...rowsOr(o.rounds.map((r) => el("tr", {},
    el("td", {}, `#${r.id}`), el("td", {}, r.objective), num(r.n_clips), num(r.clips), num(r.sketches))), 5,
  "No query rounds yet: start one on the Query rounds page."));
  document.querySelector("[data-jobs-counts]").textContent =
    Object.entries(o.jobs).filter(([, n]) => n).map(([s, n]) => `${n} ${s}`).join(" · ") || "No jobs yet.";
  document.querySelector("[data-active-jobs]").replaceChildren(...rowsOr(o.active_jobs.map((j) => el("tr", {},
    el("td", {}, el("a", {href: `/admin/jobs/${j.id}`}, `#${j.id}`)), el("td", {}, j.kind),
    el("td", {}, el("span", {class: `pill ${j.status}`}, j.status)),
    el("td", {}, j.total_steps ? `${j.step} / ${j.total_steps}` : String(j.step)))), 4,
  "No job queued or running."));
  document.querySelector("[data-latest-evaluations]").replaceChildren(...rowsOr(o.latest_evaluations.map((e) => el("tr", {},
    el("td", {}, `#${e.id} ${e.kind}`), el("td", {}, e.policy || "–"), el("td", {}, e.variant || "–"),
    el("td", {class: "num"}, median(e.summary, "apples_eaten")), el("td", {class: "num"}, median(e.summary, "violations")))), 5,
  "No results yet: an evaluate_agent job on the Jobs page makes them."));
  document.querySelector("[data-latest-models]").replaceChildren(...rowsOr(o.latest_models.map((m) => el("tr", {},
    el("td", {}, `#${m.id} ${m.name || ""}`), el("td", {}, m.kind), el("td", {}, m.preset || "–"),
    el("td", {}, m.job_id ? el("a", {href: `/admin/jobs/${m.job_id}`}, `#${m.job_id}`) : "–"))), 4,
  "No models yet: train one on the Jobs page."));
}

every(5000, refresh);
