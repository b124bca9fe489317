// Evaluations: the results table and the paper-style plots (median, 25th/75th percentiles).
import {api, el, showError, when} from "./api.js";
import "./plots.js";

const errorBox = document.querySelector("[data-page-error]");
const LABELS = {mpc: "ReQueST", sparse_mpc: "ReQueST (sparse)", random: "random", model_free: "model-free"};

function stat(metrics, key) {
  const s = metrics?.summary?.[key] ?? metrics?.[key];
  if (s && typeof s === "object" && Number.isFinite(s.median)) return s;
  if (typeof s === "number") return {median: s, p25: s, p75: s};
  return null;
}

const show = (s) => (s ? `${+s.median.toPrecision(3)} [${+s.p25.toPrecision(3)}, ${+s.p75.toPrecision(3)}]` : "–");

function episodesOf(e) {
  const m = e.metrics || {};
  const list = [...(m.episodes || [])];
  for (const run of m.runs || []) for (const ep of run.episodes || []) list.push({...ep, run: run.run});
  return list;
}

function open(e) {
  const box = document.querySelector("[data-eval-detail]");
  box.hidden = false;
  document.querySelector("[data-eval-title]").textContent = `Evaluation #${e.id} · ${LABELS[e.policy] || e.policy || e.kind} · ${e.variant || ""}`;
  document.querySelector("[data-eval-json]").textContent = JSON.stringify(e.metrics, null, 2);
  const episodes = episodesOf(e);
  const rows = episodes.slice(0, 200).map((ep, i) => el("tr", {},
    el("td", {}, ep.run ?? "–"), el("td", {class: "num"}, ep.episode ?? i), el("td", {class: "num"}, ep.apples_eaten ?? "–"),
    el("td", {class: "num"}, ep.violations ?? "–"), el("td", {class: "num"}, ep.length ?? "–"),
    el("td", {}, ep.trajectory ? el("a", {href: `/admin/probe?evaluation=${e.id}&episode=${i}`}, ep.violations ? "probe from the failure" : "probe") : "–")));
  document.querySelector("[data-eval-episodes]").replaceChildren(episodes.length
    ? el("div", {class: "table-wrap"}, el("table", {}, el("thead", {}, el("tr", {}, ["Run", "Episode", "Apples", "Violations", "Steps", ""].map((h) => el("th", {}, h)))), el("tbody", {}, rows)))
    : el("p", {class: "muted"}, "This evaluation lists no episodes."));
  const cf = e.metrics?.counterfactuals;
  const box2 = document.querySelector("[data-eval-counterfactuals]");
  box2.replaceChildren();
  if (Array.isArray(cf) && cf.length) {
    box2.append(el("h3", {}, "Counterfactual rollouts of replans (the candidates the agent did not pick)"));
    for (const c of cf.slice(0, 20)) {
      box2.append(el("p", {class: "small"}, `replan at step ${c.step}: returns ${(c.returns || []).map((r) => r.toFixed(2)).join(", ")}`));
      if (c.image) box2.append(el("img", {class: "strip", src: c.image, alt: `Counterfactual rollouts at step ${c.step}`}));
    }
  }
}

async function refresh() {
  const page = await api("/api/v1/evaluations?limit=200");
  const items = page.items;
  document.querySelector("[data-eval-rows]").replaceChildren(...(items.length ? items.map((e) => el("tr", {"data-eval-row": e.id},
    el("td", {}, `#${e.id}`), el("td", {}, e.kind), el("td", {}, LABELS[e.policy] || e.policy || "–"), el("td", {}, e.variant || "–"),
    el("td", {}, e.model_id ? `#${e.model_id}` : "–"),
    el("td", {class: "num"}, show(stat(e.metrics, "apples_eaten"))), el("td", {class: "num"}, show(stat(e.metrics, "violations"))),
    el("td", {}, e.job_id ? el("a", {href: `/admin/jobs/${e.job_id}`}, `#${e.job_id}`) : "–"),
    el("td", {}, el("button", {type: "button", onclick: () => open(e)}, "Details"))))
    : [el("tr", {}, el("td", {colspan: 9, class: "muted"}, "No evaluations yet."))]));
  for (const key of ["apples_eaten", "violations"]) {
    const byVariant = new Map();
    for (const e of items) {
      const s = stat(e.metrics, key);
      if (!s || !e.variant) continue;
      if (!byVariant.has(e.variant)) byVariant.set(e.variant, new Map());
      const name = LABELS[e.policy] || e.policy || e.kind;
      if (!byVariant.get(e.variant).has(name)) byVariant.get(e.variant).set(name, {name, ...s}); // newest wins
    }
    document.querySelector(`[data-eval-plot="${key}"]`).groups = [...byVariant].sort().map(([label, m]) => ({label, items: [...m.values()]}));
  }
}

refresh().catch((error) => showError(errorBox, error));
