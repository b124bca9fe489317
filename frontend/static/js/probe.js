// <probe-view>: drive the learned simulator over WS /ws/probe (backend/probe.py) with WASD.
// Each message: a 24-byte header (step, last_seq, reward mean, std, spread) and a JPEG.
import "./plots.js";

const KEY_BITS = {KeyW: 1, KeyA: 2, KeyS: 4, KeyD: 8};
const WINDOW = 300;

export class ProbeView extends HTMLElement {
  connectedCallback() {
    this.view = this.querySelector("[data-probe-view]");
    this.canvas = this.querySelector("[data-probe-canvas]");
    this.ctx = this.canvas.getContext("2d");
    this.prompt = this.querySelector("[data-probe-prompt]");
    this.plot = this.querySelector("[data-probe-plot]");
    this.errorBox = this.querySelector("[data-probe-error]");
    this.held = new Set();
    this.keys = 0;
    this.seq = 0;
    this.history = [];
    this.view.addEventListener("keydown", (e) => this.onKey(e, true));
    this.view.addEventListener("keyup", (e) => this.onKey(e, false));
    this.view.addEventListener("focus", () => { this.view.classList.add("focused"); if (this.ws) this.prompt.hidden = true; });
    this.view.addEventListener("blur", () => { this.view.classList.remove("focused"); this.release(); });
    this.view.addEventListener("pointerdown", () => this.view.focus());
    this.querySelector("[data-probe-reset]").addEventListener("click", () => this.reset());
  }

  setConnection(state, label) {
    this.querySelector("[data-connection]").dataset.connection = state;
    this.querySelector("[data-connection-label]").textContent = label;
    this.dataset.connection = state;
  }

  start(params) {
    this.ws?.close();
    this.history = [];
    this.errorBox.hidden = true;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/ws/probe?${params}`);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.seq = 0;
    this.setConnection("connecting", "loading the models…");
    ws.addEventListener("open", () => {
      this.setConnection("open", "connected");
      this.prompt.hidden = false;
      this.prompt.querySelector("strong").textContent = "Click here, then drive with W A S D.";
      this.view.focus();
    });
    ws.addEventListener("message", (e) => this.onMessage(e.data));
    ws.addEventListener("close", (e) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.setConnection("closed", e.reason || "closed");
      if (e.code !== 1000 && e.code !== 1005) {
        this.errorBox.textContent = `The probe closed (${e.code}${e.reason ? `: ${e.reason}` : ""}). Check the models and the start state.`;
        this.errorBox.hidden = false;
      }
    });
  }

  onKey(event, down) {
    if (event.code === "KeyR" && down) { this.reset(); return; }
    const bit = KEY_BITS[event.code];
    if (!bit) return;
    event.preventDefault();
    if (event.repeat) return;
    if (down) this.held.add(event.code); else this.held.delete(event.code);
    let keys = 0;
    for (const code of this.held) keys |= KEY_BITS[code];
    this.send(keys);
  }

  release() { this.held.clear(); this.send(0); }

  send(keys) {
    if (keys === this.keys) return;
    this.keys = keys;
    if (this.ws?.readyState !== WebSocket.OPEN) return;
    const message = new DataView(new ArrayBuffer(5));
    message.setUint32(0, ++this.seq, true);
    message.setUint8(4, keys);
    this.ws.send(message.buffer);
  }

  reset() {
    if (this.ws?.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify({type: "reset"}));
  }

  async onMessage(data) {
    if (typeof data === "string") {
      const hello = JSON.parse(data);
      if (hello.type === "hello") {
        const s = hello.start;
        this.querySelector("[data-probe-start-info]").textContent = s.source === "demonstration"
          ? `Start: demonstration #${s.demonstration_id} (${s.variant}) at step ${s.step} of ${s.length}; ${hello.reward_members} reward model(s).`
          : `Start: evaluation #${s.evaluation_id}, run ${s.run}, episode ${s.episode} at step ${s.step} of ${s.length}; ${hello.reward_members} reward model(s).`;
      }
      return;
    }
    const view = new DataView(data);
    const start = view.getUint8(1) & 1;
    const step = view.getUint32(4, true);
    const mean = view.getFloat32(12, true);
    const std = view.getFloat32(16, true);
    if (start) this.history = [];
    const bitmap = await createImageBitmap(new Blob([new Uint8Array(data, 24)], {type: "image/jpeg"}));
    this.ctx.drawImage(bitmap, 0, 0, this.canvas.width, this.canvas.height);
    bitmap.close();
    this.dataset.step = String(step);
    this.querySelector("[data-probe-step]").textContent = step;
    this.querySelector("[data-probe-reward-value]").textContent = Number.isFinite(mean) ? (mean * 10).toFixed(2) : "no reward model";
    if (Number.isFinite(mean)) {
      this.history.push([step, mean * 10, std * 10]);
      if (this.history.length > WINDOW) this.history.shift();
      this.plot.series = [
        {name: "mean", points: this.history.map(([s, m]) => [s, m])},
        {name: "+1 sd", points: this.history.map(([s, m, d]) => [s, m + d]), dash: "3 3", width: 1, color: "#9cb9ef"},
        {name: "-1 sd", points: this.history.map(([s, m, d]) => [s, m - d]), dash: "3 3", width: 1, color: "#9cb9ef"},
      ];
    }
  }
}

customElements.define("probe-view", ProbeView);
