// Contractor welfare: time on task per person, daily hour caps.
import {api, duration, el, every, showError, when} from "./api.js";

const errorBox = document.querySelector("[data-page-error]");
let editing = false;

function week(byDay) {
  const days = Object.keys(byDay).sort();
  const max = Math.max(3600, ...Object.values(byDay));
  return el("span", {class: "row", style: "gap:2px;align-items:end;height:24px"}, days.map((d) => el("span", {
    title: `${d}: ${duration(byDay[d])}`,
    style: `display:inline-block;width:8px;height:${Math.max(1, Math.round((byDay[d] / max) * 24))}px;background:#2f6fdf;opacity:${byDay[d] ? 1 : 0.2}`,
  })));
}

async function save(row, input) {
  showError(errorBox, null);
  const value = input.value.trim();
  try {
    await api(`/api/v1/welfare/contractors/${row.user_id}/cap`, {method: "PUT", body: {daily_hours: value === "" ? null : Number(value)}});
    editing = false;
    await refresh(true);
  } catch (error) { showError(errorBox, error); }
}

async function refresh(force = false) {
  if (editing && !force) return;
  const rows = await api("/api/v1/welfare/contractors");
  document.querySelector("[data-contractor-rows]").replaceChildren(...(rows.length ? rows.map((r) => {
    const input = el("input", {type: "number", min: 0.5, max: 24, step: 0.5, value: r.own_cap ? r.cap_hours : "",
      placeholder: r.cap_hours ? `${r.cap_hours} (default)` : "none", style: "width:7rem", "data-cap-input": r.user_id,
      "aria-label": `Daily limit in hours for ${r.username}`});
    input.addEventListener("focus", () => { editing = true; });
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
        el("button", {type: "button", "data-cap-save": r.user_id, onclick: () => save(r, input)}, "Save"))),
      el("td", {class: "small"}, when(r.last_active_at)));
  }) : [el("tr", {}, el("td", {colspan: 9, class: "muted"}, "No contractors yet."))]));
}

every(10_000, () => refresh().catch((error) => showError(errorBox, error)));
