// Runs on every page: the sign-out button.
import {api} from "./api.js";

document.querySelector("[data-logout]")?.addEventListener("click", async () => {
  try { await api("/api/v1/auth/logout", {method: "POST"}); } catch { /* signed out anyway */ }
  window.location.assign("/login");
});
