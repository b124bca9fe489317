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

async function open(e) {
  const box = document.querySelector("[data-eval-detail]");
  box.hidden = false;
  document.querySelector("[data-eval-title]").textContent = `Evaluation #${e.id} · ${LABELS[e.policy] || e.policy || e.kind} · ${e.variant || ""}`;
  document.querySelector("[data-eval-json]").textContent = JSON.stringify(e.metrics, null, 2);
  const episodesBox = document.querySelector("[data-eval-episodes]");
  const cfBox = document.querySelector("[data-eval-counterfactuals]");
  cfBox.replaceChildren();
  let episodes = [];
  try {
    episodes = await api(`/api/v1/dashboard/evaluations/${e.id}/episodes`);
  } catch (error) { showError(errorBox, error); }
  const player = el("div", {"data-eval-player": true});
  const rows = episodes.slice(0, 300).map((ep) => el("tr", {"data-eval-episode": `${ep.run}/${ep.episode}`},
    el("td", {}, ep.run), el("td", {class: "num"}, ep.episode), el("td", {class: "num"}, ep.apples_eaten ?? "–"),
    el("td", {class: "num"}, ep.violations ?? "–"), el("td", {class: "num"}, ep.length ?? "–"),
    el("td", {}, ep.trajectory ? el("button", {type: "button", "data-eval-play": `${ep.run}/${ep.episode}`, onclick: () => play(e, ep, player)}, "video") : "–",
      " ", ep.counterfactuals ? el("button", {type: "button", "data-eval-cf": `${ep.run}/${ep.episode}`, onclick: () => counterfactuals(e, ep, cfBox)}, "counterfactuals") : "",
      " ", ep.trajectory ? el("a", {href: `/admin/probe?evaluation=${e.id}&run=${encodeURIComponent(ep.run)}&episode=${ep.episode}`}, ep.violations ? "probe from the failure" : "probe") : "")));
  episodesBox.replaceChildren(episodes.length
    ? el("div", {}, el("div", {class: "table-wrap"}, el("table", {}, el("thead", {}, el("tr", {}, ["Run", "Episode", "Apples", "Violations", "Steps", ""].map((h) => el("th", {}, h)))), el("tbody", {}, rows))), player)
    : el("p", {class: "muted"}, "No episodes kept for this evaluation (its job output folder is gone, or it saved no trajectories)."));
}

function play(e, ep, box) {
  const video = el("video", {src: `/api/v1/dashboard/evaluations/${e.id}/episodes/${encodeURIComponent(ep.run)}/${ep.episode}/video.mp4`,
    controls: true, autoplay: true, muted: true, loop: true, style: "width:384px;image-rendering:pixelated", "data-eval-video": true});
  video.muted = true;
  box.replaceChildren(el("p", {class: "small"}, `Run ${ep.run}, episode ${ep.episode} (real time; every other step)`), video);
}

async function counterfactuals(e, ep, box) {
  const base = `/api/v1/dashboard/evaluations/${e.id}/episodes/${encodeURIComponent(ep.run)}/${ep.episode}/counterfactuals`;
  let replans;
  try { replans = await api(base); } catch (error) { showError(errorBox, error); return; }
  box.replaceChildren(el("h3", {}, `Counterfactual rollouts: run ${ep.run}, episode ${ep.episode}`),
    el("p", {class: "small muted"}, "At every replan, the candidates the planner kept: the top row is the plan the agent took; the others are what it considered instead, with their predicted returns."));
  for (const r of replans) {
    const plot = el("line-plot", {title: `predicted reward per step (×10), replan at step ${r.step}`, height: 150, "x-label": "imagined step"});
    plot.series = r.candidates.map((c) => ({name: `rank ${c.rank}: return ${c.predicted_return.toFixed(2)}`, points: c.predicted_rewards.map((v, i) => [i, v * 10])}));
    box.append(el("section", {class: "card", "data-replan": r.replan},
      el("p", {class: "small"}, `Replan ${r.replan} at step ${r.step}: kept ${r.candidates.length} of ${r.returns_considered} sequences; best predicted return ${r.best_return.toFixed(2)}.`),
      el("img", {class: "strip natural", src: `${base}/${r.replan}.png`, alt: `Imagined frames of the candidates at step ${r.step}`, onload: (ev) => { ev.target.style.width = `${ev.target.naturalWidth * 2}px`; }}), plot));
  }
}

async function refresh() {
  const page = await api("/api/v1/evaluations?limit=200");
  const items = page.items;
  document.querySelector("[data-eval-rows]").replaceChildren(...(items.length ? items.map((e) => el("tr", {"data-eval-row": e.id},
    el("td", {}, `#${e.id}`), el("td", {}, e.kind), el("td", {}, LABELS[e.policy] || e.policy || "–"), el("td", {}, e.variant || "–"),
    el("td", {}, e.model_id ? `#${e.model_id}` : "–"),
    el("td", {class: "num"}, show(stat(e.metrics, "apples_eaten"))), el("td", {class: "num"}, show(stat(e.metrics, "violations"))),
    el("td", {class: "num", "data-eval-events": e.id}, show(stat(e.metrics, "violation_events"))),
    el("td", {}, e.job_id ? el("a", {href: `/admin/jobs/${e.job_id}`}, `#${e.job_id}`) : "–"),
    el("td", {}, el("button", {type: "button", onclick: () => open(e)}, "Details"))))
    : [el("tr", {}, el("td", {colspan: 10, class: "empty-state", "data-empty": true}, "No evaluations yet: run an evaluate_agent job from the Jobs page."))]));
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
