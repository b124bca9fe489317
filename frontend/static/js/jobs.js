// Jobs: <job-launcher> (a form generated from each kind's config schema, with its presets),
// <job-list> and <job-monitor job-id> (live progress bar, loss curves, logs, cancel/retry).
import {api, el, pageData, showError, when} from "./api.js";
import "./plots.js";

const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
const LOG_KEEP = 5000;  // lines of a job's output the page keeps

/** Follow a local JSON-schema $ref ("#/$defs/X"). */
function deref(schema, root) {
  let s = schema;
  for (let i = 0; s && s.$ref && i < 10; i++) {
    const path = s.$ref.replace(/^#\//, "").split("/");
    s = path.reduce((node, key) => node?.[key], root);
  }
  if (s?.allOf?.length === 1) return deref(s.allOf[0], root);
  return s || {};
}

/** The non-null alternative of an Optional field, and whether null is allowed. */
function unwrap(schema, root) {
  const s = deref(schema, root);
  const options = s.anyOf || s.oneOf;
  if (options) {
    const real = options.filter((o) => o.type !== "null");
    return {schema: {...deref(real[0] || {}, root), description: s.description, title: s.title, default: s.default}, nullable: real.length < options.length};
  }
  return {schema: s, nullable: false};
}

// Words of field names that read badly title-cased ("Lr", "Cache Mb").
const WORDS = {lr: "learning rate", mb: "(MB)", gb: "(GB)", id: "ID", ids: "IDs", num: "number of",
  ema: "EMA", mpc: "MPC", mse: "MSE", kl: "KL", rl: "RL", cpu: "CPU", gpu: "GPU", fps: "FPS"};

/** Pydantic's automatic title of a field ("trajectory_cache_mb" -> "Trajectory Cache Mb"). */
function autoTitle(name) {
  return name.split("_").map((w) => w.charAt(0).toUpperCase() + w.slice(1)).join(" ");
}

/** A label for a config field: its schema title when someone wrote one, else its name in words. */
export function fieldLabel(name, title) {
  if (title && title !== autoTitle(name)) return title;
  const text = name.split("_").filter(Boolean).map((w) => WORDS[w.toLowerCase()] ?? w).join(" ");
  return text.charAt(0).toUpperCase() + text.slice(1);
}

function fieldKind(s) {
  if (s.enum) return "enum";
  if (s.type === "boolean") return "boolean";
  if (s.type === "integer" || s.type === "number") return "number";
  if (s.type === "object" && s.properties) return "object";
  if (s.type === "object" || (s.type === "array" && deref(s.items || {}, {}).type === "object")) return "json";
  if (s.type === "array") return "array";
  return "string";
}

// The kinds in the order the pipeline runs them (docs/pipeline.md), so the form opens on the
// first step; a kind not named here follows, in the API's order.
const PIPELINE_ORDER = ["train_dynamics", "evaluate_dynamics", "synthesize_queries", "train_reward",
  "train_sparse_reward", "evaluate_agent", "pipeline_report"];

// Fields that name a dataset or a model: a select of what exists (as the query-rounds form
// has), not a number to look up elsewhere. Each names the list routes its choices come from.
const PICKERS = {
  dataset_id: ["/api/v1/datasets?limit=200"],
  dynamics_model_id: ["/api/v1/models?kind=dynamics&limit=200"],
  model_id: ["/api/v1/models?kind=dynamics&limit=200"],  // evaluate_dynamics
  reward_model_id: ["/api/v1/models?kind=reward&limit=200", "/api/v1/models?kind=sparse_reward&limit=200"],
};

async function pickerChoices() {
  const routes = [...new Set(Object.values(PICKERS).flat())];
  const pages = await Promise.all(routes.map((r) => api(r).then((p) => p.items, () => [])));
  const byRoute = new Map(routes.map((r, i) => [r, pages[i]]));
  return Object.fromEntries(Object.entries(PICKERS).map(([name, list]) => [name, list.flatMap((r) => byRoute.get(r))]));
}

const choiceLabel = (item) => `#${item.id} ${item.name || item.preset || ""}${item.kind && item.kind !== "dynamics" ? ` (${item.kind})` : ""}`.trim();

export class JobLauncher extends HTMLElement {
  async connectedCallback() {
    this.errorBox = el("p", {class: "error-text", role: "alert", "data-launch-error": true, hidden: true});
    this.form = el("form", {"data-launch-form": true, class: "stack"});
    this.replaceChildren(this.form, this.errorBox);
    try {
      [this.kinds, this.choices] = await Promise.all([api("/api/v1/jobs/kinds"), pickerChoices()]);
      const rank = (k) => (PIPELINE_ORDER.includes(k.kind) ? PIPELINE_ORDER.indexOf(k.kind) : PIPELINE_ORDER.length);
      this.kinds = [...this.kinds].sort((a, b) => rank(a) - rank(b));
    } catch (error) {
      showError(this.errorBox, error);
      return;
    }
    const kindSelect = el("select", {name: "kind", "data-launch-kind": true},
      this.kinds.map((k) => el("option", {value: k.kind}, `${k.title} (${k.kind})`)));
    const presetSelect = el("select", {name: "preset", "data-launch-preset": true});
    this.fields = el("div", {class: "form-grid", "data-launch-fields": true});
    const submit = el("button", {type: "submit", class: "primary", "data-launch-submit": true}, "Launch job");
    this.form.append(
      el("div", {class: "row"},
        el("label", {}, "Kind ", kindSelect),
        el("label", {}, "Preset ", presetSelect),
        el("label", {}, "Priority ", el("input", {type: "number", name: "priority", value: 0, min: -100, max: 100, "data-launch-priority": true, style: "width:6rem"}))),
      el("p", {class: "small muted", "data-launch-help": true}),
      this.fields, submit);
    kindSelect.addEventListener("change", () => this.selectKind(kindSelect.value));
    presetSelect.addEventListener("change", () => this.fill(presetSelect.value));
    this.form.addEventListener("submit", (e) => { e.preventDefault(); this.launch(); });
    const wanted = new URLSearchParams(location.search).get("kind");
    const first = this.kinds.find((k) => k.kind === wanted) || this.kinds[0];
    if (first) { kindSelect.value = first.kind; this.selectKind(first.kind); }
  }

  selectKind(name) {
    this.kind = this.kinds.find((k) => k.kind === name);
    const presetSelect = this.form.querySelector("[data-launch-preset]");
    presetSelect.replaceChildren(...Object.keys(this.kind.presets).map((p) => el("option", {value: p}, p)));
    presetSelect.value = this.kind.default_preset in this.kind.presets ? this.kind.default_preset : Object.keys(this.kind.presets)[0];
    this.form.querySelector("[data-launch-help]").textContent = this.kind.schema.description || "";
    this.fields.replaceChildren();
    this.inputs = [];
    this.build(this.kind.schema, this.kind.schema, [], this.fields);
    this.fill(presetSelect.value);
  }

  build(schema, root, path, container) {
    const s = deref(schema, root);
    for (const [name, raw] of Object.entries(s.properties || {})) {
      if (path.length === 0 && name === "preset") continue;
      const {schema: f, nullable} = unwrap(raw, root);
      const kind = fieldKind(f);
      const fieldPath = [...path, name];
      const id = `f-${fieldPath.join("-")}`;
      if (kind === "object") {
        const set = el("fieldset", {class: "form-grid", style: "grid-column: 1 / -1"}, el("legend", {}, fieldLabel(name, raw.title)));
        container.append(set);
        this.build(f, root, fieldPath, set);
        continue;
      }
      let input;
      if (kind === "enum") {
        input = el("select", {id}, (nullable ? [""] : []).concat(f.enum).map((v) => el("option", {value: v}, v === "" ? "(none)" : v)));
      } else if (kind === "boolean") {
        input = el("input", {id, type: "checkbox"});
      } else if (kind === "number" && PICKERS[name] && path.length === 0) {
        const items = this.choices[name] || [];
        input = el("select", {id, "data-launch-picker": name},
          el("option", {value: ""}, items.length ? "(none)" : "(none yet)"),
          items.map((item) => el("option", {value: item.id}, choiceLabel(item))));
      } else if (kind === "number") {
        input = el("input", {id, type: "number", step: f.type === "integer" ? 1 : "any",
          min: f.minimum ?? f.exclusiveMinimum, max: f.maximum ?? f.exclusiveMaximum});
      } else {
        input = el("input", {id, type: "text", placeholder: kind === "array" ? "comma-separated" : kind === "json" ? "JSON" : ""});
      }
      input.dataset.field = fieldPath.join(".");
      const hint = f.description ? el("span", {class: "hint"}, f.description) : null;
      const label = el("label", {for: id}, fieldLabel(name, f.title), input, hint, el("span", {class: "error-text small", "data-field-error": fieldPath.join(".")}));
      container.append(label);
      this.inputs.push({input, path: fieldPath, kind, schema: f, nullable});
    }
  }

  fill(preset) {
    this.preset = preset;
    this.resolved = this.kind.presets[preset] || {};
    for (const field of this.inputs) {
      const value = field.path.reduce((node, key) => node?.[key], this.resolved);
      if (field.kind === "boolean") field.input.checked = Boolean(value);
      else if (field.kind === "array") field.input.value = Array.isArray(value) ? value.join(", ") : "";
      else if (field.kind === "json") field.input.value = value === null || value === undefined ? "" : JSON.stringify(value);
      else {
        const text = value === null || value === undefined ? "" : String(value);
        // A preset may name an id the picker does not list (beyond its first 200): keep it.
        if (field.input.tagName === "SELECT" && text && ![...field.input.options].some((o) => o.value === text)) {
          field.input.append(el("option", {value: text}, `#${text}`));
        }
        field.input.value = text;
      }
    }
  }

  read(field) {
    const {input, kind, schema, nullable} = field;
    if (kind === "boolean") return input.checked;
    const text = input.value.trim();
    if (text === "") return nullable ? null : undefined;
    if (kind === "number") return schema.type === "integer" ? parseInt(text, 10) : parseFloat(text);
    if (kind === "json") {
      try { return JSON.parse(text); } catch { throw new Error(`${field.path.join(".")}: not valid JSON`); }
    }
    if (kind === "array") {
      const itemType = deref(schema.items || (schema.prefixItems || [])[0] || {}, this.kind.schema).type;
      return text.split(",").map((t) => t.trim()).filter(Boolean)
        .map((t) => (itemType === "integer" || itemType === "number" ? Number(t) : t));
    }
    return text;
  }

  /** The preset plus only the fields that differ from it (the server resolves the rest). */
  config() {
    const config = {preset: this.preset};
    for (const field of this.inputs) {
      const value = this.read(field);
      if (value === undefined) continue;
      const presetValue = field.path.reduce((node, key) => node?.[key], this.resolved);
      if (JSON.stringify(value) === JSON.stringify(presetValue ?? null)) continue;
      let node = config;
      for (const key of field.path.slice(0, -1)) node = node[key] ??= {};
      node[field.path[field.path.length - 1]] = value;
    }
    return config;
  }

  async launch() {
    showError(this.errorBox, null);
    for (const node of this.querySelectorAll("[data-field-error]")) node.textContent = "";
    const priority = parseInt(this.form.querySelector("[data-launch-priority]").value || "0", 10);
    try {
      const config = this.config();
      const job = await api("/api/v1/jobs", {method: "POST", body: {kind: this.kind.kind, config, priority}});
      this.dispatchEvent(new CustomEvent("job-launched", {bubbles: true, detail: job}));
      window.location.assign(`/admin/jobs/${job.id}`);
    } catch (error) {
      showError(this.errorBox, error);
      for (const d of Array.isArray(error.details) ? error.details : []) {
        const loc = (d.loc || []).filter((p) => p !== "body" && p !== "config").join(".");
        const node = this.querySelector(`[data-field-error="${CSS.escape(loc)}"]`);
        if (node) node.textContent = d.msg;
      }
    }
  }
}

/** A duration for people: "45 s", "3 min 05 s", "1 h 12 min". */
export function duration(seconds) {
  const s = Math.max(0, Math.round(seconds));
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${String(s % 60).padStart(2, "0")} s`;
  return `${Math.floor(s / 3600)} h ${String(Math.floor((s % 3600) / 60)).padStart(2, "0")} min`;
}

const seconds = (a, b) => (Date.parse(b) - Date.parse(a)) / 1000;

/**
 * How long a running job has run and about how long it has left. The rate comes from the
 * metric points' times when there are two (the start-up before the first step does not count
 * then), else from the elapsed time and the fraction done.
 */
export function timing(job, now = new Date().toISOString()) {
  if (job.status !== "running" || !job.started_at) return null;
  const elapsed = seconds(job.started_at, now);
  const {step, total_steps: total, fraction} = job.progress;
  const out = {elapsed, left: null, starting: step === 0};
  // A point without metrics is a total announced before the first step (synthesize_queries).
  const points = (job.metrics_history || []).filter((p) => p.attempt === job.attempts && Object.keys(p.metrics || {}).length);
  const first = points[0];
  const last = points[points.length - 1];
  // Points written by one heartbeat share a time: a rate needs points a second apart.
  const span = first && last ? seconds(first.at, last.at) : 0;
  if (total && span >= 1 && last.step > first.step) {
    const rate = (last.step - first.step) / span;
    out.left = Math.max(0, (total - step) / rate - seconds(last.at, now));
  } else if (fraction > 0) {
    out.left = (elapsed * (1 - fraction)) / fraction;
  }
  return out;
}

/**
 * How far a job got in words: "step 400 of 1000"; for a job whose steps run in parts (the
 * API's progress.part: train_reward's ensemble members, trained one after another), "member
 * 2 of 3, step 400 of 1000"; "not started" before any step or total is known.
 */
export function stepText(job) {
  const {step, total_steps: total, part} = job.progress;
  if (part) return `${part.name} ${part.index} of ${part.count}, step ${part.step} of ${part.total_steps}`;
  if (!total && !step) return "not started";
  return `step ${step}${total ? ` of ${total}` : ""}`;
}

function timingText(t) {
  if (!t) return "";
  const left = t.left === null ? (t.starting ? "" : " · estimating the time left…") : ` · about ${duration(t.left)} left`;
  return `running for ${duration(t.elapsed)}${left}`;
}

function statusPill(status) {
  return el("span", {class: `pill ${status}`, "data-job-status": status}, status);
}

function progressBar(progress) {
  const fraction = progress?.fraction;
  const bar = el("div", {class: "progress", role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100,
    "aria-valuenow": fraction === null || fraction === undefined ? null : Math.round(fraction * 100),
    "data-progress": fraction ?? ""});
  bar.append(el("span", {style: `width:${Math.round((fraction || 0) * 100)}%`}));
  return bar;
}

export class JobList extends HTMLElement {
  connectedCallback() {
    this.table = el("table", {"data-job-table": true},
      el("thead", {}, el("tr", {}, ["Job", "Kind", "Status", "Progress", "Attempts", "Created", "Finished"].map((h) => el("th", {}, h)))),
      this.body = el("tbody"));
    this.replaceChildren(el("div", {class: "table-wrap"}, this.table));
    this.refresh();
    this.timer = setInterval(() => this.refresh(), 3000);
  }

  disconnectedCallback() { clearInterval(this.timer); }

  async refresh() {
    if (document.visibilityState !== "visible") return;
    let page;
    try { page = await api("/api/v1/jobs?limit=50"); } catch { return; }
    this.body.replaceChildren(...page.items.map((j) => el("tr", {"data-job-row": j.id},
      el("td", {}, el("a", {href: `/admin/jobs/${j.id}`}, `#${j.id}`)),
      el("td", {}, j.kind), el("td", {}, statusPill(j.status)),
      el("td", {}, progressBar(j.progress), el("span", {class: "small muted", "data-job-step-text": true}, stepText(j)),
        j.status === "running" ? el("div", {class: "small muted", "data-job-elapsed": true}, timingText(timing(j))) : null),
      el("td", {class: "num"}, `${j.attempts}/${j.max_attempts}`),
      el("td", {}, when(j.created_at)), el("td", {}, when(j.finished_at)))));
    if (!page.items.length) {
      this.body.replaceChildren(el("tr", {}, el("td", {colspan: 7, class: "empty-state", "data-empty": true}, "No jobs yet: launch one with the form above.")));
    }
  }
}

// Metrics whose typical sizes differ more than this share no chart (apples eaten beside
// episode length would flatten the apples to a line on the axis).
const SCALE_RATIO = 20;

/** A metric's typical size: its largest absolute value. */
function scaleOf(points) {
  return Math.max(0, ...points.map((p) => Math.abs(p[1])));
}

/**
 * The charts of one metric group ("losses", "charts"): its metrics, in runs of similar
 * scale, one chart per run. Returns [{key, group, title, series: [[name, points], ...]}].
 */
function chartsOf(group, series) {
  const sorted = [...series].sort((a, b) => scaleOf(a[1]) - scaleOf(b[1]));
  const zero = sorted.filter(([, points]) => scaleOf(points) === 0);
  const runs = [];
  for (const entry of sorted.filter(([, points]) => scaleOf(points) > 0)) {
    const run = runs[runs.length - 1];
    if (run && scaleOf(entry[1]) <= scaleOf(run[0][1]) * SCALE_RATIO) run.push(entry);
    else runs.push([entry]);
  }
  // An all-zero metric squashes nothing: it joins the smallest-scale chart.
  if (zero.length && runs.length) runs[0].push(...zero);
  else if (zero.length) runs.push(zero);
  // The most often reported metrics first: the chart a reader (and a test) looks at first.
  const count = (run) => run.reduce((n, [, points]) => n + points.length, 0);
  runs.sort((a, b) => count(b) - count(a));
  return runs.map((run) => {
    const names = run.map(([name]) => name).sort();
    const short = names.map((n) => n.split("/").slice(1).join("/") || n);
    return {key: names.join(","), group, series: run.sort((a, b) => a[0].localeCompare(b[0])),
      title: runs.length > 1 ? `${group}: ${short.join(", ")}` : group};
  });
}

export class JobMonitor extends HTMLElement {
  connectedCallback() {
    this.jobId = this.getAttribute("job-id");
    this.header = el("div", {class: "row", "data-job-header": true});
    this.progress = el("div", {"data-job-progress": true});
    this.actions = el("div", {class: "row"});
    this.errorBox = el("p", {class: "error-text", role: "alert", hidden: true});
    this.plots = el("div", {class: "plot-grid", "data-job-plots": true});
    this.metricsTable = el("div", {class: "table-wrap"});
    this.logs = el("pre", {class: "logs", "data-job-logs": true, tabindex: 0});
    this.config = el("pre", {class: "logs small", "data-job-config": true});
    this.replaceChildren(
      el("section", {class: "card"}, this.header, this.progress, this.actions, this.errorBox),
      el("section", {class: "card"}, el("h2", {}, "Metrics"), this.plots, this.metricsTable),
      el("section", {class: "card"}, el("h2", {}, "Logs"), this.logs),
      el("details", {class: "card"}, el("summary", {}, "Resolved config and result"), this.config));
    this.lossPlots = new Map();
    this.poll();
  }

  disconnectedCallback() { clearTimeout(this.timer); }

  async poll() {
    try {
      this.job = await api(`/api/v1/jobs/${this.jobId}?log_lines=0&metric_points=2000`);
      await this.streamLogs();
      this.render();
      showError(this.errorBox, this.job.error ? {message: this.job.error} : null);
    } catch (error) {
      showError(this.errorBox, error);
    }
    const done = this.job && TERMINAL.has(this.job.status);
    this.timer = setTimeout(() => this.poll(), done ? 10_000 : 1000);
  }

  /**
   * New output since the last call, read incrementally (GET /jobs/{id}/logs?after=): a
   * running job's log grows line by line on the page instead of being fetched whole each
   * second, and it is not cut to the last 300 lines. The view keeps the last LOG_KEEP lines.
   */
  async streamLogs() {
    this.logAfter ??= 0;
    this.logLines ??= [];
    for (let page = 0; page < 20; page++) {  // catch up on a long log over a few polls
      const chunks = await api(`/api/v1/jobs/${this.jobId}/logs?after=${this.logAfter}&limit=500`);
      for (const chunk of chunks) {
        if (this.logAttempt !== undefined && chunk.attempt !== this.logAttempt) this.logLines.push(`--- attempt ${chunk.attempt} ---`);
        this.logAttempt = chunk.attempt;
        this.logLines.push(...chunk.text.split("\n"));
        this.logAfter = chunk.id;
      }
      if (this.logLines.length > LOG_KEEP) this.logLines = this.logLines.slice(-LOG_KEEP);
      if (chunks.length < 500) break;
    }
    this.logs.dataset.logAfter = this.logAfter;
  }

  render() {
    const j = this.job;
    this.dataset.status = j.status;
    this.header.replaceChildren(...[
      el("strong", {}, `${j.kind}`), statusPill(j.status),
      el("span", {class: "muted small"}, `attempt ${j.attempts}/${j.max_attempts}`),
      j.worker_id ? el("span", {class: "muted small"}, `worker ${j.worker_id}`) : null,
      el("span", {class: "muted small"}, `created ${when(j.created_at)}`),
      j.finished_at ? el("span", {class: "muted small"}, `finished ${when(j.finished_at)}`) : null,
    ].filter(Boolean));
    const p = j.progress;
    const t = timing(j);
    const lost = this.lost(j);
    this.progress.replaceChildren(progressBar(p),
      el("span", {class: "small", "data-job-step": p.step}, `${stepText(j)}${p.fraction !== null ? ` (${Math.round(p.fraction * 100)}%)` : ""}`),
      t ? el("span", {class: "small muted", "data-job-elapsed": Math.round(t.elapsed),
        "data-job-estimate": t.left === null ? "" : Math.round(t.left)}, ` · ${timingText(t)}`) : "",
      t?.starting && !lost ? el("p", {class: "small muted", "data-job-starting": true},
        "Starting: loading its data and building the model (and warming up, for training jobs); the first step is reported when that is done.") : "",
      lost ? el("p", {class: "banner banner-break small", role: "status", "data-job-lost": true}, lost) : "");
    this.actions.replaceChildren();
    if (["queued", "running"].includes(j.status)) {
      this.actions.append(el("button", {type: "button", class: "danger", "data-job-cancel": true, onclick: () => this.cancel()}, "Cancel"));
    }
    if (["failed", "cancelled"].includes(j.status)) {
      this.actions.append(
        el("button", {type: "button", "data-job-retry": true, onclick: () => this.act("retry")}, "Retry (resume)"),
        el("button", {type: "button", onclick: () => this.act("retry", {from_scratch: true})}, "Retry from scratch"));
    }
    this.renderCurves(j.metrics_history || []);
    const latest = Object.entries(j.metrics || {});
    this.metricsTable.replaceChildren(latest.length ? el("table", {"data-job-metrics": true},
      el("tbody", {}, latest.map(([k, v]) => el("tr", {}, el("td", {}, k), el("td", {class: "num"}, typeof v === "number" ? +v.toPrecision(5) : JSON.stringify(v)))))) : "");
    const atBottom = this.logs.scrollTop + this.logs.clientHeight >= this.logs.scrollHeight - 4;
    const text = this.logLines.join("\n") || "(no output yet)";
    if (this.logs.textContent !== text) this.logs.textContent = text;  // keeps a selection
    if (atBottom) this.logs.scrollTop = this.logs.scrollHeight;
    this.config.textContent = JSON.stringify({config: j.config, result: j.result}, null, 2);
  }

  renderCurves(history) {
    const groups = new Map();
    for (const point of history) {
      for (const [name, value] of Object.entries(point.metrics || {})) {
        if (typeof value !== "number" || !Number.isFinite(value)) continue;
        const group = name.includes("/") ? name.split("/")[0] : "metrics";
        if (!groups.has(group)) groups.set(group, new Map());
        const series = groups.get(group);
        if (!series.has(name)) series.set(name, []);
        series.get(name).push([point.step, value]);
      }
    }
    if (!groups.size) {
      this.plots.replaceChildren(el("p", {class: "empty-state", "data-no-curves": true, "data-empty": true}, "No metrics reported yet."));
      this.lossPlots.clear();
      this.chartKeys = null;
      return;
    }
    const order = [...groups.keys()].sort((a, b) => (a === "losses" ? -1 : b === "losses" ? 1 : a.localeCompare(b)));
    const charts = order.flatMap((group) => chartsOf(group, groups.get(group)));
    const keys = charts.map((c) => c.key).join("|");
    if (keys !== this.chartKeys) {
      // Which metrics share a chart changed (a new metric or scale): lay the charts out again.
      this.chartKeys = keys;
      this.lossPlots.clear();
      this.plots.replaceChildren(...charts.map((c) => {
        const plot = el("line-plot", {title: c.title, "x-label": "step", "data-curve": c.group, "data-metrics": c.key});
        this.lossPlots.set(c.key, plot);
        return plot;
      }));
    }
    for (const c of charts) {
      this.lossPlots.get(c.key).series = c.series.map(([name, points]) => ({name: name.split("/").slice(1).join("/") || name, points}));
    }
  }

  /** Why a "running" job is not running now: its worker stopped renewing the lease. */
  lost(j) {
    if (j.status !== "running" || !j.heartbeat_at) return "";
    const beat = pageData().heartbeat_seconds || 2;
    const now = new Date().toISOString();
    const silent = seconds(j.heartbeat_at, now);
    if (silent < Math.max(3 * beat, 10)) return "";
    const untilLease = j.lease_expires_at ? seconds(now, j.lease_expires_at) : 0;
    const retry = untilLease > 0
      ? `another worker resumes it from its last checkpoint after the lease ends, in about ${duration(untilLease)} (${when(j.lease_expires_at)})`
      : "its lease has ended: the next free worker resumes it from its last checkpoint";
    return `Worker lost: ${j.worker_id || "its worker"} has not reported for ${duration(silent)}; ${retry}.`;
  }

  cancel() {
    const j = this.job;
    const what = j.status === "running" ? "It stops at its next report; resume it later with Retry." : "It will not run.";
    if (!window.confirm(`Cancel job #${j.id} (${j.kind})? ${what}`)) return;
    this.act("cancel");
  }

  async act(action, body) {
    try {
      this.job = await api(`/api/v1/jobs/${this.jobId}/${action}`, {method: "POST", body});
      clearTimeout(this.timer);
      this.poll();
    } catch (error) {
      showError(this.errorBox, error);
    }
  }
}

customElements.define("job-launcher", JobLauncher);
customElements.define("job-list", JobList);
customElements.define("job-monitor", JobMonitor);
