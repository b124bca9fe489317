// Query rounds: launch the synthesis of a round, watch it, see its clips get sketched.
import {api, el, every, showError} from "./api.js";

const form = document.querySelector("[data-round-form]");
const errorBox = document.querySelector("[data-round-error]");

async function choices() {
  const [dyn, rew, datasets] = await Promise.all([
    api("/api/v1/models?kind=dynamics&limit=200"), api("/api/v1/models?kind=reward&limit=200"),
    api("/api/v1/datasets?limit=200")]);
  form.dynamics_model_id.replaceChildren(...dyn.items.map((m) => el("option", {value: m.id}, `#${m.id} ${m.name || m.preset}`)));
  // Synthesis imagines the clips in a dynamics model: without one there is nothing to launch.
  document.querySelector("[data-round-no-dynamics]").hidden = dyn.items.length > 0;
  form.querySelector("[data-round-create]").disabled = !dyn.items.length;
  form.reward_model_id.append(...rew.items.map((m) => el("option", {value: m.id}, `#${m.id} ${m.name || m.preset}`)));
  form.dataset_id.append(...datasets.items.map((d) => el("option", {value: d.id}, `#${d.id} ${d.name}`)));
  if (rew.items.length) form.reward_model_id.value = rew.items[0].id;
}

const emptyRow = (cols, text) => el("tr", {}, el("td", {colspan: cols, class: "empty-state", "data-empty": true}, text));

function bar(done, total) {
  const fraction = total ? Math.min(1, done / total) : 0;
  return el("div", {}, el("div", {class: "progress"}, el("span", {style: `width:${Math.round(fraction * 100)}%`})),
    el("span", {class: "small muted"}, `${done} / ${total}`));
}

async function list() {
  const [rounds, jobs] = await Promise.all([
    api("/api/v1/rounds?limit=100"),
    api("/api/v1/jobs?kind=synthesize_queries&status=queued&status=running&status=cancelling&limit=50")]);
  const roundRows = rounds.items.map((r) => el("tr", {"data-round-row": r.id},
    el("td", {}, `#${r.id}`), el("td", {}, r.objective), el("td", {class: "small"}, r.model_ids.map((i) => `#${i}`).join(" ") || "–"),
    el("td", {}, bar(r.clips_published, r.n_clips)), el("td", {}, bar(r.sketches, r.clips_published)),
    el("td", {}, r.job_id ? el("a", {href: `/admin/jobs/${r.job_id}`}, `#${r.job_id}`) : "–"),
    el("td", {class: "small"}, r.notes || "")));
  document.querySelector("[data-round-rows]").replaceChildren(...(roundRows.length ? roundRows
    : [emptyRow(7, "No rounds yet: synthesise the first one (objective random) with the form.")]));
  const rows = await Promise.all(jobs.items.map((j) => api(`/api/v1/jobs/${j.id}?log_lines=0&metric_points=0`)));
  document.querySelector("[data-synthesis-rows]").replaceChildren(...(rows.length ? rows.map((j) => el("tr", {"data-synthesis-row": j.id},
    el("td", {}, el("a", {href: `/admin/jobs/${j.id}`}, `#${j.id}`)), el("td", {}, j.config.objective),
    el("td", {class: "num"}, j.config.num_queries), el("td", {}, el("span", {class: `pill ${j.status}`}, j.status)),
    el("td", {"data-synthesis-progress": true}, j.progress.total_steps ? bar(j.progress.step, j.progress.total_steps)
      : el("span", {class: "small muted"}, j.status === "queued" ? "waiting for a worker" : "starting: exporting start states, loading the models"))))
    : [emptyRow(5, "Nothing being synthesised.")]));
}

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  showError(errorBox, null);
  const config = {
    preset: form.preset.value, objective: form.objective.value,
    num_queries: Number(form.num_queries.value), dynamics_model_id: Number(form.dynamics_model_id.value),
    notes: form.notes.value,
  };
  if (form.reward_model_id.value) config.reward_model_id = Number(form.reward_model_id.value);
  if (form.dataset_id.value) config.dataset_id = Number(form.dataset_id.value);
  try {
    const job = await api("/api/v1/jobs", {method: "POST", body: {kind: "synthesize_queries", config}});
    const note = document.querySelector("[data-round-launched]");
    note.replaceChildren("Synthesis job ", el("a", {href: `/admin/jobs/${job.id}`, "data-round-job": job.id}, `#${job.id}`),
      " launched; the round appears below when its clips are published.");
    note.hidden = false;
    await list();
  } catch (error) { showError(errorBox, error); }
});
choices().catch((error) => showError(errorBox, error));
every(3000, list);
