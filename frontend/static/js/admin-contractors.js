// Contractor welfare: time on task per person, daily hour caps.
import {api, duration, el, every, pageData, showError, when} from "./api.js";

const errorBox = document.querySelector("[data-page-error]");
const defaultCap = pageData().default_cap_hours || null;
let editing = false;

/**
 * The last 7 days' time on task as a mini bar chart on a visible track: a day without work is
 * a grey stub, a day with work at least 3 px tall (a few minutes beside an hour's scale
 * would otherwise be a 1 px line). A row the API answered without days (a cap change) still
 * gets the 7 days, empty.
 */
function week(byDay = {}) {
  let days = Object.keys(byDay).sort();
  if (!days.length) {
    const today = Date.now();
    days = [...Array(7)].map((_, i) => new Date(today - (6 - i) * 86400e3).toISOString().slice(0, 10));
  }
  const max = Math.max(3600, ...days.map((d) => byDay[d] || 0));
  return el("span", {class: "week-chart", role: "img", "data-week": true,
    "aria-label": `last ${days.length} days: ${days.map((d) => duration(byDay[d] || 0)).join(", ")}`,
    style: "display:inline-flex;gap:2px;align-items:flex-end;height:26px;padding:1px 2px;background:#f1f3f7;border-bottom:1px solid #b9c0cc"},
  days.map((d) => el("span", {
    title: `${d}: ${duration(byDay[d] || 0)}`, "data-week-day": d,
    style: `display:inline-block;width:8px;height:${byDay[d] ? Math.max(3, Math.round((byDay[d] / max) * 24)) : 2}px;background:${byDay[d] ? "#2f6fdf" : "#c3c9d4"}`,
  })));
}

/** Why the browser refuses the limit typed in, read from the input's own min, max and step. */
function refusal(input) {
  const v = input.validity;
  if (v.valid) return null;
  if (v.badInput) return "Enter the limit as a number of hours, e.g. 2.5, or leave it empty for the default.";
  if (v.rangeUnderflow || v.rangeOverflow) {
    return `A daily limit is between ${input.min} and ${input.max} hours (you entered ${input.value}); leave it empty for the default.`;
  }
  if (v.stepMismatch) return `Use steps of ${input.step} hours (e.g. 2.25), or leave it empty for the default.`;
  return input.validationMessage;
}

async function save(row, input) {
  showError(errorBox, null);
  const problem = refusal(input);
  if (problem) {
    input.setCustomValidity(problem);
    input.reportValidity();
    showError(errorBox, new Error(`${row.username}: ${problem}`));
    return;
  }
  const value = input.value.trim();
  try {
    await api(`/api/v1/welfare/contractors/${row.user_id}/cap`, {method: "PUT", body: {daily_hours: value === "" ? null : Number(value)}});
    editing = false;
    await refresh(true);
  } catch (error) { showError(errorBox, error); }
}

/** Whose limit applies: the person's own (clearing it restores the default) or the default. */
function capNote(r) {
  if (r.own_cap) return `own limit${defaultCap ? ` (default ${defaultCap} h)` : ""}; clear it for the default`;
  return defaultCap ? `the default, ${defaultCap} h` : "no limit (no default set)";
}

async function refresh(force = false) {
  if (editing && !force) return;
  const rows = await api("/api/v1/welfare/contractors");
  document.querySelector("[data-contractor-rows]").replaceChildren(...(rows.length ? rows.map((r) => {
    const input = el("input", {type: "number", min: 0.5, max: 24, step: 0.25, value: r.own_cap ? r.cap_hours : "",
      placeholder: defaultCap ? `${defaultCap} (default)` : "none (default)", style: "width:7rem", "data-cap-input": r.user_id,
      "aria-label": `Daily limit in hours for ${r.username}`});
    input.addEventListener("focus", () => { editing = true; });
    // The custom message set on Save stays until the value changes.
    input.addEventListener("input", () => input.setCustomValidity(""));
    input.addEventListener("keydown", (e) => { if (e.key === "Enter") save(r, input); });
    const over = r.cap_hours && r.seconds_today >= r.cap_hours * 3600;
    return el("tr", {"data-contractor-row": r.username},
      el("td", {}, el("strong", {}, r.username), el("span", {class: "small muted"}, ` ${r.role}${r.is_active ? "" : " (inactive)"}`)),
      el("td", {class: "num", style: over ? "color:var(--danger);font-weight:600" : ""}, duration(r.seconds_today)),
      el("td", {class: "num"}, duration(r.by_activity_today.record || 0)),
      el("td", {class: "num"}, duration(r.by_activity_today.sketch || 0)),
      el("td", {}, week(r.seconds_by_day)),
      el("td", {class: "num"}, r.demonstrations_today), el("td", {class: "num"}, r.sketches_today),
      el("td", {}, el("span", {class: "row", style: "gap:.3rem"}, input,
        el("button", {type: "button", "data-cap-save": r.user_id, onclick: () => save(r, input)}, "Save")),
        el("div", {class: "small muted", "data-cap-kind": r.own_cap ? "own" : "default"}, capNote(r))),
      el("td", {class: "small"}, when(r.last_active_at)));
  }) : [el("tr", {}, el("td", {colspan: 9, class: "empty-state", "data-empty": true}, "No contractors yet: add accounts with the contractor role."))]));
}

every(10_000, () => refresh().catch((error) => showError(errorBox, error)));
