// Shared helpers: the API client (CSRF header, the one error shape), page data, DOM helpers.

/** An API error in the service's one error shape: status, code, message, details. */
export class ApiError extends Error {
  constructor(status, code, message, details = null, requestId = null) {
    super(message);
    this.status = status;
    this.code = code;
    this.details = details;
    this.requestId = requestId;
  }
}

/** True for failures that a retry may fix (network down, server restarting). */
export function isTransient(error) {
  return !(error instanceof ApiError) || error.status >= 500 || error.status === 0;
}

let csrf = document.querySelector('meta[name="csrf-token"]')?.content || null;

/** The CSRF token of this browser session (refreshed from /api/v1/me when it changed). */
export function csrfToken() {
  return csrf;
}

async function refreshCsrf() {
  const response = await fetch("/api/v1/me", {credentials: "same-origin"});
  if (response.ok) csrf = (await response.json()).csrf_token;
}

/**
 * Call the API. `body` is sent as JSON; state-changing requests carry X-CSRF-Token.
 * Resolves with the parsed JSON (null for 204); rejects with ApiError (status 0: network).
 */
export async function api(path, {method = "GET", body, headers = {}, retryCsrf = true, signal} = {}) {
  const init = {method, headers: {...headers}, credentials: "same-origin", signal};
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  if (method !== "GET" && method !== "HEAD" && csrf) init.headers["X-CSRF-Token"] = csrf;
  let response;
  try {
    response = await fetch(path, init);
  } catch (error) {
    if (error.name === "AbortError") throw error;
    throw new ApiError(0, "network_error", "The server cannot be reached; retrying.");
  }
  if (response.status === 204) return null;
  let data = null;
  const text = await response.text();
  try { data = text ? JSON.parse(text) : null; } catch { data = null; }
  if (!response.ok) {
    const e = data?.error;
    if (response.status === 403 && e?.code === "csrf_failed" && retryCsrf) {
      await refreshCsrf();
      return api(path, {method, body, headers, retryCsrf: false, signal});
    }
    throw new ApiError(response.status, e?.code || "http_error",
      e?.message || `${response.status} ${response.statusText}`, e?.details, data?.request_id);
  }
  return data;
}

/** The data the server rendered into the page once (`|tojson`). */
export function pageData() {
  const node = document.querySelector("script[data-page-data]");
  return node ? JSON.parse(node.textContent) : {};
}

/** Build an element: el("a", {href: "/x", "data-y": 1}, "text", child, ...). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "class") node.className = value;
    else if (key.startsWith("on") && typeof value === "function") node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

/** "1:05" from seconds. */
export function clock(seconds) {
  const s = Math.max(0, Math.floor(seconds));
  return `${Math.floor(s / 60)}:${String(s % 60).padStart(2, "0")}`;
}

/** "2 h 05 min" / "12 min" / "40 s" from seconds (under a minute, "0 min" would hide work). */
export function duration(seconds) {
  if (seconds > 0 && seconds < 59.5) return `${Math.round(seconds)} s`;
  const m = Math.round(Math.max(0, seconds) / 60);
  if (m < 60) return `${m} min`;
  return `${Math.floor(m / 60)} h ${String(m % 60).padStart(2, "0")} min`;
}

/** A short local date-time from an ISO string. */
export function when(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return d.toLocaleString(undefined, {month: "short", day: "numeric", hour: "2-digit", minute: "2-digit"});
}

/** Show an error (ApiError or Error) in a [role=alert] element. */
export function showError(node, error) {
  if (!node) return;
  if (!error) { node.hidden = true; node.textContent = ""; delete node.dataset.errorCode; return; }
  // The words for people; the machine code stays on the node for support and tests.
  node.textContent = error.message;
  if (error.code) node.dataset.errorCode = error.code;
  node.hidden = false;
}

/** p-th percentile (0-100) of numbers, nearest rank. */
export function percentile(values, p) {
  if (!values.length) return NaN;
  const sorted = [...values].sort((a, b) => a - b);
  const rank = Math.min(sorted.length - 1, Math.max(0, Math.ceil((p / 100) * sorted.length) - 1));
  return sorted[rank];
}

/** Poll `fn` every `ms` while the page is visible; returns a stop function. */
export function every(ms, fn) {
  let timer = null;
  let stopped = false;
  const tick = async () => {
    if (stopped) return;
    if (document.visibilityState === "visible") {
      try { await fn(); } catch (error) { console.warn(error); }
    }
    if (!stopped) timer = setTimeout(tick, ms);
  };
  tick();
  return () => { stopped = true; clearTimeout(timer); };
}
