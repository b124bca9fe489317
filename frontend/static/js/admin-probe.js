// The probe page: choose models and a start state, then drive <probe-view>.
import {api, el, showError} from "./api.js";
import "./probe.js";

const form = document.querySelector("[data-probe-form]");
const probe = document.querySelector("probe-view");
const errorBox = document.querySelector("[data-probe-error]");

function option(value, label) { return el("option", {value}, label); }

async function init() {
  const [dyn, rew, datasets, evaluations] = await Promise.all([
    api("/api/v1/models?kind=dynamics&limit=100"), api("/api/v1/models?kind=reward&limit=100"),
    api("/api/v1/datasets?limit=100"), api("/api/v1/evaluations?limit=100")]);
  form.dynamics.replaceChildren(...dyn.items.map((m) => option(m.id, `#${m.id} ${m.name || m.preset}`)));
  // The probe drives a dynamics model: without one, Start could only fail.
  form.querySelector("[data-probe-no-dynamics]").hidden = dyn.items.length > 0;
  form.querySelector("[data-probe-start]").disabled = !dyn.items.length;
  form.reward.append(...rew.items.map((m) => option(m.id, `#${m.id} ${m.name || m.preset}`)));
  const demos = [];
  for (const d of datasets.items.slice(0, 10)) {
    const members = await api(`/api/v1/datasets/${d.id}/members?split=test&limit=50`);
    for (const m of members.items) demos.push([m.demonstration_id, `#${m.demonstration_id} (test, ${d.name})`]);
  }
  if (!demos.length) {
    const any = await api("/api/v1/demonstrations?limit=50");
    for (const d of any.items) demos.push([d.id, `#${d.id} ${d.variant}`]);
  }
  form.demonstration.replaceChildren(...demos.map(([id, label]) => option(id, label)));
  form.evaluation.replaceChildren(...evaluations.items.map((e) => option(e.id, `#${e.id} ${e.policy || e.kind} ${e.variant || ""}`)));
  const params = new URLSearchParams(location.search);
  if (params.get("evaluation")) {
    form.source.value = "evaluation";
    form.evaluation.value = params.get("evaluation");
  }
  await episodes();
  if (params.get("episode")) form.episode.value = `${params.get("run") || ""}|${params.get("episode")}`;
  if (params.get("dynamics")) form.dynamics.value = params.get("dynamics");
  if (params.get("demonstration")) form.demonstration.value = params.get("demonstration");
  sources();
}

async function episodes() {
  form.episode.replaceChildren();
  if (!form.evaluation.value) return;
  const list = await api(`/api/v1/dashboard/evaluations/${form.evaluation.value}/episodes`);
  const kept = list.filter((e) => e.trajectory);
  form.episode.replaceChildren(...(kept.length ? kept.map((e) => option(`${e.run}|${e.episode}`,
    `${e.run} #${e.episode}: ${e.apples_eaten} apples, ${e.violations} violations`))
    : [option("", "no kept trajectories")]));
}

function sources() {
  for (const node of form.querySelectorAll("[data-source]")) node.hidden = node.dataset.source !== form.source.value;
}

form.source.addEventListener("change", sources);
form.evaluation.addEventListener("change", () => episodes().catch((error) => showError(errorBox, error)));
form.addEventListener("submit", (event) => {
  event.preventDefault();
  const q = new URLSearchParams({dynamics: form.dynamics.value});
  if (form.reward.value) q.set("reward", form.reward.value);
  if (form.source.value === "test") q.set("demonstration", form.demonstration.value);
  else {
    const [run, episode] = (form.episode.value || "|0").split("|");
    q.set("evaluation", form.evaluation.value);
    if (run) q.set("run", run);
    q.set("episode", episode || "0");
  }
  if (form.t.value) q.set("t", form.t.value);
  probe.start(q);
});
init().catch((error) => showError(errorBox, error));
