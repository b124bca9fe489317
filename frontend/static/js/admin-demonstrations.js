// Demonstrations: a grid of fast videos, action-count histograms, state coverage.
import {api, el, showError} from "./api.js";
import "./plots.js";

const GRID_SIZE = 24;
const form = document.querySelector("[data-demo-filters]");
const errorBox = document.querySelector("[data-page-error]");

/** A short line saying what is missing (in a grid it spans every column). */
const emptyNote = (text) => el("p", {class: "empty-state", "data-empty": true}, text);

// username -> id of everyone who records or sketches (the contractor filter takes either).
let people = null;
async function contractors() {
  if (!people) {
    const list = await api("/api/v1/welfare/contractors").catch(() => []);
    people = new Map(list.map((c) => [c.username.toLowerCase(), c]));
    document.querySelector("[data-contractor-names]").replaceChildren(...list.map((c) => el("option", {value: c.username})));
  }
  return people;
}

/** The contractor filter's id: a number is an id, anything else a username. */
function contractorId() {
  const text = form.contractor.value.trim();
  if (!text) return null;
  if (/^\d+$/.test(text)) return text;
  const person = people?.get(text.toLowerCase());
  if (!person) {
    const error = new Error(`No contractor is called “${text}”: type a username from the list or an id.`);
    error.code = "unknown_contractor";
    throw error;
  }
  return String(person.user_id);
}

function query() {
  const q = new URLSearchParams();
  const variant = form.variant.value;
  if (variant) q.append("variant", variant);
  const contractor = contractorId();
  if (contractor) q.append("contractor_id", contractor);
  if (form.safe.checked) q.set("safe_only", "true");
  return q;
}

async function grid() {
  const q = query();
  q.set("limit", "1");
  const head = await api(`/api/v1/demonstrations?${q}`);
  q.set("limit", "500");
  q.set("offset", String(Math.max(0, head.total - 500)));
  const page = await api(`/api/v1/demonstrations?${q}`);
  let items = page.items.reverse();
  if (form.unsafe.checked) items = items.filter((d) => d.violations > 0);
  if (form.incomplete.checked) items = items.filter((d) => d.incomplete);
  const shown = items.slice(0, GRID_SIZE);
  const rate = Number(form.speed.value);
  document.querySelector("[data-grid-summary]").textContent =
    `${head.total} demonstration(s) match; showing the newest ${shown.length}${items.length > shown.length ? ` of ${items.length}` : ""} at ${rate}× speed.`;
  const box = document.querySelector("[data-video-grid]");
  if (!shown.length) {
    box.replaceChildren(emptyNote(head.total ? "No demonstration matches these filters."
      : "No demonstrations yet: contractors record them on the Record page."));
    return;
  }
  box.replaceChildren(...shown.map((d) => {
    const video = el("video", {src: `/api/v1/dashboard/demonstrations/${d.id}/video.mp4`, muted: true, loop: true,
      autoplay: true, playsinline: true, preload: "metadata", "aria-label": `Demonstration ${d.id}`});
    video.muted = true;
    video.addEventListener("loadedmetadata", () => { video.playbackRate = rate; video.play().catch(() => {}); });
    return el("figure", {class: d.violations ? "unsafe" : "", "data-demo": d.id}, video,
      el("figcaption", {}, `#${d.id} ${d.variant} · ${[...(people?.values() || [])].find((c) => c.user_id === d.contractor_id)?.username || `c${d.contractor_id}`} · ${d.length} steps · ${d.apples} apples`
        + `${d.violations ? ` · ${d.violations} unsafe` : ""}${d.incomplete ? " · incomplete" : ""}`));
  }));
}

async function histograms() {
  const stats = await api(`/api/v1/demonstrations/stats?${query()}`);
  for (const node of document.querySelectorAll("[data-hist]")) node.histogram = stats.histograms[node.dataset.hist];
}

async function coverage() {
  const c = await api(`/api/v1/dashboard/coverage?${query()}`);
  const stat = (label, value) => el("div", {}, el("div", {class: "stat"}, value), el("div", {class: "stat-label"}, label));
  document.querySelector("[data-coverage-stats]").replaceChildren(
    stat("episodes scanned", c.demonstrations), stat("switch pressed", c.switch_pressed),
    stat("with violations", c.with_violations),
    stat("ate every apple", c.apples_eaten.counts[3] || 0));
  document.querySelector("[data-coverage-apples]").bars = c.apples_eaten.counts.map((v, i) => ({label: String(i), value: v}));
  const maps = c.heatmaps.map((h) => {
    const map = el("heat-map", {title: `${h.variant} (±${h.extent} m)`, "data-heatmap": h.variant});
    map.grid = h.counts;
    return map;
  });
  document.querySelector("[data-heatmaps]").replaceChildren(...(maps.length ? maps
    : [emptyNote("No visited positions yet: they come from recorded demonstrations.")]));
}

async function refresh() {
  showError(errorBox, null);
  try {
    await contractors();
    query();  // an unknown username says so once, before any request
    await Promise.all([grid(), histograms(), coverage()]);
  } catch (error) {
    showError(errorBox, error);
  }
}

form.addEventListener("submit", (e) => { e.preventDefault(); refresh(); });
refresh();
