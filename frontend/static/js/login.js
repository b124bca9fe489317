// Sign in; the session cookie is HttpOnly, the pages carry the CSRF token themselves.
import {pageData, showError} from "./api.js";

const form = document.querySelector("[data-login-form]");
const errorBox = document.querySelector("[data-login-error]");
const next = pageData().next || "/";

// Checking a password takes the server most of a second (argon2) and longer under load:
// the button says it is working, and a second press does not send a second request.
function busy(on) {
  const button = form.querySelector("[data-login-submit]");
  button.dataset.label ??= button.textContent;
  button.disabled = on;
  button.setAttribute("aria-busy", String(on));
  button.textContent = on ? "Signing in…" : button.dataset.label;
  form.toggleAttribute("data-busy", on);
}

form?.addEventListener("submit", async (event) => {
  event.preventDefault();
  if (form.hasAttribute("data-busy")) return;
  showError(errorBox, null);
  busy(true);
  const once = form.dataset.once;
  const body = once ? {token: once} : {username: form.username.value, password: form.password.value};
  let response;
  try {
    response = await fetch(once ? "/api/v1/auth/login-link" : "/api/v1/auth/login", {
      method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body),
    });
  } catch {
    busy(false);
    showError(errorBox, {message: "The server cannot be reached; try again in a moment.", code: "network_error"});
    return;
  }
  const data = await response.json().catch(() => ({}));
  if (response.ok) {
    window.location.assign(next); // stays busy until the next page replaces this one
  } else {
    busy(false);
    showError(errorBox, {message: data.error?.message || "Sign-in failed.", code: data.error?.code});
  }
});
