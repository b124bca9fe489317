// API tokens: create (the secret is shown once), list, revoke.
import {api, el, showError, when} from "./api.js";

const form = document.querySelector("[data-token-form]");
const errorBox = document.querySelector("[data-token-error]");

async function list() {
  const page = await api("/api/v1/tokens?limit=200");
  const now = Date.now();
  document.querySelector("[data-token-rows]").replaceChildren(...(page.items.length ? page.items.map((t) => {
    const expired = t.expires_at && new Date(t.expires_at).getTime() < now;
    const status = t.revoked_at ? "revoked" : expired ? "expired" : "active";
    return el("tr", {"data-token-row": t.id, "data-token-status": status},
      el("td", {}, t.name || "–"), el("td", {}, el("code", {}, t.prefix)), el("td", {}, t.scopes.join(", ")),
      el("td", {}, when(t.created_at)), el("td", {}, when(t.expires_at)), el("td", {}, when(t.last_used_at)),
      el("td", {}, status),
      el("td", {}, status === "active" ? el("button", {type: "button", class: "danger", "data-token-revoke": t.id, onclick: () => revoke(t)}, "Revoke") : ""));
  }) : [el("tr", {}, el("td", {colspan: 8, class: "empty-state", "data-empty": true}, "No tokens yet: create one with the form above."))]));
}

async function revoke(t) {
  if (!window.confirm(`Revoke token ${t.prefix}…? Programs using it stop working at once.`)) return;
  try { await api(`/api/v1/tokens/${t.id}`, {method: "DELETE"}); await list(); } catch (error) { showError(errorBox, error); }
}

/** Show a new token's secret once; null hides the last one (a new attempt is not it). */
function showSecret(secret) {
  document.querySelector("[data-token-secret]").textContent = secret || "";
  document.querySelector("[data-token-secret-box]").hidden = !secret;
}

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  showError(errorBox, null);
  showSecret(null);
  const scopes = [...form.querySelectorAll("input[name=scopes]:checked")].map((i) => i.value);
  if (!scopes.length) {
    showError(errorBox, new Error("Tick at least one scope: a token without scopes can do nothing."));
    form.querySelector("input[name=scopes]")?.focus();
    return;
  }
  try {
    const created = await api("/api/v1/tokens", {method: "POST", body: {name: form.name.value, scopes, days: Number(form.days.value)}});
    showSecret(created.secret);
    form.name.value = "";
    await list();
  } catch (error) { showError(errorBox, error); }
});
list().catch((error) => showError(errorBox, error));

const passwordForm = document.querySelector("[data-password-form]");
passwordForm?.addEventListener("submit", async (event) => {
  event.preventDefault();
  const errorNode = document.querySelector("[data-password-error]");
  showError(errorNode, null);
  const body = {new_password: passwordForm.new_password.value};
  if (passwordForm.current_password) body.current_password = passwordForm.current_password.value;
  try {
    await api("/api/v1/me/password", {method: "POST", body});
    passwordForm.reset();
    document.querySelector("[data-password-done]").hidden = false;
  } catch (error) { showError(errorNode, error); }
});
