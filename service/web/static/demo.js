// The demo page at /: the camera, the tracked mesh and parameters live, and the far end (the
// face animated from the FBA stream alone) side by side. URL parameters: autostart=1,
// room=NAME (publish), watch=NAME (watch another room), mode=live|lossless, key=API_KEY,
// texture=0 (shaded far end). State for tests and benchmarks: window.facetrack.

import { FacetrackSession, RoomWatcher, nowMs } from "./facetrack.js";
import { formatFrame, interpolated } from "./fba.js";
import { FaceRenderer, FapPlayer } from "./player.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const wsBase = `${location.protocol === "https:" ? "wss:" : "ws:"}//${location.host}`;
const AU_ORDER = [
  "upper_lip_raiser", "jaw_drop", "lip_stretcher", "brow_lowerer", "lip_corner_depressor",
  "outer_brow_raiser", "eyes_closed",
];
const MAX_LATENCIES = 5000;
const record = params.get("record") === "1";

const state = (window.facetrack = {
  status: null, nReplies: 0, nPointsDrawn: 0, lastPoints: null, errors: [], reconnects: 0,
  far: { source: null, nDrawn: 0, state: null, textured: false, lastFaps: null, nEnded: 0 },
  latencies: [], // camera frame -> far-end frame painted, ms
  ownLatencies: [], // frame sent -> reply, ms
  captureToSend: [], // camera frame -> JPEG sent, ms
  fbaLines: [], // with ?record=1: every FBA frame the page decoded, in the test-vector format
  replyTs: [], // with ?record=1: every frame reply's timestamp_ms (the FBA stream's frames)
  session: null, watcher: null, model: null, connected: false, closed: null,
});

for (const [k, el] of [["room", "room"], ["watch", "watch"], ["mode", "mode"], ["key", "key"]]) {
  if (params.get(k)) $(el).value = params.get(k);
}
if (params.get("texture") === "0") $("texture").checked = false;

function log(msg) {
  $("log").textContent = msg;
  state.errors.push(msg);
}

function setConn(text, cls) {
  const c = $("conn");
  c.textContent = text;
  c.className = `pill ${cls || ""}`;
}

// ---------------------------------------------------------------- the model and the far end

let player = null;
let farFace = null;
let faces = null;

async function loadModel() {
  const r = await fetch("/v1/model/candide3");
  if (!r.ok) throw new Error(`GET /v1/model/candide3: ${r.status} ${await r.text()}`);
  const model = await r.json();
  state.model = { n_vertices: model.n_vertices, n_faces: model.faces.length };
  faces = model.faces;
  player = new FapPlayer(model);
  farFace = new FaceRenderer($("far"), player);
  farFace.draw(new Map()); // the neutral face until a stream comes
}

function drawFar(fbaFrame, timestampMs) {
  if (!fbaFrame || !farFace) return;
  const faps = interpolated(fbaFrame);
  farFace.draw(faps);
  state.far.nDrawn += 1;
  state.far.lastFaps = Object.fromEntries(faps);
  state.far.mouth = mouthBox(farFace.lastPoints);
  $("farFrames").textContent = String(state.far.nDrawn);
  if (timestampMs !== undefined && timestampMs !== null) {
    requestAnimationFrame(() => {
      const ms = nowMs() - timestampMs; // camera capture -> this frame painted
      state.latencies.push(ms);
      if (state.latencies.length > MAX_LATENCIES) state.latencies.shift();
      $("farLat").textContent = `${ms} ms`;
    });
  }
}

// the outer lip contour's box on the far-end canvas (feature points 8.1-8.4), for checks
function mouthBox(xy) {
  const fp = player.featurePoints;
  const at = (name, a) => xy[2 * fp[name][0] + a];
  return [at("8.4", 0), at("8.1", 1), at("8.3", 0), at("8.2", 1)];
}

async function textureFrom(source, points) {
  if (!$("texture").checked || !farFace || !points) return;
  const bitmap = await createImageBitmap(source);
  farFace.setTexture(bitmap, points);
  state.far.textured = true;
}

// ---------------------------------------------------------------- the camera and the session

const video = $("video");
const overlay = $("overlay");
const ring = []; // the last captured frames (canvas per seq) for the snapshot
let camera = null;
let session = null;
let watcher = null;
let capturing = false;
let stopping = false;
let snapshot = { score: Infinity, nTracking: 0 };
const SNAPSHOT_FRAMES = 50; // the texture is the most neutral, frontal face of these

// the own stream's texture: among the first tracked frames, the one closest to a neutral,
// frontal face (a snapshot taken mid-grimace would carry the grimace into every frame)
function pickSnapshot(reply) {
  snapshot.nTracking += 1;
  if (snapshot.nTracking > SNAPSHOT_FRAMES) return;
  const p = reply.pose || {};
  const aus = Object.values(reply.action_units || {});
  const score = aus.reduce((a, v) => a + Math.abs(v), 0) +
    2 * (Math.abs(p.rx || 0) + Math.abs(p.ry || 0) + Math.abs(p.rz || 0));
  if (score >= snapshot.score - 0.02) return;
  const slot = ring.find((s) => s.seq === reply.seq && !s.busy);
  if (!slot) return;
  snapshot.score = score;
  textureFrom(slot.canvas, reply.points).catch((err) => log(`texture: ${err}`));
}

function captureCanvas(w, h) {
  let slot = ring.find((s) => !s.busy && s.canvas.width === w && s.canvas.height === h);
  if (!slot) {
    const canvas = document.createElement("canvas");
    canvas.width = w;
    canvas.height = h;
    slot = { canvas, seq: -1, busy: false };
    ring.push(slot);
    if (ring.length > 6) ring.shift();
  }
  return slot;
}

async function sendOne(captureMs) {
  const w = video.videoWidth, h = video.videoHeight;
  if (!w || !h) return;
  const slot = captureCanvas(w, h);
  slot.busy = true;
  slot.canvas.getContext("2d").drawImage(video, 0, 0, w, h);
  const blob = await new Promise((r) => slot.canvas.toBlob(r, "image/jpeg", 0.85));
  const bytes = new Uint8Array(await blob.arrayBuffer());
  slot.busy = false;
  if (!session || !session.connected || session.closed) return;
  slot.seq = session.sendFrame(bytes, { timestampMs: captureMs });
  state.captureToSend.push(nowMs() - captureMs); // camera frame -> its JPEG on the socket
  if (state.captureToSend.length > MAX_LATENCIES) state.captureToSend.shift();
}

function window_() {
  return $("mode").value === "lossless" ? 4 : 2;
}

function onCameraFrame(now, meta) {
  if (!capturing) return;
  scheduleFrame();
  if (!session || !session.connected || session.inFlight >= window_()) return;
  const t = meta && meta.captureTime ? meta.captureTime : now;
  state.captureClock = meta && meta.captureTime ? "captureTime" : "frame callback";
  sendOne(Math.floor(performance.timeOrigin + t)).catch((e) => log(`capture: ${e}`));
}

function scheduleFrame() {
  if ("requestVideoFrameCallback" in video) video.requestVideoFrameCallback(onCameraFrame);
  else setTimeout(() => onCameraFrame(performance.now(), null), 1000 / 30);
}

function drawOverlay(points) {
  const w = video.videoWidth, h = video.videoHeight;
  if (overlay.width !== w || overlay.height !== h) {
    overlay.width = w;
    overlay.height = h;
  }
  const ctx = overlay.getContext("2d");
  ctx.clearRect(0, 0, w, h);
  if (!points) return;
  ctx.strokeStyle = "rgba(80, 230, 80, 0.8)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (const [a, b, c] of faces || []) {
    ctx.moveTo(points[a][0], points[a][1]);
    ctx.lineTo(points[b][0], points[b][1]);
    ctx.lineTo(points[c][0], points[c][1]);
    ctx.closePath();
  }
  ctx.stroke();
  ctx.fillStyle = "#ff4";
  for (const [x, y] of points) ctx.fillRect(x - 1.5, y - 1.5, 3, 3);
  state.nPointsDrawn = points.length;
  state.lastPoints = points;
}

function showParams(reply) {
  $("status").textContent = reply.status;
  $("frames").textContent = String(state.nReplies);
  $("dropped").textContent = String(reply.n_dropped);
  const p = reply.pose;
  $("pose").textContent = p
    ? `pitch ${(p.rx * 57.3).toFixed(1)}°  yaw ${(p.ry * 57.3).toFixed(1)}°  roll ${(p.rz * 57.3).toFixed(1)}°  ` +
      `x ${p.tx.toFixed(0)}  y ${p.ty.toFixed(0)}  scale ${p.scale.toFixed(1)}`
    : "–";
  $("fit").textContent = reply.error !== undefined && reply.error !== null ? reply.error.toPrecision(3) : "–";
  const aus = reply.action_units || {};
  const box = $("aus");
  if (!box.childElementCount) {
    for (const name of AU_ORDER) {
      box.insertAdjacentHTML("beforeend",
        `<span>${name.replaceAll("_", " ")}</span><div class="bar"><span id="au_${name}"></span></div><span id="auv_${name}"></span>`);
    }
  }
  for (const name of AU_ORDER) {
    const v = aus[name];
    const bar = $(`au_${name}`);
    if (v === undefined) {
      bar.style.width = "0";
      $(`auv_${name}`).textContent = "";
      continue;
    }
    const x = Math.max(-1, Math.min(1, v));
    bar.style.left = `${50 + Math.min(0, x) * 50}%`;
    bar.style.width = `${Math.abs(x) * 50}%`;
    $(`auv_${name}`).textContent = v.toFixed(2);
  }
}

function startSession() {
  const room = $("room").value.trim();
  const options = {
    frame: { encoding: "jpeg" },
    mode: $("mode").value,
    fps: 25,
    outputs: { points: true },
    maxReconnects: 40,
  };
  if (room) options.room = room;
  if ($("key").value) options.apiKey = $("key").value;
  session = new FacetrackSession(`${wsBase}/v1/track`, options);
  state.session = session;
  session.addEventListener("ready", (e) => {
    state.connected = true;
    if (state.far.source === "own") $("farState").textContent = "your session's FBA stream (loopback)";
    setConn(`session ${e.detail.session_id.slice(0, 8)}${room ? ` → room ${room}` : ""}`, "ok");
  });
  session.addEventListener("reconnecting", (e) => {
    state.connected = false;
    setConn(`reconnecting (${e.detail.attempt})…`, "bad");
  });
  session.addEventListener("reconnected", () => {
    state.connected = true;
    state.reconnects += 1;
    setConn(`resumed (${state.reconnects})${room ? ` → room ${room}` : ""}`, "ok");
  });
  session.addEventListener("close", (e) => {
    state.connected = false;
    state.closed = e.detail;
    setConn(`closed ${e.detail.code ?? ""}`, "bad");
    if (e.detail.code !== 1000) log(`session closed: ${e.detail.code} ${e.detail.reason}`);
  });
  session.addEventListener("error", (e) => log(`${e.detail.code}: ${e.detail.message}`));
  session.addEventListener("frame", (e) => {
    const { reply, fbaFrame, fbaFrames, sentAt } = e.detail;
    if (record) {
      state.fbaLines.push(...fbaFrames.map(formatFrame)); // tests: the page's decode
      state.replyTs.push(reply.timestamp_ms);
    }
    state.nReplies += 1;
    state.status = reply.status;
    state.lastReplyFaps = reply.faps || null;
    if (state.firstReplyTs === undefined) state.firstReplyTs = reply.timestamp_ms;
    state.lastReplyTs = reply.timestamp_ms;
    if (sentAt) {
      state.ownLatencies.push(nowMs() - sentAt);
      if (state.ownLatencies.length > MAX_LATENCIES) state.ownLatencies.shift();
      $("lat").textContent = `${nowMs() - sentAt} ms`;
    }
    showParams(reply);
    drawOverlay(reply.status === "detecting" || reply.status === "lost" ? null : reply.points);
    $("fbaBytes").textContent = `${session._decoder.bytes.length} B`;
    if (state.far.source === "own") {
      drawFar(fbaFrame, reply.timestamp_ms);
      if (reply.status === "tracking" && reply.points) pickSnapshot(reply);
    }
  });
  return session.connect();
}

function startWatcher(room) {
  $("farTitle").textContent = `room ${room}`;
  state.far.source = `room:${room}`;
  const w = new RoomWatcher(`${wsBase}/v1/rooms/${encodeURIComponent(room)}`, {
    apiKey: $("key").value || null,
  });
  watcher = w;
  state.watcher = watcher;
  const show = (s) => {
    state.far.state = s;
    $("farState").textContent = s;
  };
  watcher.addEventListener("room", (e) => show(`room ${e.detail.room}: ${e.detail.state}`));
  watcher.addEventListener("publisher", (e) => {
    farFace.reset();
    farFace.setTexture(null);
    state.far.textured = false;
    show(`live: session ${e.detail.session_id.slice(0, 8)} at ${e.detail.fps} fps`);
  });
  watcher.addEventListener("snapshot", async (e) => {
    const s = e.detail;
    const bytes = Uint8Array.from(atob(s.jpeg_base64), (c) => c.charCodeAt(0));
    await textureFrom(new Blob([bytes], { type: "image/jpeg" }), s.points).catch((err) => log(`snapshot: ${err}`));
  });
  watcher.addEventListener("frame", (e) => drawFar(e.detail.fbaFrame, e.detail.msg.timestamp_ms));
  watcher.addEventListener("end", () => {
    state.far.nEnded += 1;
    show("the publisher left");
  });
  watcher.addEventListener("reconnecting", (e) => show(`reconnecting (${e.detail.attempt})…`));
  watcher.addEventListener("error", (e) => log(`room: ${e.detail.message}`));
  watcher.addEventListener("close", (e) => {
    show(`closed ${e.detail.code ?? ""} ${e.detail.reason || ""}`);
    // a call goes on: watch the room again for the next publisher
    if (watcher === w && !stopping) {
      watcher = null;
      setTimeout(() => startWatcher(room).catch((err) => log(`room: ${err.reason || err}`)), 1000);
    }
  });
  return w.connect();
}

async function start() {
  $("start").disabled = true;
  stopping = false;
  try {
    if (!player) await loadModel();
    const watch = $("watch").value.trim();
    state.far.source = watch ? `room:${watch}` : "own";
    if (watch && !watcher) await startWatcher(watch);
    camera = await navigator.mediaDevices.getUserMedia({ video: { width: 640, height: 480 }, audio: false });
    video.srcObject = camera;
    await video.play();
    $("youInfo").textContent = `${video.videoWidth}x${video.videoHeight}`;
    await startSession();
    capturing = true;
    scheduleFrame();
    $("stop").disabled = false;
    $("download").disabled = false;
  } catch (exc) {
    log(`could not start: ${exc && exc.reason ? `${exc.code} ${exc.reason}` : exc}`);
    $("start").disabled = false;
  }
}

async function stop() {
  capturing = false;
  stopping = true;
  $("stop").disabled = true;
  if (session && !session.closed) {
    try {
      await session.end();
    } catch (exc) {
      log(`end: ${exc.reason || exc}`);
    }
  }
  if (camera) for (const t of camera.getTracks()) t.stop();
  $("start").disabled = false;
  setConn("ended");
}

$("download").addEventListener("click", () => {
  if (!session) return;
  const url = URL.createObjectURL(new Blob([session.fbaBytes()], { type: "application/octet-stream" }));
  const a = document.createElement("a");
  a.href = url;
  a.download = "facetrack.fba";
  a.click();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
});
$("start").addEventListener("click", start);
$("stop").addEventListener("click", stop);
window.facetrackStop = stop;
loadModel()
  .then(() => {
    const watch = params.get("watch");
    if (params.get("autostart") === "1") return start();
    if (watch) return startWatcher(watch);
    return null;
  })
  .catch((exc) => log(String(exc)));
