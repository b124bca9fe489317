// <reward-sketch>: draw a reward sketch over a clip from the sketch queue.
//
// The clip is drawn on a canvas from its sprite sheet (frame-exact; video seeking is not).
// Moving the pointer over the sketch area scrubs to the frame under it, forwards and
// backwards; press and drag draws (Pointer Events with pointer capture, so a stroke goes on
// past the edge); drawing over a part replaces it. The scale reads -10..10 as in the paper,
// stored as -1..1. Submit is possible once every frame has a value; the sketch goes to the
// outbox (IndexedDB) first and the next clip loads at once.
import {ApiError, api, clock, isTransient, pageData, showError} from "./api.js";
import {Outbox} from "./outbox.js";

const GUIDES = [0, 0.25, 0.5, 0.75, 1.0]; // 0, 2.5, 5, 7.5, 10 on the displayed scale
const KEY_STEP = 0.25;
const POLL_EMPTY_MS = 10_000;
const RETRY_MS = 3_000;
const STROKE = "#2f6fdf";

export class RewardSketch extends HTMLElement {
  connectedCallback() {
    const data = pageData();
    this.guidelineSeconds = data.guideline_seconds || 120;
    this.leaseMinutes = data.lease_minutes || 10;
    this.video = this.querySelector("[data-sketch-video]");
    this.videoCtx = this.video.getContext("2d");
    this.area = this.querySelector("[data-sketch-area]");
    this.ctx = this.area.getContext("2d");
    this.errorBox = this.querySelector("[data-sketch-error]");
    this.submitButton = this.querySelector("[data-sketch-submit]");
    this.work = this.querySelector("[data-sketch-work]");
    this.why = this.querySelector("[data-sketch-submit-why]");
    this.hint = null; // a one-off explanation of a key that did nothing, until the next edit
    this.clip = null;
    this.values = new Float64Array(0);
    this.undoStack = [];
    this.frame = 0;
    this.drawing = null;
    this.blocked = false;
    this.outbox = new Outbox(data.user?.id);
    this.outboxClipIds = new Set();
    this.outbox.addEventListener("change", (e) => this.onOutbox(e.detail));
    this.outbox.addEventListener("sent", () => this.setConnection("open", "connected"));
    this.outbox.addEventListener("offline", (e) => this.setConnection("offline", e.detail.message));
    this.outbox.addEventListener("failed", (e) => showError(this.errorBox, new ApiError(
      e.detail.error.status, e.detail.error.code,
      `A sketch of clip ${e.detail.item.clipId} could not be delivered: ${e.detail.error.message}`)));

    this.area.addEventListener("pointerdown", (e) => this.onPointerDown(e));
    this.area.addEventListener("pointermove", (e) => this.onPointerMove(e));
    this.area.addEventListener("pointerup", (e) => this.onPointerUp(e));
    this.area.addEventListener("pointercancel", (e) => this.onPointerUp(e));
    this.area.addEventListener("keydown", (e) => this.onAreaKey(e));
    this.addEventListener("keydown", (e) => this.onKey(e));
    this.querySelector("[data-sketch-undo]").addEventListener("click", () => this.undo());
    this.querySelector("[data-sketch-clear]").addEventListener("click", () => this.clear());
    this.submitButton.addEventListener("click", () => this.submit());
    document.addEventListener("welfare-cap", () => {
      this.blocked = true;
      showError(this.errorBox, {message: "You have reached today's working limit. Finished sketches are still sent."});
    });
    new ResizeObserver(() => this.resize()).observe(this.area);
    this.timer = setInterval(() => this.renderTimer(), 250);
    this.resize();
    // Until the outbox has been read the page says so (not "all sent": it may hold sketches
    // from a closed tab).
    this.outbox.changed().catch((error) => {
      this.querySelector("[data-outbox]").textContent = "could not read this browser's unsent sketches";
      showError(this.errorBox, {message: `Could not read the sketches kept in this browser: ${error.message}`});
    });
    this.outbox.drain().then(() => this.loadNext());
  }

  disconnectedCallback() { clearInterval(this.timer); clearInterval(this.renewTimer); }

  // -- the queue ----------------------------------------------------------------------------

  setConnection(state, label) {
    this.querySelector("[data-connection]").dataset.connection = state;
    this.querySelector("[data-connection-label]").textContent = label;
  }

  async loadNext() {
    clearTimeout(this.loadTimer);
    clearInterval(this.renewTimer);
    if (this.blocked) return;
    let assignment;
    try {
      assignment = await api("/api/v1/sketch-queue/next");
      this.setConnection("open", "connected");
    } catch (error) {
      if (error.code === "daily_cap_reached") {
        this.blocked = true;
        this.showClip(null);
        showError(this.errorBox, error);
        return;
      }
      if (isTransient(error)) this.setConnection("offline", "server unreachable; retrying");
      else showError(this.errorBox, error);
      this.loadTimer = setTimeout(() => this.loadNext(), RETRY_MS);
      return;
    }
    if (assignment === null) {
      this.showClip(null);
      this.loadTimer = setTimeout(() => this.loadNext(), POLL_EMPTY_MS);
      return;
    }
    if (this.outboxClipIds.has(assignment.clip_id)) {
      // Its sketch is in the outbox and not acknowledged yet: send it, then ask again.
      await this.outbox.drain();
      this.loadTimer = setTimeout(() => this.loadNext(), this.outboxClipIds.has(assignment.clip_id) ? RETRY_MS : 0);
      return;
    }
    const sprite = new Image();
    sprite.src = assignment.clip.sprite.url;
    try {
      await sprite.decode();
    } catch {
      this.setConnection("offline", "could not load the clip; retrying");
      this.loadTimer = setTimeout(() => this.loadNext(), RETRY_MS);
      return;
    }
    this.assignment = assignment;
    this.sprite = sprite;
    this.showClip(assignment.clip);
    this.renewTimer = setInterval(() => this.renew(), (this.leaseMinutes * 60_000) / 2);
  }

  async renew() {
    if (!this.assignment) return;
    try {
      const renewed = await api(this.assignment.renew_url, {method: "POST"});
      this.assignment.expires_at = renewed.expires_at;
    } catch (error) {
      if (!isTransient(error)) showError(this.errorBox, error);
    }
  }

  showClip(clip) {
    this.clip = clip;
    // Waiting for a clip is not time on task: the meter counts only while one is shown.
    document.querySelector("welfare-meter")?.toggleAttribute("data-paused", !clip);
    const empty = this.querySelector("[data-sketch-empty]");
    empty.hidden = Boolean(clip) || this.blocked;
    // No clip: no drawing area, video or buttons that look usable and do nothing.
    this.work.hidden = !clip;
    this.hint = null;
    this.dataset.clipId = clip ? clip.id : "";
    this.values = new Float64Array(clip ? clip.length : 0).fill(NaN);
    this.undoStack = [];
    this.frame = 0;
    this.startedAt = performance.now();
    this.querySelector("[data-sketch-clip-label]").textContent = clip
      ? `Clip ${clip.id} · ${clip.length} frames` : "No clip";
    if (clip) showError(this.errorBox, null);
    this.drawFrame(0);
    this.render();
  }

  // -- pointer ------------------------------------------------------------------------------

  resize() {
    const ratio = window.devicePixelRatio || 1;
    const rect = this.area.getBoundingClientRect();
    this.width = Math.max(1, rect.width);
    this.height = Math.max(1, rect.height);
    this.area.width = Math.round(this.width * ratio);
    this.area.height = Math.round(this.height * ratio);
    this.ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    this.render();
  }

  position(event) {
    const rect = this.area.getBoundingClientRect();
    const x = event.clientX - rect.left;
    const y = event.clientY - rect.top;
    const n = this.values.length;
    const frame = Math.min(n - 1, Math.max(0, Math.floor((x / rect.width) * n)));
    const value = Math.min(1, Math.max(-1, 1 - (2 * y) / rect.height));
    return {frame, value};
  }

  onPointerDown(event) {
    if (!this.clip || event.button !== 0) return;
    event.preventDefault();
    this.area.focus();
    this.area.setPointerCapture(event.pointerId);
    this.pushUndo();
    const {frame, value} = this.position(event);
    this.drawing = {pointerId: event.pointerId, frame, value};
    this.values[frame] = value;
    this.drawFrame(frame);
    this.render();
  }

  onPointerMove(event) {
    if (!this.clip) return;
    const events = this.drawing && event.getCoalescedEvents ? event.getCoalescedEvents() : [event];
    for (const e of events.length ? events : [event]) {
      const {frame, value} = this.position(e);
      if (this.drawing && e.pointerId === this.drawing.pointerId) this.strokeTo(frame, value);
      this.drawFrame(frame);
    }
    this.render();
  }

  onPointerUp(event) {
    if (this.drawing && event.pointerId === this.drawing.pointerId) {
      this.drawing = null;
      this.render();
    }
  }

  /** Fill every frame between the stroke's last point and this one (fast strokes skip frames). */
  strokeTo(frame, value) {
    const from = this.drawing;
    const span = Math.abs(frame - from.frame);
    const dir = Math.sign(frame - from.frame);
    for (let k = 1; k <= span; k++) {
      this.values[from.frame + dir * k] = from.value + ((value - from.value) * k) / span;
    }
    this.values[frame] = value;
    this.drawing = {...from, frame, value};
  }

  // -- keyboard -----------------------------------------------------------------------------

  onAreaKey(event) {
    if (!this.clip) return;
    const n = this.values.length;
    let handled = true;
    if (event.code === "ArrowLeft" || event.code === "ArrowRight") {
      const step = event.code === "ArrowRight" ? 1 : -1;
      const carry = this.values[this.frame];
      const next = Math.min(n - 1, Math.max(0, this.frame + step));
      if (event.shiftKey && Number.isFinite(carry)) {
        this.pushUndo();
        this.values[next] = carry; // Shift+arrow: carry the value along
        this.hint = null;
      } else if (event.shiftKey) {
        this.hint = "Shift+arrow carries this frame's value along, and this frame has none yet: set one with ↑ or ↓ first.";
      }
      this.drawFrame(next);
    } else if (event.code === "ArrowUp" || event.code === "ArrowDown") {
      this.pushUndo();
      this.hint = null;
      const current = Number.isFinite(this.values[this.frame]) ? this.values[this.frame] : 0;
      const step = event.code === "ArrowUp" ? KEY_STEP : -KEY_STEP;
      // The paper: nothing between 0 and -10, so one step down from 0 is -10.
      let value = current + step;
      if (step < 0 && current <= 0) value = -1;
      if (step > 0 && current < 0) value = 0;
      this.values[this.frame] = Math.min(1, Math.max(-1, value));
    } else if (event.code === "Home") {
      this.drawFrame(0);
    } else if (event.code === "End") {
      this.drawFrame(n - 1);
    } else {
      handled = false;
    }
    if (handled) { event.preventDefault(); this.render(); }
  }

  onKey(event) {
    if (event.target.closest("input, textarea, select")) return;
    if (event.code === "KeyU" || ((event.ctrlKey || event.metaKey) && event.code === "KeyZ")) {
      event.preventDefault(); this.undo();
    } else if (event.code === "KeyC" && !event.ctrlKey && !event.metaKey) {
      event.preventDefault(); this.clear();
    } else if (event.code === "Enter" && event.target === this.area) {
      event.preventDefault(); this.submit();
    }
  }

  // -- editing ------------------------------------------------------------------------------

  pushUndo() {
    this.hint = null; // an edit answers the hint
    this.undoStack.push(Float64Array.from(this.values));
    if (this.undoStack.length > 200) this.undoStack.shift();
  }

  undo() {
    const previous = this.undoStack.pop();
    if (previous) { this.values = previous; this.render(); }
  }

  clear() {
    if (!this.clip) return;
    this.pushUndo();
    this.values = new Float64Array(this.values.length).fill(NaN);
    this.render();
  }

  get complete() {
    return this.values.length > 0 && this.values.every(Number.isFinite);
  }

  async submit() {
    if (!this.clip) return;
    if (!this.complete) {
      // Enter on an unfinished sketch: say why nothing happened, where the eye is.
      this.why.classList.add("flash");
      setTimeout(() => this.why.classList.remove("flash"), 1200);
      return;
    }
    const clip = this.clip;
    const item = {
      key: crypto.randomUUID(),
      clipId: clip.id,
      url: this.assignment.submit_url,
      values: Array.from(this.values, (v) => Math.round(v * 1e6) / 1e6),
      timeSpent: Math.round((performance.now() - this.startedAt) / 100) / 10,
      createdAt: Date.now(),
    };
    this.submitButton.disabled = true;
    try {
      await this.outbox.add(item); // durable before we move on
    } catch (error) {
      showError(this.errorBox, {message: `Could not keep the sketch in this browser: ${error.message}`});
      this.submitButton.disabled = false;
      return;
    }
    this.dispatchEvent(new CustomEvent("sketch-queued", {bubbles: true, detail: item}));
    this.showClip(null);
    this.querySelector("[data-sketch-clip-label]").textContent = "Loading the next clip…";
    await this.outbox.drain();
    this.loadNext();
  }

  onOutbox({pending, failed, clipIds}) {
    this.outboxClipIds = new Set(clipIds);
    const node = this.querySelector("[data-outbox]");
    node.dataset.outboxCount = String(pending);
    node.dataset.outboxFailed = String(failed.length);
    node.textContent = pending
      ? `${pending} sketch${pending === 1 ? "" : "es"} waiting to be sent`
      : failed.length ? `${failed.length} not delivered` : "all sketches sent";
    node.classList.toggle("waiting", pending > 0);
  }

  // -- drawing ------------------------------------------------------------------------------

  drawFrame(index) {
    this.frame = index;
    this.dataset.frame = String(index);
    const ctx = this.videoCtx;
    if (!this.clip || !this.sprite) {
      ctx.fillStyle = "#20242c";
      ctx.fillRect(0, 0, this.video.width, this.video.height);
      return;
    }
    const {columns, frame_width: w, frame_height: h} = this.clip.sprite;
    if (this.video.width !== w) { this.video.width = w; this.video.height = h; }
    ctx.drawImage(this.sprite, (index % columns) * w, Math.floor(index / columns) * h, w, h, 0, 0, w, h);
    this.render();
  }

  render() {
    const ctx = this.ctx;
    const W = this.width || 1;
    const H = this.height || 1;
    const n = this.values.length;
    const yOf = (v) => ((1 - v) / 2) * H;
    const xOf = (i) => ((i + 0.5) / Math.max(n, 1)) * W;
    ctx.clearRect(0, 0, W, H);
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, W, H);
    if (n) {
      ctx.fillStyle = "#eef1f6"; // frames still without a value
      for (let i = 0; i < n; i++) {
        if (!Number.isFinite(this.values[i])) ctx.fillRect((i / n) * W, 0, W / n + 0.5, H);
      }
    }
    for (const g of GUIDES) {
      ctx.strokeStyle = g === 0 ? "#8a93a6" : "#c9cfda";
      ctx.lineWidth = g === 0 ? 1.5 : 1;
      ctx.setLineDash(g === 0 ? [] : [4, 4]);
      ctx.beginPath();
      ctx.moveTo(0, yOf(g));
      ctx.lineTo(W, yOf(g));
      ctx.stroke();
    }
    ctx.setLineDash([]);
    ctx.fillStyle = "rgba(220, 60, 60, 0.08)"; // -10 zone
    ctx.fillRect(0, yOf(-0.9), W, H - yOf(-0.9));
    if (n) {
      ctx.strokeStyle = "rgba(30, 35, 48, 0.35)";
      ctx.beginPath();
      ctx.moveTo(xOf(this.frame), 0);
      ctx.lineTo(xOf(this.frame), H);
      ctx.stroke();
      ctx.strokeStyle = STROKE;
      ctx.fillStyle = STROKE;
      ctx.lineWidth = 3;
      ctx.beginPath();
      let open = false;
      for (let i = 0; i < n; i++) {
        const v = this.values[i];
        if (!Number.isFinite(v)) { open = false; continue; }
        if (open) ctx.lineTo(xOf(i), yOf(v)); else ctx.moveTo(xOf(i), yOf(v));
        open = true;
      }
      ctx.stroke();
      for (let i = 0; i < n; i++) {
        const v = this.values[i];
        if (Number.isFinite(v) && (i === 0 || !Number.isFinite(this.values[i - 1]))
            && (i === n - 1 || !Number.isFinite(this.values[i + 1]))) {
          ctx.beginPath();
          ctx.arc(xOf(i), yOf(v), 3, 0, 2 * Math.PI);
          ctx.fill();
        }
      }
    }
    const filled = this.values.filter(Number.isFinite).length;
    this.dataset.filled = String(filled);
    this.querySelector("[data-sketch-coverage]").textContent = `${filled} of ${n} frames sketched`;
    this.submitButton.disabled = !this.complete;
    const missing = n - filled;
    let why = "";
    if (this.hint) why = this.hint;
    else if (n && missing) {
      why = filled
        ? `Submit needs a value on every frame: ${missing} of ${n} frames have none yet (the gaps in the line).`
        : `Submit needs a value on every frame: draw across the whole clip, or set values with ↑ and ↓.`;
    }
    this.why.textContent = why;
    this.why.dataset.complete = String(this.complete);
    const v = this.values[this.frame];
    this.area.setAttribute("aria-valuetext", n
      ? `frame ${this.frame + 1} of ${n}: ${Number.isFinite(v) ? (v * 10).toFixed(1) : "no value"}` : "no clip");
  }

  renderTimer() {
    const node = this.querySelector("[data-sketch-timer]");
    if (!this.clip) { node.textContent = "–"; node.classList.remove("over"); return; }
    const seconds = (performance.now() - this.startedAt) / 1000;
    node.textContent = `${clock(seconds)} / ${clock(this.guidelineSeconds)}`;
    node.classList.toggle("over", seconds > this.guidelineSeconds);
  }
}

customElements.define("reward-sketch", RewardSketch);
