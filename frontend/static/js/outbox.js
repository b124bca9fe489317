// The sketch outbox: finished sketches wait in IndexedDB until the server acknowledges them.
//
// A sketch is written here *before* the page moves on to the next clip, and removed only
// after the server answered 201 (stored) or 200 (stored before: a retry of the same
// Idempotency-Key). Network failures and 5xx are retried with backoff, forever; closing the
// tab keeps the sketch for the next visit. A 4xx other than a session problem cannot succeed
// by retrying: the sketch is kept, marked failed, and shown.
import {ApiError, api, isTransient} from "./api.js";

const DB_NAME = "request3d";
const STORE = "sketch-outbox";

function request(req) {
  return new Promise((resolve, reject) => {
    req.onsuccess = () => resolve(req.result);
    req.onerror = () => reject(req.error);
  });
}

let dbPromise = null;
function db() {
  dbPromise ??= new Promise((resolve, reject) => {
    const open = indexedDB.open(DB_NAME, 1);
    open.onupgradeneeded = () => open.result.createObjectStore(STORE, {keyPath: "key"});
    open.onsuccess = () => resolve(open.result);
    open.onerror = () => reject(open.error);
  });
  return dbPromise;
}

async function tx(mode, fn) {
  const database = await db();
  return new Promise((resolve, reject) => {
    const t = database.transaction(STORE, mode);
    const result = fn(t.objectStore(STORE));
    t.oncomplete = async () => resolve(result instanceof IDBRequest ? result.result : await result);
    t.onerror = () => reject(t.error);
    t.onabort = () => reject(t.error);
  });
}

export class Outbox extends EventTarget {
  constructor(userId) {
    super();
    this.userId = userId;
    this.sending = false;
    this.backoffMs = 1000;
    this.timer = null;
    window.addEventListener("online", () => this.drain());
  }

  /** Store a finished sketch durably (resolves once IndexedDB committed it). */
  async add(item) {
    await tx("readwrite", (store) => store.put({...item, userId: this.userId, attempts: 0}));
    this.changed();
  }

  async items() {
    const all = await tx("readonly", (store) => store.getAll());
    return all.filter((i) => i.userId === this.userId).sort((a, b) => a.createdAt - b.createdAt);
  }

  async remove(key) {
    await tx("readwrite", (store) => store.delete(key));
  }

  async update(item) {
    await tx("readwrite", (store) => store.put(item));
  }

  async changed() {
    const items = await this.items();
    this.dispatchEvent(new CustomEvent("change", {detail: {
      pending: items.filter((i) => !i.failed).length,
      failed: items.filter((i) => i.failed),
      clipIds: items.map((i) => i.clipId),
    }}));
  }

  /** Send every pending sketch, oldest first; on a transient failure retry later. */
  async drain() {
    if (this.sending) return;
    this.sending = true;
    clearTimeout(this.timer);
    let retry = false;
    try {
      for (const item of await this.items()) {
        if (item.failed) continue;
        try {
          const stored = await api(item.url, {
            method: "POST",
            headers: {"Idempotency-Key": item.key},
            body: {values: item.values, time_spent_s: item.timeSpent},
          });
          await this.remove(item.key);
          this.backoffMs = 1000;
          this.dispatchEvent(new CustomEvent("sent", {detail: {item, stored}}));
        } catch (error) {
          if (isTransient(error) || error.status === 401 || error.status === 429) {
            retry = true;
            this.dispatchEvent(new CustomEvent("offline", {detail: error}));
            break;
          }
          item.failed = {status: error.status, code: error.code, message: error.message};
          await this.update(item);
          this.dispatchEvent(new CustomEvent("failed", {detail: {item, error}}));
        }
      }
    } finally {
      this.sending = false;
      await this.changed();
    }
    if (retry) {
      this.timer = setTimeout(() => this.drain(), this.backoffMs);
      this.backoffMs = Math.min(this.backoffMs * 2, 30_000);
    }
  }
}

export {ApiError};
