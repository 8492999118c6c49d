// k6 load generator for bench_service.py --client k6: N live 25 fps sessions of JPEG frames.
//
// A Go load generator (k6/ws) in place of the Python clients, so that less of the machine the
// server shares goes to generating load. Each VU is one session: the hello, then a frame
// every 40 ms (the frame clocks spread over one period, as independent cameras), for
// SECONDS; then the end message, and the session ends with the server's end reply. Every
// reply's round trip (send to the reply's arrival), the server's own latency and track
// time go out as metric samples (k6 --out json), with the seq, so bench_service.py counts
// steady-state frames as it does for its own clients.
//
// Environment: URL (ws://host:port/v1/track), N (sessions), SECONDS, FRAMES (a file listing
// JPEG paths, one per line), STEADY_AFTER (frames of a session before it counts as steady).
// k6 has no sub-millisecond clock: round trips are whole milliseconds (Date.now()).
import ws from "k6/ws";
import { Trend, Counter } from "k6/metrics";

const N = parseInt(__ENV.N, 10);
const SECONDS = parseFloat(__ENV.SECONDS);
const PATHS = open(__ENV.FRAMES).split("\n").filter((p) => p.length > 0);
const JPEGS = PATHS.map((p) => new Uint8Array(open(p, "b")));

const rtt = new Trend("ft_rtt_ms");
const srv = new Trend("ft_server_latency_ms");
const trk = new Trend("ft_track_ms");
const sent = new Counter("ft_sent");
const done = new Counter("ft_done");
const dropped = new Counter("ft_dropped");
const steadySent = new Counter("ft_steady_sent");
const STEADY_AFTER = parseInt(__ENV.STEADY_AFTER || "25", 10);

export const options = {
  scenarios: {
    live: {
      executor: "per-vu-iterations",
      vus: N,
      iterations: 1,
      maxDuration: `${Math.ceil(SECONDS + 60)}s`,
    },
  },
  summaryTrendStats: ["p(50)", "p(95)", "p(99)", "count"],
};

function frameMessage(seq, tsMs, jpeg) {
  // service/web/protocol.py FRAME_HEADER "<IIq": seq, flags, timestamp_ms; then the image
  const buf = new Uint8Array(16 + jpeg.length);
  const dv = new DataView(buf.buffer);
  dv.setUint32(0, seq, true);
  dv.setUint32(4, 0, true);
  dv.setUint32(8, tsMs % 4294967296, true);
  dv.setUint32(12, Math.floor(tsMs / 4294967296), true);
  buf.set(jpeg, 16);
  return buf.buffer;
}

export default function () {
  const phaseMs = ((__VU - 1) * 40) / N;
  const hello = {
    type: "hello", protocol: 1, frame: { encoding: "jpeg" }, mode: "live", fps: 25,
    outputs: { json: true, fba: true },
  };
  ws.connect(__ENV.URL, {}, function (socket) {
    const sentAt = {};
    let i = 0;
    let t0 = 0;
    socket.on("open", () => socket.send(JSON.stringify(hello)));
    socket.on("binaryMessage", () => {});
    socket.on("message", (text) => {
      if (text.startsWith('{"type":"frame"')) {  // the frame replies, without a JSON parse
        const seq = parseInt(text.slice(text.indexOf('"seq":') + 6), 10);
        const tags = { seq: String(seq) };
        rtt.add(Date.now() - sentAt[seq], tags);
        const at = (key) => parseFloat(text.slice(text.indexOf(key) + key.length));
        srv.add(at('"latency_ms":'), tags);
        trk.add(at('"track_ms":'), tags);
        return;
      }
      const msg = JSON.parse(text);
      if (msg.type === "ready") {
        socket.setTimeout(() => {
          t0 = Date.now();
          const tick = () => {
            const now = Date.now();
            if (now - t0 >= SECONDS * 1000) {
              steadySent.add(Math.max(0, i - STEADY_AFTER));
              socket.send(JSON.stringify({ type: "end" }));
              return;
            }
            // catch up to the frame clock (as the Python clients do)
            while (t0 + i * 40 <= now) {
              sentAt[i] = Date.now();
              socket.sendBinary(frameMessage(i, i * 40, JPEGS[i % JPEGS.length]));
              sent.add(1);
              i += 1;
            }
            socket.setTimeout(tick, Math.max(1, t0 + i * 40 - Date.now()));
          };
          tick();
        }, Math.max(1, phaseMs));
      } else if (msg.type === "frame") {
        const tags = { seq: String(msg.seq) };
        rtt.add(Date.now() - sentAt[msg.seq], tags);
        srv.add(msg.latency_ms, tags);
        trk.add(msg.track_ms, tags);
      } else if (msg.type === "end") {
        done.add(msg.n_frames);
        dropped.add(msg.n_dropped);
        socket.close();
      }
    });
  });
}
