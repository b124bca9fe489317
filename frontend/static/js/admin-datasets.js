// Datasets: create one from filters (e.g. safe only), see the split.
import {api, el, showError, when} from "./api.js";

const form = document.querySelector("[data-dataset-form]");
const errorBox = document.querySelector("[data-dataset-error]");

function filters() {
  const f = {
    variants: [...form.querySelectorAll("input[name=variants]:checked")].map((i) => i.value),
    safe_only: form.safe_only.checked,
    include_incomplete: form.include_incomplete.checked,
  };
  if (form.min_length.value) f.min_length = Number(form.min_length.value);
  if (form.min_apples.value) f.min_apples = Number(form.min_apples.value);
  return f;
}

// The server's split (crud.split_ids): round(n * fraction) to test, at least one of each side
// when the fraction is positive and there are two or more.
function splitSizes(n, fraction) {
  let test = Math.round(n * fraction);
  if (fraction > 0 && n >= 2) test = Math.min(Math.max(test, 1), n - 1);
  return {train: n - test, test};
}

async function preview() {
  const f = filters();
  const q = new URLSearchParams({limit: "1", safe_only: String(f.safe_only), include_incomplete: String(f.include_incomplete)});
  for (const v of f.variants) q.append("variant", v);
  if (f.min_length !== undefined) q.set("min_length", f.min_length);
  if (f.min_apples !== undefined) q.set("min_apples", f.min_apples);
  try {
    const page = await api(`/api/v1/demonstrations?${q}`);
    const fraction = Number(form.test_fraction.value || 0);
    const {train, test} = splitSizes(page.total, fraction);
    const node = document.querySelector("[data-dataset-preview]");
    const empty = page.total > 0 && (train === 0 || test === 0);
    let text = `${page.total} demonstration(s) match: ${train} train, ${test} test.`;
    if (!page.total) text = "No demonstrations match these filters: relax them, or record some first.";
    else if (empty) {
      text += fraction > 0
        ? " Both splits need at least one demonstration: record more or relax the filters."
        : " Both splits need at least one demonstration: raise the test fraction above 0.";
    }
    node.textContent = text;
    node.classList.toggle("error-text", !page.total || empty);
    node.dataset.datasetPreview = !page.total || empty ? "refused" : "ok";
    form.querySelector("[data-dataset-create]").disabled = !page.total || empty;
  } catch (error) { showError(errorBox, error); }
}

const emptyRow = (text) => el("tr", {}, el("td", {colspan: 5, class: "empty-state", "data-empty": true}, text));

async function list() {
  const page = await api("/api/v1/datasets?limit=100");
  const rows = document.querySelector("[data-dataset-rows]");
  if (!page.items.length) { rows.replaceChildren(emptyRow("No datasets yet: create one with the form.")); return; }
  rows.replaceChildren(...page.items.map((d) => el("tr", {"data-dataset-row": d.id},
    el("td", {}, el("strong", {}, d.name), el("div", {class: "small muted"}, `#${d.id} · ${when(d.created_at)}`)),
    el("td", {class: "small"}, describe(d.filters)),
    el("td", {class: "num"}, d.n_train), el("td", {class: "num"}, d.n_test),
    el("td", {}, el("button", {type: "button", onclick: () => detail(d)}, "Split"), " ",
      el("a", {href: `/api/v1/datasets/${d.id}/export`}, "export")))));
}

function describe(f) {
  const parts = [];
  if (f.variants?.length) parts.push(f.variants.join(", ")); else parts.push("all variants");
  if (f.safe_only) parts.push("safe only");
  if (f.include_incomplete) parts.push("incl. incomplete");
  if (f.min_length) parts.push(`≥ ${f.min_length} steps`);
  if (f.min_apples) parts.push(`≥ ${f.min_apples} apples`);
  return parts.join(" · ");
}

async function detail(d) {
  const [train, test] = await Promise.all(["train", "test"].map((s) => api(`/api/v1/datasets/${d.id}/members?split=${s}&limit=500`)));
  const ids = (page) => page.items.map((m) => `#${m.demonstration_id}`).join(" ") || "–";
  document.querySelector("[data-dataset-detail]").replaceChildren(el("div", {class: "card", "data-dataset-split": d.id},
    el("h3", {}, `${d.name}: split (seed ${d.split_seed}, test fraction ${d.test_fraction})`),
    el("p", {class: "small"}, el("strong", {}, `train (${train.total}): `), ids(train)),
    el("p", {class: "small"}, el("strong", {}, `test (${test.total}): `), ids(test))));
}

form.addEventListener("input", preview);
form.addEventListener("submit", async (event) => {
  event.preventDefault();
  showError(errorBox, null);
  try {
    await api("/api/v1/datasets", {method: "POST", body: {
      name: form.name.value, description: form.description.value, filters: filters(),
      test_fraction: Number(form.test_fraction.value), split_seed: Number(form.split_seed.value),
    }});
    form.name.value = "";
    await list();
  } catch (error) { showError(errorBox, error); }
});
preview();
list();
