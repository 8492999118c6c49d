// facetrack.js: a browser (and node) client of the facetrack service, as an ES module.
//
//   import { FacetrackSession, RoomWatcher } from "/static/facetrack.js";
//   const s = new FacetrackSession("ws://127.0.0.1:8000/v1/track",
//                                  { frame: { encoding: "jpeg" }, mode: "live", room: "alice" });
//   s.addEventListener("frame", (e) => console.log(e.detail.reply.status, e.detail.fbaFrame));
//   await s.connect();
//   s.sendFrame(jpegBytes);                 // 16-byte header added, integer-ms timestamp
//   const end = await s.end();              // s.fbaBytes(): the whole FBA stream
//
// Protocol: docs/protocol.md (hello, 16-byte little-endian frame header, live/lossless,
// "Resuming a dropped session") and its "Rooms" section (the watcher). Events, all
// CustomEvents with `detail`:
//   FacetrackSession: ready, frame {reply, chunk, fbaFrame, fbaFrames}, error {code, message, seq},
//     calibration, reconnecting {code, reason, attempt}, reconnected {ready}, end {reply},
//     close {code, reason} (final: no more reconnects)
//   RoomWatcher: room {state}, publisher, snapshot, frame {msg, chunk, fbaFrame, fbaFrames}, end,
//     error {message}, reconnecting, close {code, reason}

import { FbaStreamDecoder, hexBytes } from "./fba.js";

export const PROTOCOL_VERSION = 1;
export const FLAG_RESET = 1;
export const FLAG_INTRA = 2;
export const HEADER_BYTES = 16;
const END_CODE = new Uint8Array([0x00, 0x00, 0x01, 0xb1]);

/** Close codes after which a client reconnects and resumes (null: the connection was lost). */
export const RECONNECTABLE = new Set([null, 1001, 1005, 1006, 1011, 1012, 1013, 4009]);

/** Integer milliseconds since the epoch, the same clock on every page of a machine. */
export function nowMs() {
  const p = globalThis.performance;
  return p && p.timeOrigin ? Math.floor(p.timeOrigin + p.now()) : Date.now();
}

/**
 * The 16-byte frame header followed by the image: uint32 seq, uint32 flags, int64
 * timestamp_ms, little-endian. `timestampMs` is rounded down to an integer (BigInt refuses
 * fractions, such as performance.now() gives).
 * @returns {Uint8Array}
 */
export function packFrame(seq, flags, timestampMs, payload) {
  const body = payload instanceof Uint8Array ? payload : new Uint8Array(payload);
  const out = new Uint8Array(HEADER_BYTES + body.length);
  const v = new DataView(out.buffer);
  v.setUint32(0, seq >>> 0, true);
  v.setUint32(4, flags >>> 0, true);
  v.setBigInt64(8, BigInt(Math.floor(timestampMs)), true);
  out.set(body, HEADER_BYTES);
  return out;
}

/** Parse a frame header (tests, tools). */
export function unpackFrame(data) {
  const b = data instanceof Uint8Array ? data : new Uint8Array(data);
  if (b.length < HEADER_BYTES) throw new Error("shorter than the 16-byte header");
  const v = new DataView(b.buffer, b.byteOffset, b.byteLength);
  return {
    seq: v.getUint32(0, true),
    flags: v.getUint32(4, true),
    timestampMs: Number(v.getBigInt64(8, true)),
    payload: b.subarray(HEADER_BYTES),
  };
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

function concat(parts) {
  const n = parts.reduce((a, p) => a + p.length, 0);
  const out = new Uint8Array(n);
  let o = 0;
  for (const p of parts) {
    out.set(p, o);
    o += p.length;
  }
  return out;
}

function event(name, detail) {
  return new CustomEvent(name, { detail });
}

/**
 * A message-at-a-time reader over a WebSocket: `await next()` returns the next message
 * (string or Uint8Array) or throws {code, reason} when the socket closes.
 */
class Inbox {
  constructor(ws) {
    this.items = [];
    this.waiters = [];
    this.closed = null;
    ws.binaryType = "arraybuffer";
    ws.onmessage = (e) => this._put(typeof e.data === "string" ? e.data : new Uint8Array(e.data));
    ws.onclose = (e) => this._close({ code: e.code, reason: e.reason || "" });
    ws.onerror = () => {}; // a close follows
  }

  _put(m) {
    const w = this.waiters.shift();
    if (w) w.resolve(m);
    else this.items.push(m);
  }

  _close(c) {
    if (this.closed) return;
    this.closed = { code: c.code === 1006 ? null : c.code, reason: c.reason };
    for (const w of this.waiters.splice(0)) w.reject(this.closed);
  }

  next() {
    if (this.items.length) return Promise.resolve(this.items.shift());
    if (this.closed) return Promise.reject(this.closed);
    return new Promise((resolve, reject) => this.waiters.push({ resolve, reject }));
  }
}

function openSocket(WS, url) {
  return new Promise((resolve, reject) => {
    let ws;
    try {
      ws = new WS(url);
    } catch (exc) {
      reject({ code: null, reason: String(exc) });
      return;
    }
    const inbox = new Inbox(ws);
    const inboxClose = ws.onclose;
    let opened = false;
    ws.onclose = (e) => {
      inboxClose(e);
      if (!opened) reject({ code: null, reason: `cannot connect to ${url}` });
    };
    ws.onopen = () => {
      opened = true;
      resolve({ ws, inbox });
    };
  });
}

/** One tracking session on `/v1/track`, with resume after a dropped connection. */
export class FacetrackSession extends EventTarget {
  /**
   * @param {string} url ws:// or wss:// URL of /v1/track
   * @param {object} options
   * @param {{encoding: string, width?: number, height?: number}} options.frame
   * @param {"live"|"lossless"} [options.mode]
   * @param {number} [options.fps]
   * @param {object} [options.outputs] e.g. {points: true}
   * @param {object} [options.fba] encoder options (intra_period, fap_quant, mask)
   * @param {string} [options.room] publish the FBA stream to this room
   * @param {string} [options.apiKey]
   * @param {object} [options.calibration] a saved calibration
   * @param {number} [options.maxReconnects] 0: never resume
   * @param {number} [options.reconnectDelayMs]
   * @param {Function} [options.WebSocket] the WebSocket class (default: the global one)
   */
  constructor(url, options = {}) {
    super();
    this.url = url;
    this.options = options;
    this.WS = options.WebSocket || globalThis.WebSocket;
    this.maxReconnects = options.maxReconnects ?? 10;
    this.reconnectDelayMs = options.reconnectDelayMs ?? 200;
    this.hello = { type: "hello", protocol: PROTOCOL_VERSION, frame: options.frame };
    for (const [k, v] of [["api_key", options.apiKey], ["fps", options.fps], ["mode", options.mode],
      ["outputs", options.outputs], ["fba", options.fba], ["room", options.room]]) {
      if (v !== undefined && v !== null) this.hello[k] = v;
    }
    this.mode = options.mode || "live";
    this.calibration = options.calibration || null;
    this.resumeState = null;
    this.ready = null;
    this.connected = false;
    this.seq = 0;
    this.lastTs = -Infinity;
    this.unacked = new Map(); // seq -> {data, sentAt}
    this.stats = { nSent: 0, nReplies: 0, nPlanes: 0, nErrors: 0, nDropped: 0, nReconnects: 0, status: null };
    this.endReply = null;
    this.closed = null;
    this._chunks = [];
    this._tail = null;
    this._decoder = new FbaStreamDecoder();
    this._ending = null;
  }

  /** Frames sent that have no reply yet. */
  get inFlight() {
    return this.unacked.size;
  }

  /** Open the session (first connection). Resolves with the Ready message. */
  async connect() {
    await this._open(false);
    this._readLoop();
    return this.ready;
  }

  async _open(resume) {
    const hello = { ...this.hello };
    if (resume) {
      hello.resume = this.resumeState;
      if (this.calibration) hello.calibration = this.calibration;
    } else if (this.calibration) {
      hello.calibration = this.calibration;
    }
    const { ws, inbox } = await openSocket(this.WS, this.url);
    ws.send(JSON.stringify(hello));
    const first = await inbox.next();
    const obj = typeof first === "string" ? JSON.parse(first) : null;
    if (!obj || obj.type !== "ready") {
      let closed = null;
      try {
        await inbox.next();
      } catch (c) {
        closed = c;
      }
      ws.close();
      throw { code: (obj && obj.code) ?? (closed && closed.code), reason: (obj && obj.reason) || (closed && closed.reason) || "refused" };
    }
    if (obj.fba_header_bytes) {
      const header = await inbox.next();
      if (!resume) {
        this._chunks.push(header);
        this._decoder.push(header);
        this._tail = new Uint8Array([0x7f]); // stuffing after the aligned header
      }
    }
    if (resume && this._tail) {
      // close the stream at its last frame; the resumed chunks start with a plane start code
      this._chunks.push(this._tail);
      this._decoder.push(this._tail);
      this._tail = null;
    }
    this.ws = ws;
    this.inbox = inbox;
    this.ready = obj;
    this.connected = true;
    if (!this.resumeState) {
      this.resumeState = { session_id: obj.session_id, n_frames: 0, n_dropped: 0, last_seq: -1 };
    }
    if (resume && this.mode === "lossless") {
      for (const entry of this.unacked.values()) ws.send(entry.data);
    } else if (resume) {
      this.unacked.clear();
    }
    this.dispatchEvent(event(resume ? "reconnected" : "ready", resume ? { ready: obj } : obj));
  }

  /**
   * Send one encoded image (JPEG/PNG bytes, or raw grey/BGR). Returns its seq, or -1 when the
   * session is not connected (reconnecting; live mode just drops it).
   * @param {Uint8Array|ArrayBuffer} payload
   * @param {{timestampMs?: number, flags?: number}} [opts]
   */
  sendFrame(payload, opts = {}) {
    if (this.closed || this.endReply || this._ending) throw new Error("the session is over");
    let ts = Math.floor(opts.timestampMs ?? nowMs());
    if (ts <= this.lastTs) ts = this.lastTs + 1; // timestamps must increase
    const seq = this.seq;
    const data = packFrame(seq, opts.flags || 0, ts, payload);
    if (!this.connected) {
      if (this.mode !== "lossless") return -1;
    }
    this.seq += 1;
    this.lastTs = ts;
    this.unacked.set(seq, { data, sentAt: nowMs(), timestampMs: ts });
    if (this.connected) this.ws.send(data);
    this.stats.nSent += 1;
    return seq;
  }

  /** Make the tracker re-detect the face from the next frame. */
  reset() {
    if (this.connected) this.ws.send(JSON.stringify({ type: "reset" }));
  }

  /** End the session; resolves with the EndReply once the end chunk has arrived. */
  end() {
    if (!this._ending) {
      this._ending = new Promise((resolve, reject) => {
        this._endWaiter = { resolve, reject };
      });
      if (this.connected) this.ws.send(JSON.stringify({ type: "end" }));
    }
    return this._ending;
  }

  /** Close the connection without ending the stream (the FBA bytes are closed validly). */
  close() {
    this.maxReconnects = 0;
    if (this.ws) this.ws.close(1000);
  }

  /**
   * The FBA stream received so far as one valid stream: when the session did not end
   * normally, the last frame's tail and the end code are appended.
   */
  fbaBytes() {
    const parts = this._chunks.slice();
    if (!this.endReply && parts.length) {
      if (this._tail) parts.push(this._tail);
      parts.push(END_CODE);
    }
    return concat(parts);
  }

  async _readLoop() {
    for (;;) {
      let msg;
      try {
        msg = await this.inbox.next();
      } catch (closed) {
        this.connected = false;
        if (this.endReply) {
          this._final({ code: closed.code ?? 1000, reason: closed.reason });
          return;
        }
        if (await this._reconnect(closed)) continue;
        return;
      }
      try {
        await this._handle(msg);
      } catch (closed) {
        if (closed && "code" in closed) continue; // the socket closed mid-message: next() says so
        throw closed;
      }
    }
  }

  async _reconnect(closed) {
    if (!RECONNECTABLE.has(closed.code) || this.maxReconnects === 0 || !this.resumeState) {
      this._final(closed);
      return false;
    }
    let delay = this.reconnectDelayMs;
    let last = closed;
    for (let attempt = 1; attempt <= this.maxReconnects; attempt++) {
      this.dispatchEvent(event("reconnecting", { code: closed.code, reason: closed.reason, attempt }));
      await sleep(delay);
      delay = Math.min(2000, delay * 2);
      try {
        await this._open(true);
        this.stats.nReconnects += 1;
        if (this._ending && this.connected) this.ws.send(JSON.stringify({ type: "end" }));
        return true;
      } catch (exc) {
        last = exc;
        if (exc && exc.code !== undefined && !RECONNECTABLE.has(exc.code)) break;
      }
    }
    this._final({ code: last.code ?? null, reason: `could not reconnect: ${last.reason}` });
    return false;
  }

  _final(closed) {
    if (this.closed) return;
    this.closed = closed;
    this.connected = false;
    if (this._endWaiter && !this.endReply) this._endWaiter.reject(closed);
    this.dispatchEvent(event("close", closed));
  }

  async _handle(msg) {
    if (typeof msg !== "string") return; // binaries are read right after their text message
    const obj = JSON.parse(msg);
    switch (obj.type) {
      case "frame": {
        let chunk = new Uint8Array(0);
        if (obj.fba_bytes) {
          chunk = await this.inbox.next();
          this._chunks.push(chunk);
          this._decoder.push(chunk);
        }
        let fbaFrames = [];
        if (obj.fba_tail && this._decoder.bytes.length) {
          this._tail = hexBytes(obj.fba_tail);
          try {
            fbaFrames = this._decoder.nextAll({ tail: this._tail });
          } catch (exc) {
            this.dispatchEvent(event("error", { code: "fba_decode", message: String(exc.message || exc) }));
          }
        }
        const sent = this.unacked.get(obj.seq);
        this._ack(obj.seq);
        this.resumeState = obj.resume;
        this.stats.nReplies += 1;
        this.stats.nDropped = obj.n_dropped;
        this.stats.status = obj.status;
        const fbaFrame = fbaFrames.length ? fbaFrames[fbaFrames.length - 1] : null;
        this.stats.nPlanes += fbaFrames.length;
        this.dispatchEvent(event("frame", { reply: obj, chunk, fbaFrame, fbaFrames, sentAt: sent ? sent.sentAt : null }));
        break;
      }
      case "error":
        this.stats.nErrors += 1;
        if (obj.seq !== undefined && obj.seq !== null) this._ack(obj.seq);
        this.dispatchEvent(event("error", obj));
        break;
      case "calibration":
        this.calibration = obj.calibration;
        this.dispatchEvent(event("calibration", obj));
        break;
      case "end": {
        if (obj.fba_bytes) {
          const chunk = await this.inbox.next();
          this._chunks.push(chunk);
          this._decoder.push(chunk);
        }
        this.endReply = obj;
        this.dispatchEvent(event("end", { reply: obj }));
        if (this._endWaiter) this._endWaiter.resolve(obj);
        break;
      }
      case "close": // a refusal's reason; the close code follows
        this.dispatchEvent(event("error", { code: `close_${obj.code}`, message: obj.reason }));
        break;
      default:
        this.dispatchEvent(event("error", { code: "unknown_message", message: msg.slice(0, 200) }));
    }
  }

  _ack(seq) {
    if (this.mode === "live") {
      // every frame sent before this one that has no reply was dropped by the server
      for (const k of [...this.unacked.keys()]) if (k <= seq) this.unacked.delete(k);
    } else {
      this.unacked.delete(seq);
    }
  }
}

/** Watch a room (`/v1/rooms/{room}`): the publisher's FBA stream, decoded frame by frame. */
export class RoomWatcher extends EventTarget {
  /**
   * @param {string} url ws:// URL of /v1/rooms/{room}
   * @param {{apiKey?: string, WebSocket?: Function, maxReconnects?: number, reconnectDelayMs?: number}} [options]
   */
  constructor(url, options = {}) {
    super();
    this.url = url;
    this.apiKey = options.apiKey ?? null;
    this.WS = options.WebSocket || globalThis.WebSocket;
    this.maxReconnects = options.maxReconnects ?? 30;
    this.reconnectDelayMs = options.reconnectDelayMs ?? 200;
    this.state = null;
    this.publisher = null;
    this.snapshot = null;
    this.decoder = null;
    this.nFrames = 0;
    this.closed = null;
    this._stop = false;
  }

  /** Connect and watch until the room's stream ends (or close()). Resolves when connected. */
  async connect() {
    await this._open();
    this._loop();
  }

  close() {
    this._stop = true;
    if (this.ws) this.ws.close(1000);
  }

  async _open() {
    const { ws, inbox } = await openSocket(this.WS, this.url);
    ws.send(JSON.stringify({ type: "watch", protocol: PROTOCOL_VERSION, api_key: this.apiKey }));
    this.ws = ws;
    this.inbox = inbox;
  }

  async _loop() {
    let attempt = 0;
    for (;;) {
      try {
        const msg = await this.inbox.next();
        attempt = 0;
        await this._handle(msg);
      } catch (closed) {
        if (!(closed && "code" in closed)) {
          this.dispatchEvent(event("error", { message: String(closed && closed.message ? closed.message : closed) }));
          continue;
        }
        if (this._stop || closed.code === 1000 || !RECONNECTABLE.has(closed.code)) {
          this._final(closed);
          return;
        }
        // the server went away: watch again (a new publisher message restarts the stream)
        let ok = false;
        let delay = this.reconnectDelayMs;
        while (!ok && attempt < this.maxReconnects) {
          attempt += 1;
          this.dispatchEvent(event("reconnecting", { code: closed.code, reason: closed.reason, attempt }));
          await sleep(delay);
          delay = Math.min(2000, delay * 2);
          try {
            await this._open();
            ok = true;
          } catch {
            // try again
          }
        }
        if (!ok) {
          this._final({ code: closed.code, reason: "could not reconnect" });
          return;
        }
      }
    }
  }

  _final(closed) {
    if (this.closed) return;
    this.closed = closed;
    this.dispatchEvent(event("close", closed));
  }

  _safeNextAll(tail) {
    try {
      return this.decoder.nextAll({ tail });
    } catch (exc) {
      this.dispatchEvent(event("error", { message: `FBA: ${exc.message || exc}` }));
      return [];
    }
  }

  _emitFrame(msg, chunk, fbaFrames) {
    this.nFrames += 1;
    const fbaFrame = fbaFrames.length ? fbaFrames[fbaFrames.length - 1] : null;
    this.dispatchEvent(event("frame", { msg, chunk, fbaFrame, fbaFrames }));
  }

  async _handle(msg) {
    if (typeof msg !== "string") {
      this.dispatchEvent(event("error", { message: `unexpected binary message of ${msg.length} bytes` }));
      return;
    }
    const obj = JSON.parse(msg);
    switch (obj.type) {
      case "room":
        this.state = obj.state;
        this.dispatchEvent(event("room", obj));
        break;
      case "publisher": {
        this.publisher = obj;
        this.decoder = new FbaStreamDecoder();
        if (obj.fba_header_bytes) this.decoder.push(await this.inbox.next());
        this.state = "live";
        this.dispatchEvent(event("publisher", obj));
        break;
      }
      case "snapshot":
        this.snapshot = obj;
        this.dispatchEvent(event("snapshot", obj));
        break;
      case "frame": {
        let chunk = new Uint8Array(0);
        if (obj.fba_bytes) {
          chunk = await this.inbox.next();
          if (this.decoder) this.decoder.push(chunk);
        }
        if (!this.decoder) break;
        if (!obj.fba_tail) {
          this.dispatchEvent(event("error", { message: "room frame without fba_tail: cannot decode it" }));
          break;
        }
        const fbaFrames = this._safeNextAll(obj.fba_tail);
        this._emitFrame(obj, chunk, fbaFrames);
        break;
      }
      case "end": {
        if (obj.fba_bytes) {
          const chunk = await this.inbox.next();
          if (this.decoder) this.decoder.push(chunk);
        }
        this.state = "ended";
        this.dispatchEvent(event("end", obj));
        break;
      }
      case "close":
        this.dispatchEvent(event("error", { message: `${obj.code}: ${obj.reason}` }));
        break;
      default:
        this.dispatchEvent(event("error", { message: `unknown message ${msg.slice(0, 200)}` }));
    }
  }
}
