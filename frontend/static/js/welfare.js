// <welfare-meter activity="record|sketch">: time on task, the break reminder, the daily limit.
//
// While the person is working (the page is visible and they used it in the last minute), it
// sends a heartbeat every few seconds; the server credits the time between heartbeats and
// answers with today's total, the limit and whether a break is due (backend/welfare.py).
// Over the limit it fires "welfare-cap" so the page stops handing out new work. A page pauses
// it with the data-paused attribute (the sketch page while it has no clip to show).
import {api, duration, pageData} from "./api.js";

const IDLE_AFTER_MS = 60_000;
const SNOOZE_MS = 10 * 60_000;

class WelfareMeter extends HTMLElement {
  connectedCallback() {
    this.activity = this.getAttribute("activity") || "record";
    this.lastInput = performance.now();
    this.snoozedUntil = 0;
    this.state = pageData().welfare || null;
    this.render();
    const touch = () => { this.lastInput = performance.now(); };
    for (const type of ["keydown", "pointerdown", "pointermove", "wheel"]) {
      window.addEventListener(type, touch, {passive: true, capture: true});
    }
    this.querySelector("[data-break-dismiss]")?.addEventListener("click", () => {
      this.snoozedUntil = performance.now() + SNOOZE_MS;
      this.render();
    });
    const seconds = this.state?.heartbeat_seconds || 15;
    this.timer = setInterval(() => this.beat(), seconds * 1000);
    this.beat();
  }

  disconnectedCallback() { clearInterval(this.timer); }

  /** Called by the page when the person does something that is work (a key, a stroke). */
  touch() { this.lastInput = performance.now(); }

  get working() {
    return document.visibilityState === "visible" && performance.now() - this.lastInput < IDLE_AFTER_MS
      && this.dataset.paused === undefined;
  }

  async beat() {
    if (!this.working) return;
    try {
      this.state = await api("/api/v1/welfare/heartbeat", {method: "POST", body: {activity: this.activity}});
      this.render();
    } catch { /* offline: time is credited again once heartbeats get through */ }
  }

  get overCap() { return Boolean(this.state?.over_cap); }

  render() {
    const s = this.state;
    if (!s) return;
    this.querySelector("[data-welfare-today]").textContent = duration(s.seconds_today);
    const cap = this.querySelector("[data-welfare-cap]");
    cap.textContent = s.cap_hours ? ` · limit ${s.cap_hours} h (${duration(s.remaining_seconds)} left)` : "";
    const reminder = this.querySelector("[data-break-reminder]");
    const due = s.break_due && performance.now() > this.snoozedUntil;
    reminder.hidden = !due;
    this.querySelector("[data-break-minutes]").textContent = Math.round(s.stretch_seconds / 60);
    this.querySelector("[data-cap-reached]").hidden = !s.over_cap;
    if (s.over_cap && !this.capFired) {
      this.capFired = true;
      this.dispatchEvent(new CustomEvent("welfare-cap", {bubbles: true, detail: s}));
    }
  }
}

customElements.define("welfare-meter", WelfareMeter);
