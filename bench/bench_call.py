"""End-to-end latency of a call on loopback: camera frame -> the far end's painted frame.

Two Chromium pages against a real ``facetrack serve`` (one uvicorn worker, compute processes):
page A publishes its fake webcam (a real clip as .y4m) to a room, page B only watches that
room. For every frame B paints, ``latency = painted - captured`` on the machine's shared clock
(``performance.timeOrigin + performance.now()`` in both pages): capture is when page A gets
the camera frame (``requestVideoFrameCallback``; its ``captureTime`` where Chromium gives it),
painted is B's next animation frame after drawing the FBA frame. This includes A's JPEG
encoding, the WebSocket, decode + tracking + FAPs + FBA coding on the server, the room relay,
B's FBA decoding and drawing. Also reported: A's own loopback (its far end plays its own
stream: no room) and A's frame -> reply round trip.

    .venv/bin/python bench/bench_call.py --seconds 20
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.browser.conftest import CHROMIUM, Serve, write_y4m  # noqa: E402


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def summary(name: str, xs: list[float]) -> dict:
    if not xs:
        return {"what": name, "n": 0}
    return {"what": name, "n": len(xs), "median_ms": statistics.median(xs),
            "p95_ms": pct(xs, 0.95), "max_ms": max(xs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measuring time (after warm-up)")
    ap.add_argument("--warmup", type=float, default=6.0)
    ap.add_argument("--clip", default=None, help="default: liveportrait_driving/d3.mp4")
    ap.add_argument("--port", type=int, default=18150)
    ap.add_argument("--mode", default="live", choices=["live", "lossless"])
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    from service.settings import data_dir

    default_clip = data_dir() / "faces" / "liveportrait_driving" / "d3.mp4"
    clip = Path(args.clip) if args.clip else default_clip
    tmp = Path(tempfile.mkdtemp(prefix="bench-call-"))
    y4m = write_y4m(clip, tmp / "cam.y4m")
    serve = Serve(tmp, port=args.port)
    serve.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
                "--no-sandbox", "--disable-gpu", "--use-fake-ui-for-media-stream",
                "--use-fake-device-for-media-stream", f"--use-file-for-fake-video-capture={y4m}",
            ])
            pages = {}
            for name, query in (("A", f"?autostart=1&room=bench&mode={args.mode}"),
                                ("B", "?watch=bench")):
                ctx = browser.new_context(viewport={"width": 1300, "height": 900})
                ctx.grant_permissions(["camera"])
                pages[name] = ctx.new_page()
                pages[name].goto(serve.url + "/" + query)
            a, b = pages["A"], pages["B"]
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not b.evaluate("facetrack.far.nDrawn > 10"):
                time.sleep(0.5)
            if not b.evaluate("facetrack.far.nDrawn > 10"):
                raise SystemExit(f"page B never played the room: {b.evaluate('facetrack.far')}")
            time.sleep(args.warmup)
            reset = ("facetrack.latencies.length = 0; facetrack.ownLatencies.length = 0;"
                     " facetrack.captureToSend.length = 0;"
                     " [facetrack.session ? facetrack.session.stats.nSent : 0,"
                     "  facetrack.far.nDrawn]")
            a0 = a.evaluate(reset)
            b0 = b.evaluate(reset)
            time.sleep(args.seconds)
            call = b.evaluate("facetrack.latencies.slice()")
            own = a.evaluate("facetrack.latencies.slice()")
            rtt = a.evaluate("facetrack.ownLatencies.slice()")
            enc = a.evaluate("facetrack.captureToSend.slice()")
            a1 = a.evaluate("[facetrack.session.stats.nSent, facetrack.far.nDrawn,"
                            " facetrack.session.stats.nDropped, facetrack.captureClock]")
            b1 = b.evaluate("facetrack.far.nDrawn")
            browser.close()
    finally:
        serve.stop()
    load = os.getloadavg()
    out = {
        "clip": clip.name, "mode": args.mode, "seconds": args.seconds,
        "capture_clock": a1[3],
        "frames_sent_per_s": (a1[0] - a0[0]) / args.seconds,
        "far_end_frames_per_s": (b1 - b0[1]) / args.seconds,
        "server_dropped_total": a1[2],
        "loadavg": [round(x, 2) for x in load],
        "results": [summary("call: A camera -> B far end painted (room)", call),
                    summary("loopback: A camera -> A far end painted (own stream)", own),
                    summary("A camera frame -> its JPEG sent (canvas toBlob)", enc),
                    summary("A frame sent -> its reply (server: decode, track, FBA)", rtt)],
    }
    print(json.dumps(out, indent=2))
    print()
    print("| path | n | median ms | p95 ms | max ms |")
    print("|---|---|---|---|---|")
    for r in out["results"]:
        if r["n"]:
            print(f"| {r['what']} | {r['n']} | {r['median_ms']:.0f} | {r['p95_ms']:.0f} | "
                  f"{r['max_ms']:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
