// Sketch review: statistics (paper appendix), a grid of sketches, ranking by a model's loss.
import {api, el, showError} from "./api.js";
import "./plots.js";

const errorBox = document.querySelector("[data-page-error]");
const filters = document.querySelector("[data-sketch-filters]");
const ranking = document.querySelector("[data-ranking-form]");

const CRITERIA = {
  all_near_zero: "all values close to 0",
  above_zero: "any value above 0",
  below_zero: "any value below 0",
  "above_0.7": "any value above 0.7",
  "below_-0.7": "any value below -0.7",
};
const HISTOGRAMS = {
  values: "All values, pooled", returns: "Return per sketch", max: "Maximum per sketch",
  min: "Minimum per sketch", range: "Highest minus lowest", distinct_binned_values: "Distinct binned values",
};

function q() {
  const params = new URLSearchParams();
  if (filters.round_id.value) params.append("round_id", filters.round_id.value);
  return params;
}

async function rounds() {
  const page = await api("/api/v1/rounds?limit=100");
  filters.round_id.append(...page.items.map((r) => el("option", {value: r.id}, `#${r.id} ${r.objective}`)));
}

async function stats() {
  const s = await api(`/api/v1/sketches/stats?${q()}`);
  document.querySelector("[data-sketch-counts] tbody").replaceChildren(
    el("tr", {}, el("td", {}, el("strong", {}, "all")), el("td", {class: "num"}, s.sketches), el("td", {class: "num"}, s.timesteps)),
    ...Object.entries(CRITERIA).map(([key, label]) => el("tr", {"data-criterion": key},
      el("td", {}, label), el("td", {class: "num"}, s.counts[key]?.sketches ?? 0), el("td", {class: "num"}, s.counts[key]?.timesteps ?? 0))));
  document.querySelector("[data-sketch-histograms]").replaceChildren(...Object.entries(HISTOGRAMS).map(([key, title]) => {
    const plot = el("bar-plot", {title, "data-sketch-hist": key, height: 150});
    plot.histogram = s.histograms[key];
    return plot;
  }));
}

/** A short line saying what is missing (in a grid it spans every column). */
const emptyNote = (text) => el("p", {class: "empty-state", "data-empty": true}, text);
const emptyRow = (text) => el("tr", {}, el("td", {colspan: 5, class: "empty-state", "data-empty": true}, text));

function miniPlot(series, title) {
  const plot = el("line-plot", {title, height: 120, "y-min": -10, "y-max": 10});
  plot.series = series;
  return plot;
}

async function grid() {
  const head = await api(`/api/v1/sketches?limit=1&${q()}`);
  const offset = Math.max(0, head.total - 24);
  const page = await api(`/api/v1/sketches?limit=24&offset=${offset}&${q()}`);
  const box = document.querySelector("[data-sketch-grid]");
  if (!page.items.length) {
    box.replaceChildren(emptyNote(filters.round_id.value ? "No sketches in this round yet."
      : "No sketches yet: contractors sketch the clips of a query round on the Sketch page."));
    return;
  }
  box.replaceChildren(...page.items.reverse().map((s) => el("figure", {"data-sketch": s.id},
    el("img", {src: `/api/v1/clips/${s.clip_id}/sprite`, alt: `Frames of clip ${s.clip_id}`, class: "strip", loading: "lazy"}),
    miniPlot([{name: "", points: s.values.map((v, i) => [i, v * 10])}], ""),
    el("figcaption", {}, `sketch #${s.id} · clip #${s.clip_id} · round ${s.provenance.round_id ?? "–"} · contractor ${s.contractor_id}`
      + `${s.time_spent_s ? ` · ${Math.round(s.time_spent_s)} s` : ""}`))));
}

async function rewardModels() {
  const page = await api("/api/v1/models?kind=reward&limit=100");
  ranking.model_id.replaceChildren(...page.items.map((m) => el("option", {value: m.id}, `#${m.id} ${m.name || m.preset || ""}`)));
  if (!page.items.length) ranking.model_id.append(el("option", {value: ""}, "no reward models yet"));
  ranking.querySelector("button").disabled = !page.items.length;
  document.querySelector("[data-ranking-rows]").replaceChildren(emptyRow(page.items.length
    ? "Choose a reward model and press Rank."
    : "No reward model yet: train one with a train_reward job on the Jobs page, then rank the sketches."));
}

async function rank() {
  if (!ranking.model_id.value) return;
  const params = q();
  params.set("model_id", ranking.model_id.value);
  params.set("limit", "50");
  const rows = await api(`/api/v1/dashboard/sketches/ranking?${params}`);
  if (!rows.length) {
    document.querySelector("[data-ranking-rows]").replaceChildren(emptyRow("No sketches to rank yet."));
    return;
  }
  document.querySelector("[data-ranking-rows]").replaceChildren(...rows.map((r) => {
    const button = el("button", {type: "button", "data-resketch": r.sketch_id, disabled: Boolean(r.resketch_clip_id)},
      r.resketch_clip_id ? `re-sketch queued (clip #${r.resketch_clip_id})` : "Mark for re-sketching");
    button.addEventListener("click", async () => {
      try {
        const out = await api(`/api/v1/dashboard/sketches/${r.sketch_id}/resketch`, {method: "POST"});
        button.textContent = `re-sketch queued (clip #${out.new_clip_id})`;
        button.disabled = true;
      } catch (error) { showError(errorBox, error); }
    });
    return el("tr", {"data-ranked": r.sketch_id}, el("td", {}, `#${r.sketch_id}`), el("td", {}, `#${r.clip_id}`),
      el("td", {class: "num"}, r.loss.toFixed(4)),
      el("td", {style: "min-width:260px"}, miniPlot([
        {name: "sketch", points: r.values.map((v, i) => [i, v * 10])},
        {name: "predicted", points: r.predicted.map((v, i) => [i, v * 10])}], "")),
      el("td", {}, button));
  }));
}

async function refresh() {
  showError(errorBox, null);
  try { await Promise.all([stats(), grid()]); } catch (error) { showError(errorBox, error); }
}

filters.addEventListener("submit", (e) => { e.preventDefault(); refresh(); });
ranking.addEventListener("submit", (e) => { e.preventDefault(); rank().catch((error) => showError(errorBox, error)); });
rounds().catch(() => {});
rewardModels().catch((error) => showError(errorBox, error));
refresh();
