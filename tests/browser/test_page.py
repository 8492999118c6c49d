"""The served page in Chromium with a fake webcam (a real clip) against a real ``facetrack serve``.

What a new user sees at ``/``: the camera with the tracked mesh, the tracker state, and the far
end (the face animated from the FBA stream alone, decoded in the page). Screenshots are saved
to ``out/browser/`` for people to look at; the tests check their pixels.
"""

from __future__ import annotations

import base64
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.browser.conftest import Serve, wait_for

pytestmark = pytest.mark.slow

SHOTS = Path(__file__).resolve().parents[2] / "out" / "browser"
BG = np.array([24, 24, 24])  # the far-end canvas background (#181818)


def shot(page, selector: str, name: str) -> np.ndarray:
    SHOTS.mkdir(parents=True, exist_ok=True)
    png = page.locator(selector).screenshot(path=str(SHOTS / f"{name}.png"))
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def face_fraction(img: np.ndarray) -> float:
    """Share of the far-end canvas that is not background."""
    return float((np.abs(img.astype(int) - BG).sum(axis=2) > 40).mean())


def far_end_shots(page, name: str, n: int = 6, gap_s: float = 0.6) -> list[np.ndarray]:
    out = []
    for k in range(n):
        out.append(shot(page, "#far", f"{name}_{k}"))
        time.sleep(gap_s)
    return out


def check_animated_face(imgs: list[np.ndarray]) -> None:
    for img in imgs:
        frac = face_fraction(img)
        assert 0.12 < frac < 0.8, f"far end shows no face ({frac:.2f} of the canvas)"
        h, w = img.shape[:2]
        centre = img[h // 3 : 2 * h // 3, w // 3 : 2 * w // 3].reshape(-1, 3).astype(int)
        b, g, r = centre.mean(axis=0)
        assert r > b + 10 and r > 60, f"face centre not skin coloured ({b:.0f},{g:.0f},{r:.0f})"
    # the face moves: successive screenshots differ (head and mouth), not only by noise
    pairs = zip(imgs, imgs[1:], strict=False)
    diffs = [float(np.abs(a.astype(int) - b.astype(int)).mean()) for a, b in pairs]
    assert max(diffs) > 0.5, f"the far end does not move: mean abs differences {diffs}"


MOUTH_JS = """(() => [facetrack.far.lastFaps["3"] || 0, facetrack.far.mouth,
                      document.getElementById("far").toDataURL("image/png")])()"""
JAW_JS = """(() => facetrack.far.lastFaps["3"] || 0)()"""


def check_mouth_opens(page, duration_s: float = 18.0) -> None:
    """Over one loop of the clip the far end's mouth opens: background shows between the lips.

    The jaw FAP, the outer lip contour's box (feature points 8.1-8.4) and the canvas pixels
    are read in one evaluation, so they belong to the same drawn frame. The jaw FAP alone is
    polled every 50 ms, and the canvas is read only when it is below or above every value
    so far: reading the canvas takes long on a loaded machine, and a clip's widest opening
    lasts well under a second, so a canvas read on every poll could miss it.
    """
    samples = []
    lo, hi = float("inf"), float("-inf")
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        jaw0 = page.evaluate(JAW_JS)
        if lo <= jaw0 <= hi:
            time.sleep(0.05)
            continue
        jaw, box, url = page.evaluate(MOUTH_JS)
        lo, hi = min(lo, jaw), max(hi, jaw)
        img = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8),
                           cv2.IMREAD_COLOR)
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        mouth = img[max(0, y0) : y1 + 1, max(0, x0) : x1 + 1].astype(int)
        # the canvas background (#181818) shows through an open mouth
        dark = int((np.abs(mouth - BG).max(axis=2) < 12).sum()) if mouth.size else 0
        samples.append((jaw, dark, img, y1 - y0, (x0, y0, x1, y1)))
    assert samples, "the far end drew nothing"
    samples.sort(key=lambda t: t[0])
    closed, opened = samples[0], samples[-1]
    SHOTS.mkdir(parents=True, exist_ok=True)
    for name, smp in (("closed", closed), ("open", opened)):
        cv2.imwrite(str(SHOTS / f"far_mouth_{name}.png"), smp[2])
        boxed = smp[2].copy()
        cv2.rectangle(boxed, smp[4][:2], smp[4][2:], (0, 255, 255), 1)
        cv2.imwrite(str(SHOTS / f"far_mouth_{name}_box.png"), boxed)
    assert opened[0] > closed[0] + 200, f"open_jaw only spans {closed[0]}..{opened[0]}"
    assert opened[3] > closed[3] + 5, f"lips {closed[3]} px apart closed, {opened[3]} open"
    # an area, not a share: a closed mouth's box is a few pixels high
    assert opened[1] > max(300, 2 * closed[1]), (
        f"no mouth opening: {closed[1]} background pixels between the lips closed, "
        f"{opened[1]} open (jaw {closed[0]} vs {opened[0]})"
    )


def fba_from_page(page) -> tuple[bytes, int]:
    """The FBA stream the page collected (closed validly) and the planes the page decoded."""
    got = page.evaluate(
        "(() => { const b = facetrack.session.fbaBytes(); let s = '';"
        " for (let i = 0; i < b.length; i += 8192)"
        "   s += String.fromCharCode(...b.subarray(i, i + 8192));"
        " return [btoa(s), facetrack.session.stats.nPlanes,"
        "         facetrack.lastReplyTs - facetrack.firstReplyTs, facetrack.replyTs.slice()]; })()"
    )
    fba_from_page.span_ms = got[2]
    fba_from_page.reply_ts = got[3]
    return base64.b64decode(got[0]), got[1]


def expected_pts(timestamps: list[int], frame_rate: float) -> list[float]:
    """Each frame's decoder time by docs/protocol.md "The stream clock": time 0 at the first
    frame; a frame ``g >= 1`` slots (rounded) after the next free one takes the slot ``g``
    periods on (a repeat plane skips the rest); an earlier one takes the next free slot, one
    period after the last (a skip cannot be negative)."""
    period = 1000.0 / frame_rate
    out, nxt = [], 0.0
    for ts in timestamps:
        t = ts - timestamps[0]
        gap = round((t - nxt) / period)
        slot = nxt + gap * period if gap >= 1 else nxt
        out.append(slot)
        nxt = slot + period
    return out


def test_page_tracks_a_face_and_plays_it_at_the_far_end(serve, new_page):
    from service.fap.fba import decode, format_frames

    page = new_page(serve.url + "/?autostart=1&record=1")
    wait_for(page, "facetrack.status === 'tracking' && facetrack.nPointsDrawn === 113", 60,
             "the tracker to reach tracking with 113 points on screen")
    wait_for(page, "facetrack.far.nDrawn > 50 && facetrack.far.textured", 60,
             "the far end to draw 50 frames, textured from the snapshot")
    # the points are on the face: inside the frame, face-sized
    pts = np.array(page.evaluate("facetrack.lastPoints"))
    assert pts.shape == (113, 2)
    assert (pts[:, 0] > 0).all() and (pts[:, 0] < 640).all() and (pts[:, 1] > 0).all()
    width = pts[:, 0].max() - pts[:, 0].min()
    assert 60 < width < 500, width
    stage = shot(page, "#stage", "you")
    green = (stage[:, :, 1] > 180) & (stage[:, :, 2] < 140) & (stage[:, :, 0] < 140)
    assert green.mean() > 0.002, "no mesh drawn over the video"
    status = page.inner_text("#status")
    assert status in ("tracking", "recovering")
    shot(page, "body", "page")
    check_animated_face(far_end_shots(page, "far_own"))
    # the far end's FAPs (decoded in the page from the FBA bytes) follow the person
    faps = page.evaluate("facetrack.far.lastFaps")
    assert faps and any(abs(v) > 0 for v in faps.values())
    check_mouth_opens(page)
    # the stream the page collected is a valid FBA stream for our Python decoder
    data, n_planes = fba_from_page(page)
    frames = decode(data)
    assert len(frames) == n_planes
    # frame for frame, the page's incremental JS decoding equals our Python decoder's
    lines = page.evaluate("facetrack.fbaLines.slice()")  # read after the bytes: maybe more
    py_lines = format_frames(frames).splitlines()
    assert lines[: len(py_lines)] == py_lines
    # the stream clock: the last frame plays at the time the clock's rule gives its capture
    # time (within half a period of it, later only where frames came faster than fps), and
    # never more than half a period after it
    span, ts = fba_from_page.span_ms, fba_from_page.reply_ts
    assert ts[-1] - ts[0] == span
    want = expected_pts(ts, frames[-1].frame_rate)[-1]
    assert abs(frames[-1].pts_ms - want) <= 1, (frames[-1].pts_ms, want, span)
    assert frames[-1].pts_ms >= span - 20 - 1, (frames[-1].pts_ms, span)
    assert sum(1 for f in frames if f.faps and any(f.faps.values())) > 30
    page.evaluate("facetrackStop()")
    wait_for(page, "facetrack.session.endReply !== null", 20, "the end reply")
    data, n_planes = fba_from_page(page)
    assert len(decode(data)) == n_planes  # complete with the server's end chunk
    with page.expect_download() as dl:  # what a user saves with "Download .fba"
        page.click("#download")
    saved = Path(dl.value.path()).read_bytes()
    assert saved == data and saved.endswith(b"\x00\x00\x01\xb1")


def test_two_page_call_through_rooms(serve, new_page):
    if not serve.has_rooms():
        pytest.skip("this server has no /v1/rooms yet (the rooms work is not merged)")
    a = new_page(serve.url + "/?autostart=1&room=callA&watch=callB")
    b = new_page(serve.url + "/?autostart=1&room=callB&watch=callA")
    for page, name in ((a, "A"), (b, "B")):
        wait_for(page, "facetrack.status === 'tracking'", 60, f"page {name} tracking")
    for page, name in ((a, "A"), (b, "B")):
        wait_for(page, "facetrack.far.nDrawn > 40", 60, f"page {name}'s far end playing the other")
        assert page.evaluate("facetrack.far.source") == f"room:call{'B' if name == 'A' else 'A'}"
    shot(a, "body", "call_page_A")
    shot(b, "body", "call_page_B")
    check_animated_face(far_end_shots(a, "call_far_A", n=4))
    check_animated_face(far_end_shots(b, "call_far_B", n=4))
    # B leaves: A's far end hears the end of B's stream
    b.evaluate("facetrackStop()")
    wait_for(a, "facetrack.far.nEnded >= 1", 20, "A to see B leave")


def test_page_resumes_after_the_server_restarts(tmp_path, new_page):
    """As deployed: API keys and an Origin allow-list (the service's own page always works)."""
    from service.fap.fba import decode

    s = Serve(tmp_path, FACETRACK_API_KEYS="k-browser", FACETRACK_ALLOWED_ORIGINS="https://example.com")
    s.start()
    try:
        wrong = new_page(s.url + "/?autostart=1&key=nope")
        wait_for(wrong, "facetrack.errors.some((e) => e.includes('4001'))", 30,
                 "a wrong API key to be refused with 4001")
        wrong.close()
        page = new_page(s.url + "/?autostart=1&mode=lossless&key=k-browser")
        wait_for(page, "facetrack.status === 'tracking' && facetrack.far.nDrawn > 20", 60,
                 "tracking before the restart")
        before = page.evaluate("facetrack.nReplies")
        s.stop()
        wait_for(page, "facetrack.connected === false", 20, "the page to see the server go")
        s.start()
        wait_for(page, "facetrack.reconnects >= 1", 60, "the page to resume")
        wait_for(page, f"facetrack.nReplies > {before + 40} && facetrack.status === 'tracking'",
                 60, "tracking again after the restart")
        drawn = page.evaluate("facetrack.far.nDrawn")
        wait_for(page, f"facetrack.far.nDrawn > {drawn + 20}", 30, "the far end to keep playing")
        errs = page.evaluate("facetrack.errors")
        assert not [e for e in errs if "fba" in e.lower()], errs
        shot(page, "body", "after_restart")
        assert page.evaluate("facetrack.session.hello.api_key") == "k-browser"
        # the FBA stream spans both servers and stays one valid stream
        data, n_planes = fba_from_page(page)
        assert len(decode(data)) == n_planes
    finally:
        s.stop()
