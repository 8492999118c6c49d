// facetrack.js against the protocol (docs/protocol.md) and the room contract (/work/COORD.md,
// docs/protocol.md "Rooms"), with a scripted in-process WebSocket standing in for the server.
// The end-to-end tests against a real server are in tests/browser/.
import { test } from "node:test";
import assert from "node:assert/strict";
import fs from "node:fs";
import path from "node:path";
import { FacetrackSession, RoomWatcher, packFrame, unpackFrame, FLAG_INTRA }
  from "../../service/web/static/facetrack.js";
import { decode, formatFrame, hexBytes } from "../../service/web/static/fba.js";

const fixtures = process.env.FACETRACK_JS_FIXTURES;

/** A WebSocket whose server side is an async script: script(server) with recv()/send()/close(). */
function fakeWebSocket(script) {
  const sockets = [];
  class FakeWS {
    constructor(url) {
      this.url = url;
      this.sent = [];
      this.readyState = 0;
      this._inbox = [];
      this._waiters = [];
      sockets.push(this);
      const server = {
        index: sockets.length - 1,
        url,
        recv: () => (this._inbox.length ? Promise.resolve(this._inbox.shift())
          : new Promise((r) => this._waiters.push(r))),
        send: (data) => {
          const d = typeof data === "string" ? data : data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
          setImmediate(() => this.onmessage && this.onmessage({ data: d }));
        },
        close: (code, reason = "") => setImmediate(() => {
          this.readyState = 3;
          this.onclose && this.onclose({ code, reason, wasClean: code !== 1006 });
        }),
      };
      setImmediate(() => {
        this.readyState = 1;
        this.onopen && this.onopen();
        script(server).catch((e) => console.error("fake server:", e));
      });
    }

    send(data) {
      const d = typeof data === "string" ? data : new Uint8Array(data);
      this.sent.push(d);
      const w = this._waiters.shift();
      if (w) w(d);
      else this._inbox.push(d);
    }

    close(code = 1000) {
      setImmediate(() => this.onclose && this.onclose({ code, reason: "", wasClean: true }));
    }
  }
  return { FakeWS, sockets };
}

const until = (target, name) => new Promise((r) => target.addEventListener(name, (e) => r(e.detail), { once: true }));
const loadStream = (name) => ({
  chunks: JSON.parse(fs.readFileSync(path.join(fixtures, `${name}.chunks.json`), "utf8")),
  lines: fs.readFileSync(path.join(fixtures, `${name}.expected.txt`), "utf8").trimEnd().split("\n"),
});

test("frame header: 16 bytes little-endian, integer ms from performance.now()", () => {
  const ts = performance.timeOrigin + performance.now(); // fractional: BigInt(ts) would throw
  assert.notEqual(ts, Math.floor(ts));
  const b = packFrame(7, FLAG_INTRA, ts, new Uint8Array([0xff, 0xd8]));
  assert.equal(b.length, 18);
  assert.deepEqual([...b.subarray(0, 8)], [7, 0, 0, 0, 2, 0, 0, 0]);
  const f = unpackFrame(b);
  assert.equal(f.seq, 7);
  assert.equal(f.flags, FLAG_INTRA);
  assert.equal(f.timestampMs, Math.floor(ts));
  assert.deepEqual([...f.payload], [0xff, 0xd8]);
});

for (const stream of ["cap13_default", "cap13_gaps"]) {
  test(`room watcher follows the contract (${stream})`, async () => {
    assert.ok(fixtures, "FACETRACK_JS_FIXTURES is not set (run through tests/js/test_node.py)");
    const { chunks, lines } = loadStream(stream);
    const { FakeWS, sockets } = fakeWebSocket(async (srv) => {
      const watch = JSON.parse(await srv.recv());
      assert.deepEqual(watch, { type: "watch", protocol: 1, api_key: "k1" });
      srv.send(JSON.stringify({ type: "room", room: "r1", state: "waiting" }));
      const header = hexBytes(chunks.header);
      srv.send(JSON.stringify({ type: "publisher", room: "r1", session_id: "abc", fps: 25,
        fapu: { MNS: 1 }, fba_header_bytes: header.length }));
      srv.send(header);
      srv.send(JSON.stringify({ type: "snapshot", jpeg_base64: "", width: 640, height: 480, points: [] }));
      chunks.frames.forEach((f, k) => {
        const m = { type: "frame", seq: k, timestamp_ms: 1000 + 40 * k, status: f.status,
          fba_bytes: f.hex.length / 2, intra: f.intra, fba_tail: f.tail };
        srv.send(JSON.stringify(m));
        if (f.hex) srv.send(hexBytes(f.hex));
      });
      const end = hexBytes(chunks.end);
      srv.send(JSON.stringify({ type: "end", room: "r1", fba_bytes: end.length }));
      srv.send(end);
      srv.close(1000);
    });
    const w = new RoomWatcher("ws://x/v1/rooms/r1", { apiKey: "k1", WebSocket: FakeWS });
    const seen = [];
    const frames = [];
    for (const name of ["room", "publisher", "snapshot", "end"]) w.addEventListener(name, () => seen.push(name));
    w.addEventListener("frame", (e) => frames.push(e.detail));
    w.addEventListener("error", (e) => assert.fail(e.detail.message));
    const closed = until(w, "close");
    await w.connect();
    assert.equal((await closed).code, 1000);
    assert.deepEqual(seen, ["room", "publisher", "snapshot", "end"]);
    assert.equal(frames.length, chunks.frames.length);
    frames.forEach((f, k) => {
      assert.equal(f.msg.seq, k);
      assert.equal(f.fbaFrame, f.fbaFrames[f.fbaFrames.length - 1]);
    });
    assert.deepEqual(frames.flatMap((f) => f.fbaFrames.map(formatFrame)), lines);
    assert.equal(sockets.length, 1);
    assert.equal(w.decoder.atEnd(), true);
  });
}

test("room watcher watches again when the server goes away, and resets at a new publisher", async () => {
  const { chunks, lines } = loadStream("cap13_default");
  const { FakeWS, sockets } = fakeWebSocket(async (srv) => {
    await srv.recv();
    srv.send(JSON.stringify({ type: "room", room: "r", state: "live" }));
    const header = hexBytes(chunks.header);
    srv.send(JSON.stringify({ type: "publisher", room: "r", session_id: `s${srv.index}`, fps: 25, fapu: {}, fba_header_bytes: header.length }));
    srv.send(header);
    for (let k = 0; k < 3; k++) {
      const f = chunks.frames[k];
      srv.send(JSON.stringify({ type: "frame", seq: k, timestamp_ms: k + 1, status: "tracking", fba_bytes: f.hex.length / 2, intra: f.intra, fba_tail: f.tail }));
      srv.send(hexBytes(f.hex));
    }
    srv.close(srv.index === 0 ? 1012 : 1000); // 1012: server restart
  });
  const w = new RoomWatcher("ws://x/v1/rooms/r", { WebSocket: FakeWS, reconnectDelayMs: 1 });
  const frames = [];
  w.addEventListener("frame", (e) => frames.push(formatFrame(e.detail.fbaFrame)));
  const closed = until(w, "close");
  await w.connect();
  assert.equal((await closed).code, 1000);
  assert.equal(sockets.length, 2);
  assert.deepEqual(frames, [...lines.slice(0, 3), ...lines.slice(0, 3)]);
});

test("session: hello, header, frames decoded as they come, resume after 1012, lossless resend", async () => {
  const { chunks, lines } = loadStream("cap13_default");
  const hellos = [];
  let resent = null;
  const N1 = 5;
  const { FakeWS } = fakeWebSocket(async (srv) => {
    const hello = JSON.parse(await srv.recv());
    hellos.push(hello);
    const header = hexBytes(chunks.header);
    const resumed = Boolean(hello.resume);
    srv.send(JSON.stringify({ type: "ready", protocol: 1, session_id: "sid", mode: hello.mode, resumed,
      fba_header_bytes: resumed ? 0 : header.length, max_message_bytes: 1 << 22, max_pixels: 1 << 23,
      max_fps: 60, max_queue: 8, idle_timeout_s: 30 }));
    if (!resumed) {
      srv.send(header);
      srv.send(JSON.stringify({ type: "calibration", calibration: { person: 1 } }));
      for (let k = 0; k <= N1; k++) {
        const data = await srv.recv();
        const { seq } = unpackFrame(data);
        if (k === N1) break; // frame N1 gets no reply: the server "restarts"
        const f = chunks.frames[k];
        srv.send(JSON.stringify({ type: "frame", seq, timestamp_ms: k, status: f.status, track_ms: 1,
          latency_ms: 1, n_dropped: 0, fba_bytes: f.hex.length / 2, fba_tail: f.tail, intra: f.intra,
          resume: { session_id: "sid", n_frames: k + 1, n_dropped: 0, last_seq: seq, last_timestamp_ms: k } }));
        srv.send(hexBytes(f.hex));
      }
      srv.close(1012, "service restart");
      return;
    }
    resent = unpackFrame(await srv.recv());
    assert.equal(await srv.recv(), JSON.stringify({ type: "end" }));
    srv.send(JSON.stringify({ type: "end", n_frames: N1, n_dropped: 0, n_errors: 0, fba_bytes: 0 }));
    srv.close(1000);
  });
  const s = new FacetrackSession("ws://x/v1/track", { frame: { encoding: "jpeg" }, mode: "lossless",
    room: "alice", WebSocket: FakeWS, reconnectDelayMs: 1 });
  const decoded = [];
  s.addEventListener("frame", (e) => decoded.push(...e.detail.fbaFrames.map(formatFrame)));
  const reconnected = until(s, "reconnected");
  await s.connect();
  assert.deepEqual(hellos[0], { type: "hello", protocol: 1, frame: { encoding: "jpeg" }, mode: "lossless", room: "alice" });
  for (let k = 0; k <= N1; k++) s.sendFrame(new Uint8Array([0xff, 0xd8, k]), { timestampMs: 100 + k + 0.5 });
  await reconnected;
  assert.deepEqual(hellos[1].resume, { session_id: "sid", n_frames: N1, n_dropped: 0, last_seq: N1 - 1, last_timestamp_ms: N1 - 1 });
  assert.deepEqual(hellos[1].calibration, { person: 1 });
  await new Promise((r) => setTimeout(r, 20));
  assert.equal(resent.seq, N1); // the frame without a reply is sent again
  assert.equal(resent.timestampMs, 100 + N1);
  const end = await s.end();
  assert.equal(end.n_frames, N1);
  assert.deepEqual(decoded, lines.slice(0, N1));
  // the collected stream: header, the chunks, then the tail that closes it before the resume
  const expected = chunks.header + chunks.frames.slice(0, N1).map((f) => f.hex).join("") + chunks.frames[N1 - 1].tail;
  assert.equal(Buffer.from(s.fbaBytes()).toString("hex"), expected);
  // closed with the end code it decodes as the first N1 frames
  const valid = decode(new Uint8Array([...s.fbaBytes(), 0, 0, 1, 0xb1]));
  assert.deepEqual(valid.map(formatFrame), lines.slice(0, N1));
});

test("room watcher: a frame without fba_tail is an error event, not a guess", async () => {
  const { chunks } = loadStream("cap13_default");
  const { FakeWS } = fakeWebSocket(async (srv) => {
    await srv.recv();
    const header = hexBytes(chunks.header);
    srv.send(JSON.stringify({ type: "publisher", room: "r", session_id: "s", fps: 25, fapu: {}, fba_header_bytes: header.length }));
    srv.send(header);
    const f = chunks.frames[0];
    srv.send(JSON.stringify({ type: "frame", seq: 0, timestamp_ms: 1, status: "tracking", fba_bytes: f.hex.length / 2, intra: true }));
    srv.send(hexBytes(f.hex));
    srv.close(1000);
  });
  const w = new RoomWatcher("ws://x/v1/rooms/r", { WebSocket: FakeWS });
  const err = until(w, "error");
  await w.connect();
  assert.match((await err).message, /fba_tail/);
});

test("session: a refused hello rejects connect() with the close code and reason", async () => {
  const { FakeWS } = fakeWebSocket(async (srv) => {
    await srv.recv();
    srv.send(JSON.stringify({ type: "close", code: 4001, reason: "missing or unknown api_key" }));
    srv.close(4001, "missing or unknown api_key");
  });
  const s = new FacetrackSession("ws://x/v1/track", { frame: { encoding: "jpeg" }, WebSocket: FakeWS });
  await assert.rejects(s.connect(), (e) => e.code === 4001 && /api_key/.test(e.reason));
});
