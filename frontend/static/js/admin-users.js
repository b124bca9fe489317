// Users (admins): create accounts, change roles, (de)activate, one-time sign-in links.
import {api, el, pageData, showError, when} from "./api.js";

const form = document.querySelector("[data-user-form]");
const errorBox = document.querySelector("[data-user-error]");
const roles = pageData().roles || [];

function reveal(label, secret) {
  document.querySelector("[data-user-secret-label]").textContent = label;
  document.querySelector("[data-user-secret]").textContent = secret;
  document.querySelector("[data-user-secret-box]").hidden = false;
}

async function change(user, body) {
  showError(errorBox, null);
  try { await api(`/api/v1/users/${user.id}`, {method: "PATCH", body}); await list(); } catch (error) { showError(errorBox, error); }
}

async function link(user) {
  showError(errorBox, null);
  try {
    const out = await api(`/api/v1/users/${user.id}/login-link`, {method: "POST"});
    reveal(`One-time sign-in link for ${user.username} (works once, for ${out.expires_in_hours} h):`, out.url);
  } catch (error) { showError(errorBox, error); }
}

async function list() {
  const page = await api("/api/v1/users?limit=500");
  document.querySelector("[data-user-rows]").replaceChildren(...page.items.map((u) => {
    const role = el("select", {"aria-label": `Role of ${u.username}`, "data-user-role-of": u.username},
      roles.map((r) => el("option", {value: r, selected: r === u.role}, r)));
    role.addEventListener("change", () => change(u, {role: role.value}));
    return el("tr", {"data-user-row": u.username},
      el("td", {}, el("strong", {}, u.username), el("span", {class: "small muted"}, ` #${u.id}`)),
      el("td", {}, role), el("td", {}, u.is_active ? "active" : "deactivated"), el("td", {}, when(u.created_at)),
      el("td", {}, el("button", {type: "button", onclick: () => change(u, {is_active: !u.is_active})}, u.is_active ? "Deactivate" : "Activate"),
        " ", u.is_active ? el("button", {type: "button", "data-user-link": u.username, onclick: () => link(u)}, "Sign-in link") : ""));
  }));
}

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  showError(errorBox, null);
  const body = {username: form.username.value, role: form.role.value};
  if (form.password.value) body.password = form.password.value;
  try {
    const created = await api("/api/v1/users", {method: "POST", body});
    if (created.password) reveal(`Password of ${created.user.username} (shown once):`, created.password);
    form.reset();
    await list();
  } catch (error) { showError(errorBox, error); }
});
list().catch((error) => showError(errorBox, error));
