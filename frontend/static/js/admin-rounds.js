// Query rounds: create, watch them fill the sketch queue, see how many are sketched.
import {api, el, every, showError} from "./api.js";

const form = document.querySelector("[data-round-form]");
const errorBox = document.querySelector("[data-round-error]");

async function models() {
  const page = await api("/api/v1/models?limit=200");
  form.querySelector("[data-round-models]").replaceChildren(...page.items.map((m) =>
    el("option", {value: m.id}, `#${m.id} ${m.kind} ${m.name || m.preset || ""}`)));
}

function bar(done, total) {
  const fraction = total ? Math.min(1, done / total) : 0;
  return el("div", {}, el("div", {class: "progress"}, el("span", {style: `width:${Math.round(fraction * 100)}%`})),
    el("span", {class: "small muted"}, `${done} / ${total}`));
}

async function list() {
  const page = await api("/api/v1/rounds?limit=100");
  document.querySelector("[data-round-rows]").replaceChildren(...page.items.map((r) => el("tr", {"data-round-row": r.id},
    el("td", {}, `#${r.id}`), el("td", {}, r.objective), el("td", {class: "small"}, r.model_ids.map((i) => `#${i}`).join(" ") || "–"),
    el("td", {}, bar(r.clips_published, r.n_clips)), el("td", {}, bar(r.sketches, r.clips_published)),
    el("td", {}, r.job_id ? el("a", {href: `/admin/jobs/${r.job_id}`}, `#${r.job_id}`) : "–"))));
}

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  showError(errorBox, null);
  try {
    await api("/api/v1/rounds", {method: "POST", body: {
      objective: form.objective.value, n_clips: Number(form.n_clips.value), notes: form.notes.value,
      model_ids: [...form.model_ids.selectedOptions].map((o) => Number(o.value)),
    }});
    await list();
  } catch (error) { showError(errorBox, error); }
});
models().catch((error) => showError(errorBox, error));
every(5000, list);
