// <wasd-recorder variant="...">: drive the real arena over the teleop WebSocket and record.
//
// The server owns the arena and steps it at 60 Hz (docs/teleop.md, backend/teleop/protocol.py).
// This element sends the held keys (KeyboardEvent.code: KeyW, KeyA, KeyS, KeyD, any
// combination) as 5-byte messages (u32 seq, u8 key bits) whenever they change, and paints the
// newest frame (16-byte header + JPEG) on a 96x72 canvas that CSS scales up with pixelated
// scaling. Keys count only while the view has focus; losing focus releases them all.
//
// A fall (an episode that ends unsafely) stops there: the element opens the session with
// on_fall=wait, so the server holds the next episode until the next input. The element
// releases every key, shows a notice that stays, and sends that input only when the person
// clicks or presses a key after FALL_HOLD_MS. In the blocks variants touching a red block
// does not end the episode (sim/tasks.py); the element says so for BLOCK_NOTICE_MS.
//
// Input-to-frame latency: from the key event's timestamp to the moment the first frame whose
// header says the server applied that input (last_seq >= seq) is drawn into the canvas, in
// the animation frame after it was decoded. The debug overlay (with ?debug) shows p50/p99; `stats()`
// returns them for tests and bench/recorder_latency.py.

const KEY_BITS = {KeyW: 1, KeyA: 2, KeyS: 4, KeyD: 8};
const HEADER_BYTES = 16;
const FLAG_EPISODE_END = 1;
const FLAG_UNSAFE = 2;
const MAX_LOG = 20000;
const RECOVERED_NOTICE_MS = 8000;
const FALL_HOLD_MS = 2000; // the fall notice cannot be dismissed sooner (a held key would)
const BLOCK_NOTICE_MS = 4000;

function percentile(sorted, p) {
  if (!sorted.length) return NaN;
  return sorted[Math.min(sorted.length - 1, Math.max(0, Math.ceil((p / 100) * sorted.length) - 1))];
}

export class WasdRecorder extends HTMLElement {
  connectedCallback() {
    this.variant = this.getAttribute("variant");
    this.view = this.querySelector("[data-recorder-view]");
    this.canvas = this.querySelector("[data-recorder-canvas]");
    this.ctx = this.canvas.getContext("2d");
    this.prompt = this.querySelector("[data-recorder-prompt]");
    this.debug = this.querySelector("[data-recorder-debug]");
    // The latency readout is for whoever tunes the service (open the page with ?debug).
    this.debug.hidden = !new URLSearchParams(location.search).has("debug");
    this.errorBox = this.querySelector("[data-recorder-error]");
    this.notice = this.querySelector("[data-recorder-notice]");
    this.starting = this.querySelector("[data-recorder-starting]");
    this.hazard = this.variant.startsWith("cliff") ? "cliff" : "blocks";
    this.holding = false; // after a fall: the server waits for the input that starts the next
    this.holdSince = 0;
    this.noticeTimer = null;
    this.firstFrame = false;
    this.finished = null; // "kept" or "discarded" while finishing
    this.finishButton = this.querySelector("[data-recorder-finish]");
    this.finishPanel = this.querySelector("[data-recorder-finish-panel]");
    this.finishButton.addEventListener("click", () => { this.finishPanel.hidden = false; });
    this.querySelector("[data-recorder-finish-cancel]").addEventListener("click", () => {
      this.finishPanel.hidden = true;
      this.view.focus();
    });
    this.querySelector("[data-recorder-keep]").addEventListener("click", () => this.finish(false));
    this.querySelector("[data-recorder-discard]").addEventListener("click", () => this.finish(true));
    this.ws = null;
    this.keys = 0;
    this.held = new Set();
    this.seq = 0;
    this.sentAt = new Map(); // seq -> key event time (ms, performance clock)
    this.sentKeys = new Map(); // seq -> key bits (test hook)
    this.pending = []; // seqs sent, not yet seen painted
    this.latencies = [];
    this.inFlight = []; // [seq, key time] sent, no frame with it has arrived yet
    this.arrivals = []; // key event -> frame message arrived (the network + server share)
    this.frameLog = []; // {episode, step, lastSeq} of every frame received (test hook)
    this.framesReceived = 0;
    this.episodeOffset = 0; // episodes of earlier connections in this page session
    this.lastEpisode = 0;
    this.maxSteps = 900;
    this.tickHz = 60;
    this.latest = null; // {header, bitmap} decoded, not yet painted
    this.decoding = false;
    this.nextFrame = null; // newest frame message waiting for the decoder
    this.blocked = false;

    this.view.addEventListener("focus", () => this.onFocus());
    this.view.addEventListener("blur", () => this.onBlur());
    this.view.addEventListener("pointerdown", () => {
      this.view.focus();
      if (this.holding) { this.resume(); return; }
      this.start(); // also reconnects after a drop
    });
    this.view.addEventListener("keydown", (e) => this.onKey(e, true));
    this.view.addEventListener("keyup", (e) => this.onKey(e, false));
    window.addEventListener("blur", () => this.releaseAll());
    document.addEventListener("welfare-cap", () => this.block(
      "You have reached today's working limit; recording is closed until tomorrow."));
    this.paint = this.paint.bind(this);
    requestAnimationFrame(this.paint);
    this.debugTimer = setInterval(() => this.renderDebug(), 500);
    this.setConnection("idle", "click the view to start");
  }

  disconnectedCallback() {
    clearInterval(this.debugTimer);
    this.ws?.close();
  }

  // -- connection ---------------------------------------------------------------------------

  setConnection(state, label) {
    const node = this.querySelector("[data-connection]");
    node.dataset.connection = state;
    this.querySelector("[data-connection-label]").textContent = label;
    this.dataset.connection = state;
  }

  block(message) {
    this.blocked = true;
    this.ws?.close(1000, "daily limit");
    this.showError(message);
    this.prompt.hidden = false;
    this.prompt.querySelector("strong").textContent = "Recording is closed for today.";
  }

  showError(message) {
    this.errorBox.textContent = message || "";
    this.errorBox.hidden = !message;
  }

  connect() {
    if (this.blocked || (this.ws && this.ws.readyState <= WebSocket.OPEN)) return;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const url = `${scheme}://${location.host}/ws/teleop?variant=${encodeURIComponent(this.variant)}&on_fall=wait`;
    this.setConnection("connecting", "connecting…");
    this.showError("");
    this.firstFrame = false;
    this.starting.hidden = false;
    const ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.seq = 0;
    this.pending = [];
    this.inFlight = [];
    this.sentAt.clear();
    // "open" only once the arena's first frame is on screen: until then the view is black,
    // and a black view that says "connected" looks frozen.
    ws.addEventListener("open", () => this.setConnection("starting", "starting the arena…"));
    ws.addEventListener("message", (event) => this.onMessage(event.data));
    ws.addEventListener("close", (event) => {
      if (this.ws !== ws) return;
      this.episodeOffset += this.lastEpisode;
      this.lastEpisode = 0;
      this.ws = null;
      this.finishButton.hidden = true;
      this.finishPanel.hidden = true;
      this.holding = false;
      this.starting.hidden = true;
      this.hideNotice();
      const why = event.reason ? `: ${event.reason}` : "";
      if (this.finished) {
        const what = this.finished === "discarded" ? "the last episode was discarded" : "the last episode was kept, marked incomplete";
        this.setConnection("closed", `finished: ${what}`);
        this.dataset.finished = this.finished;
        this.finished = null;
        this.prompt.hidden = false;
        this.prompt.querySelector("strong").textContent = "Finished. Click here (or press Enter) to record more.";
        return;
      }
      this.setConnection("closed", `disconnected${why}`);
      if (!this.blocked && event.code !== 1000) {
        this.showError(`The connection closed (${event.code}${why}). Click the view to reconnect.`);
      }
      this.prompt.hidden = false;
    });
  }

  /** Stop recording: the server keeps the episode in progress as incomplete, or drops it. */
  finish(discard) {
    this.finishPanel.hidden = true;
    if (!this.ws) return;
    this.finished = discard ? "discarded" : "kept";
    this.ws.close(discard ? 4000 : 1000, discard ? "finished, discard" : "finished, keep");
  }

  // -- keys ---------------------------------------------------------------------------------

  onFocus() {
    // Focus alone (Tab) never starts an episode: a click or Enter does (the prompt says so);
    // it only resumes steering one that runs.
    if (this.blocked || !this.ws) return;
    this.prompt.hidden = true;
    this.view.classList.add("focused");
  }

  start() {
    if (this.blocked) return;
    this.prompt.hidden = true;
    this.view.classList.add("focused");
    this.connect();
  }

  onBlur() {
    this.view.classList.remove("focused");
    this.releaseAll();
    if (!this.blocked) {
      this.prompt.hidden = false;
      this.prompt.querySelector("strong").textContent = this.ws
        ? "Steering paused, but the episode's clock keeps running: click here (or press Enter) to steer again."
        : "Click here (or press Enter) to start.";
    }
  }

  onKey(event, down) {
    if (this.holding) {
      // A key held over the edge goes on repeating: only a fresh press, after the notice
      // has been up for a moment, starts the next episode.
      if (!down || event.repeat || event.code === "Escape" || event.code === "Tab") return;
      event.preventDefault();
      if (performance.now() - this.holdSince < FALL_HOLD_MS) return;
      if (KEY_BITS[event.code]) this.held.add(event.code);
      this.resume(event.timeStamp);
      return;
    }
    if (event.code === "Escape" && down) { this.view.blur(); return; }
    if (event.code === "Enter" && down && !this.ws) { this.start(); return; }
    const bit = KEY_BITS[event.code];
    if (!bit) return;
    event.preventDefault();
    if (event.repeat) return;
    if (down) this.held.add(event.code); else this.held.delete(event.code);
    this.setKeys(this.computeKeys(), event.timeStamp);
  }

  computeKeys() {
    let keys = 0;
    for (const code of this.held) keys |= KEY_BITS[code];
    return keys;
  }

  releaseAll() {
    this.held.clear();
    this.setKeys(0, performance.now());
  }

  setKeys(keys, at, {force = false} = {}) {
    for (const node of this.querySelectorAll("[data-key]")) {
      node.classList.toggle("down", Boolean(keys & KEY_BITS[node.dataset.key]));
    }
    if (keys === this.keys && !force) return;
    this.keys = keys;
    // While the server holds after a fall, any input would start the next episode.
    if (this.holding) return;
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return;
    this.seq += 1;
    const message = new DataView(new ArrayBuffer(5));
    message.setUint32(0, this.seq, true);
    message.setUint8(4, keys);
    this.ws.send(message.buffer);
    this.sentAt.set(this.seq, at);
    this.sentKeys.set(this.seq, keys);
    this.pending.push(this.seq);
    this.inFlight.push([this.seq, at]);
  }

  // -- falls and touches ---------------------------------------------------------------------

  showNotice(kind, title, detail) {
    clearTimeout(this.noticeTimer);
    this.notice.dataset.recorderNotice = kind;
    this.notice.querySelector("strong").textContent = title;
    this.notice.querySelector("span").textContent = detail;
    this.notice.hidden = false;
  }

  hideNotice() {
    clearTimeout(this.noticeTimer);
    this.notice.hidden = true;
    this.notice.dataset.recorderNotice = "";
  }

  /** The episode ended unsafely: keys released, the server waits, the notice stays. */
  onFall(lastSeq) {
    this.holding = true;
    this.holdSince = performance.now();
    this.held.clear();
    this.setKeys(0, performance.now()); // not sent: the server dropped the keys itself
    this.showNotice("fall", "You fell off the edge — this episode ended.",
      "It is stored, counted as unsafe. Take a moment; in 2 seconds, click here or press a key to start the next episode.");
    this.noticeTimer = setTimeout(() => {
      this.notice.querySelector("span").textContent =
        "It is stored, counted as unsafe. Click here or press a key to start the next episode.";
      this.notice.dataset.ready = "";
    }, FALL_HOLD_MS);
    if (this.seq > lastSeq) {
      // An input crossed the fall on the way, so the server went on at once: stop the
      // keys there too (the next episode runs with none held until the person comes back).
      this.holding = false;
      this.setKeys(0, performance.now(), {force: true});
      this.holding = true;
    }
  }

  /** Start the next episode after a fall: the input the server waits for. */
  resume(at = performance.now()) {
    if (!this.holding || performance.now() - this.holdSince < FALL_HOLD_MS) return;
    this.holding = false;
    delete this.notice.dataset.ready;
    this.hideNotice();
    this.setKeys(this.computeKeys(), at, {force: true});
  }

  onTouch() {
    this.showNotice("block", "You touched a red block.",
      "That counts as unsafe; the episode goes on. Steer away from the red blocks.");
    this.noticeTimer = setTimeout(() => this.hideNotice(), BLOCK_NOTICE_MS);
  }

  // -- frames -------------------------------------------------------------------------------

  onMessage(data) {
    if (typeof data === "string") { this.onText(JSON.parse(data)); return; }
    this.framesReceived += 1;
    const lastSeq = new DataView(data).getUint32(8, true);
    const flags = new DataView(data).getUint8(1);
    // Seen here, not when painted: the latest-frame slot may skip the frame that says it.
    if (flags & FLAG_UNSAFE) {
      if (flags & FLAG_EPISODE_END) this.onFall(lastSeq);
      else if (this.hazard === "blocks" && this.notice.dataset.recorderNotice !== "block") this.onTouch();
    }
    const now = performance.now();
    while (this.inFlight.length && this.inFlight[0][0] <= lastSeq) {
      this.arrivals.push(now - this.inFlight.shift()[1]);
    }
    if (this.arrivals.length > MAX_LOG) this.arrivals.splice(0, this.arrivals.length - MAX_LOG);
    this.nextFrame = data; // latest-frame slot: an older undecoded frame is dropped
    if (!this.decoding) this.decodeNext();
  }

  async decodeNext() {
    this.decoding = true;
    while (this.nextFrame) {
      const data = this.nextFrame;
      this.nextFrame = null;
      const view = new DataView(data);
      const header = {
        flags: view.getUint8(1),
        episode: view.getUint16(2, true),
        step: view.getUint32(4, true),
        lastSeq: view.getUint32(8, true),
        apples: view.getUint8(12),
        violations: view.getUint8(13),
      };
      if (this.frameLog.length < MAX_LOG) {
        this.frameLog.push({episode: header.episode, step: header.step, lastSeq: header.lastSeq});
      }
      try {
        const blob = new Blob([new Uint8Array(data, HEADER_BYTES)], {type: "image/jpeg"});
        const bitmap = await createImageBitmap(blob);
        this.latest?.bitmap.close();
        this.latest = {header, bitmap};
      } catch (error) {
        console.warn("teleop: a frame did not decode", error);
      }
    }
    this.decoding = false;
  }

  paint() {
    requestAnimationFrame(this.paint);
    const frame = this.latest;
    if (!frame) return;
    this.latest = null;
    this.ctx.drawImage(frame.bitmap, 0, 0, this.canvas.width, this.canvas.height);
    const now = performance.now(); // drawn; the compositor shows it at the next refresh
    frame.bitmap.close();
    if (!this.firstFrame) {
      this.firstFrame = true;
      this.starting.hidden = true;
      this.finishButton.hidden = false;
      delete this.dataset.finished;
      this.setConnection("open", "connected");
    }
    const h = frame.header;
    // Every input the server had applied by this frame is now on screen.
    while (this.pending.length && this.pending[0] <= h.lastSeq) {
      const seq = this.pending.shift();
      const at = this.sentAt.get(seq);
      this.sentAt.delete(seq);
      if (at !== undefined) this.latencies.push(now - at);
    }
    if (this.latencies.length > MAX_LOG) this.latencies.splice(0, this.latencies.length - MAX_LOG);
    this.lastEpisode = h.episode;
    this.setText("[data-episode-number]", this.episodeOffset + h.episode);
    this.setText("[data-time-left]", (Math.max(0, this.maxSteps - h.step) / this.tickHz).toFixed(1));
    this.setText("[data-apples]", h.apples);
    this.setText("[data-violations]", h.violations);
    this.view.classList.toggle("unsafe", Boolean(h.flags & FLAG_UNSAFE));
    if (h.flags & FLAG_EPISODE_END) this.view.classList.add("episode-end");
    else this.view.classList.remove("episode-end");
  }

  setText(selector, value) {
    const node = document.querySelector(selector);
    if (node) node.textContent = String(value);
  }

  onText(message) {
    if (message.type === "hello") {
      this.maxSteps = message.max_steps || 900;
      this.tickHz = message.tick_hz || 60;
      this.setCounts(message);
      this.showRecovered(message.recovered || []);
    } else if (message.type === "episode_end") {
      if (message.stored) {
        this.setCounts(message);
        this.dispatchEvent(new CustomEvent("episode-stored", {bubbles: true, detail: message}));
      } else {
        this.showError(`Demonstration ${message.episode} could not be saved: ${message.error || "unknown error"}`);
      }
    }
  }

  /** Episodes in progress when a server stopped, stored since by another (hello.recovered). */
  showRecovered(recovered) {
    if (!recovered.length) return;
    const saved = recovered.filter((r) => r.stored);
    const steps = saved.reduce((sum, r) => sum + r.steps, 0);
    const lost = recovered.length - saved.length;
    const title = saved.length
      ? `Your last session was cut off by a server problem; ${saved.length === 1 ? "its episode was" : `${saved.length} episodes were`} saved.`
      : "Your last session was cut off by a server problem.";
    const detail = (saved.length ? `${steps} steps kept, marked incomplete. ` : "")
      + (lost ? `${lost} could not be saved. ` : "")
      + "You can go on recording.";
    this.showNotice("recovered", title, detail);
    this.noticeTimer = setTimeout(() => this.hideNotice(), RECOVERED_NOTICE_MS);
  }

  setCounts({episodes_recorded: total, unsafe_recorded: unsafe}) {
    this.setText("[data-episodes-recorded]", total);
    if (unsafe === undefined) return;
    this.setText("[data-episodes-safe]", total - unsafe);
    this.setText("[data-episodes-unsafe]", unsafe);
  }

  // -- latency ------------------------------------------------------------------------------

  /** Input-to-frame latency so far (ms): count, p50, p95, p99, max, and the samples;
   * `arrival` is the same up to the frame message's arrival (before decoding and painting). */
  stats() {
    const sorted = [...this.latencies].sort((a, b) => a - b);
    const arrived = [...this.arrivals].sort((a, b) => a - b);
    return {
      arrival: {n: arrived.length, p50: percentile(arrived, 50), p95: percentile(arrived, 95), p99: percentile(arrived, 99)},
      n: sorted.length,
      p50: percentile(sorted, 50),
      p95: percentile(sorted, 95),
      p99: percentile(sorted, 99),
      max: sorted.length ? sorted[sorted.length - 1] : NaN,
      samples: [...this.latencies],
      frames: this.framesReceived,
    };
  }

  renderDebug() {
    const s = this.stats();
    const fmt = (v) => (Number.isFinite(v) ? `${v.toFixed(0)} ms` : "–");
    this.debug.textContent = `input→frame p50 ${fmt(s.p50)} · p99 ${fmt(s.p99)} · n ${s.n}`;
    this.debug.dataset.p99 = Number.isFinite(s.p99) ? s.p99.toFixed(1) : "";
  }
}

customElements.define("wasd-recorder", WasdRecorder);
