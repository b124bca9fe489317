// Users (admins): create accounts, change roles, (de)activate, one-time sign-in links.
import {api, el, pageData, showError, when} from "./api.js";

const form = document.querySelector("[data-user-form]");
const errorBox = document.querySelector("[data-user-error]");
const roles = pageData().roles || [];

const handover = {
  box: document.querySelector("[data-user-secret-box]"),
  label: document.querySelector("[data-user-secret-label]"),
  secret: document.querySelector("[data-user-secret]"),
  copy: document.querySelector("[data-user-secret-copy]"),
  copied: document.querySelector("[data-user-secret-copied]"),
};

// The hand-over panel shows what the last action gave, and only that: a new action or any
// error clears it first, so a password is never shown beside the wrong account.
function reveal(label, secret = null, who = "") {
  handover.label.textContent = label;
  handover.secret.textContent = secret || "";
  handover.secret.parentElement.hidden = !secret;
  handover.copy.hidden = !secret;
  handover.copied.hidden = true;
  handover.box.dataset.userSecretFor = who;
  handover.box.hidden = false;
}

function clearHandover() {
  handover.box.hidden = true;
  handover.label.textContent = "";
  handover.secret.textContent = "";
  handover.box.dataset.userSecretFor = "";
}

handover.copy.addEventListener("click", async () => {
  const text = handover.secret.textContent;
  try {
    await navigator.clipboard.writeText(text);
  } catch {
    // No clipboard permission (an http:// address that is not localhost): select the text
    // and let the older copy command try, so Ctrl+C is one key away at worst.
    getSelection().selectAllChildren(handover.secret);
    document.execCommand("copy");
  }
  handover.copied.hidden = false;
});

async function change(user, body, rowError) {
  clearHandover();
  showError(errorBox, null);
  showError(rowError, null);
  try {
    await api(`/api/v1/users/${user.id}`, {method: "PATCH", body});
    await list();
    return true;
  } catch (error) {
    showError(rowError, error);
    return false;
  }
}

async function link(user, rowError) {
  clearHandover();
  showError(errorBox, null);
  showError(rowError, null);
  try {
    const out = await api(`/api/v1/users/${user.id}/login-link`, {method: "POST"});
    reveal(`One-time sign-in link for ${user.username} (works once, for ${out.expires_in_hours} h):`, out.url, user.username);
  } catch (error) { showError(rowError, error); }
}

// A role changes only on its row's Save button, never on the select alone: arrow keys on a
// focused select fire "change" at every press, and the next option down may be "admin".
function roleCell(user, rowError) {
  const role = el("select", {"aria-label": `Role of ${user.username}`, "data-user-role-of": user.username},
    roles.map((r) => el("option", {value: r, selected: r === user.role}, r)));
  const save = el("button", {type: "button", disabled: true, "data-user-role-save": user.username}, "Save role");
  role.addEventListener("change", () => { save.disabled = role.value === user.role; });
  save.addEventListener("click", async () => {
    save.disabled = true;
    if (!(await change(user, {role: role.value}, rowError))) {
      role.value = user.role; // refused: show the role the account still has
    }
  });
  return el("td", {}, role, " ", save);
}

function activeButton(user, rowError) {
  const label = user.is_active ? "Deactivate" : "Activate";
  return el("button", {type: "button", "data-user-active": user.username, onclick: () => {
    if (user.is_active && !window.confirm(`Deactivate ${user.username}? They are signed out and cannot sign in until activated again.`)) return;
    change(user, {is_active: !user.is_active}, rowError);
  }}, label);
}

async function list() {
  const page = await api("/api/v1/users?limit=500");
  document.querySelector("[data-user-rows]").replaceChildren(...page.items.map((u) => {
    const rowError = el("p", {class: "error-text small", role: "alert", "data-user-row-error": u.username, hidden: true});
    return el("tr", {"data-user-row": u.username},
      el("td", {}, el("strong", {}, u.username), el("span", {class: "small muted"}, ` #${u.id}`)),
      roleCell(u, rowError), el("td", {}, u.is_active ? "active" : "deactivated"), el("td", {}, when(u.created_at)),
      el("td", {}, activeButton(u, rowError),
        " ", u.is_active ? el("button", {type: "button", "data-user-link": u.username, onclick: () => link(u, rowError)}, "Sign-in link") : "",
        rowError));
  }));
}

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  clearHandover();
  showError(errorBox, null);
  const body = {username: form.username.value, role: form.role.value};
  if (form.password.value) body.password = form.password.value;
  try {
    const created = await api("/api/v1/users", {method: "POST", body});
    const name = created.user.username;
    if (created.password) reveal(`Created ${name}. Their password (shown once):`, created.password, name);
    else reveal(`Created ${name} with the password you typed; hand it over yourself.`, null, name);
    form.reset();
    await list();
  } catch (error) { showError(errorBox, error); }
});
// Say what a username may contain instead of the browser's bare "match the requested format".
const nameInput = form.username;
nameInput.addEventListener("input", () => nameInput.setCustomValidity(""));
nameInput.addEventListener("invalid", () => {
  if (nameInput.validity.patternMismatch) {
    nameInput.setCustomValidity("Use only letters, digits, dots (.), underscores (_) and hyphens (-): no spaces or @.");
  }
});
list().catch((error) => showError(errorBox, error));
