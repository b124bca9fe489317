// Sign in; the session cookie is HttpOnly, the pages carry the CSRF token themselves.
import {pageData, showError} from "./api.js";

const form = document.querySelector("[data-login-form]");
const errorBox = document.querySelector("[data-login-error]");
const next = pageData().next || "/";

form?.addEventListener("submit", async (event) => {
  event.preventDefault();
  const once = form.dataset.once;
  const body = once ? {token: once} : {username: form.username.value, password: form.password.value};
  const response = await fetch(once ? "/api/v1/auth/login-link" : "/api/v1/auth/login", {
    method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body),
  });
  const data = await response.json().catch(() => ({}));
  if (response.ok) {
    window.location.assign(next);
  } else {
    showError(errorBox, {message: data.error?.message || "Sign-in failed.", code: data.error?.code});
  }
});
