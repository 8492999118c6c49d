"""Browser tests: Debian's chromium driven by Playwright, a fake webcam from a real clip, and a
real ``facetrack serve`` (uvicorn on loopback).

Outside CI the tests skip (with the reason) when chromium or Playwright is absent; in CI
(``CI`` set) they fail instead: ``.ci/run`` installs chromium.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CAM_W, CAM_H, CAM_FPS = 640, 480, 25


def _need(what: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{what} (CI must install it: .ci/run)")
    pytest.skip(what)


@pytest.fixture(scope="session")
def chromium() -> str:
    if not (Path(CHROMIUM).is_file() and os.access(CHROMIUM, os.X_OK)):
        _need(f"{CHROMIUM} is absent: apt-get install -y chromium")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _need("Playwright for Python is absent: pip install -e '.[dev]'")
    return CHROMIUM


def write_y4m(clip: Path, out: Path, max_frames: int = 400) -> Path:
    """A fake-webcam file from a real clip: 640x480 I420 at 25 fps (YUV4MPEG2).

    The clip is scaled to fit 640x480 and centred on grey (aspect kept).
    """
    cap = cv2.VideoCapture(str(clip))
    n = 0
    with out.open("wb") as fh:
        fh.write(f"YUV4MPEG2 W{CAM_W} H{CAM_H} F{CAM_FPS}:1 Ip A1:1 C420jpeg\n".encode())
        while n < max_frames:
            ok, img = cap.read()
            if not ok:
                break
            h, w = img.shape[:2]
            k = min(CAM_W / w, CAM_H / h)
            sw, sh = round(w * k), round(h * k)
            canvas = np.full((CAM_H, CAM_W, 3), 96, np.uint8)
            y0, x0 = (CAM_H - sh) // 2, (CAM_W - sw) // 2
            small = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)
            canvas[y0 : y0 + sh, x0 : x0 + sw] = small
            img = canvas
            yuv = np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2YUV_I420))
            fh.write(b"FRAME\n" + yuv.tobytes())
            n += 1
    cap.release()
    if n == 0:
        raise RuntimeError(f"no frames read from {clip}")
    return out


@pytest.fixture(scope="session")
def webcam(tmp_path_factory, data_dir) -> Path:
    # a real clip with head motion and a mouth that opens wide near its end (jaw drop ~0.7)
    clip = data_dir / "faces" / "liveportrait_driving" / "d3.mp4"
    return write_y4m(clip, tmp_path_factory.mktemp("webcam") / "d3.y4m")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Serve:
    """A real ``facetrack serve`` process (one uvicorn worker, one compute process)."""

    def __init__(self, log_dir: Path, port: int | None = None, **env: str) -> None:
        self.env = env
        self.port = port or free_port()
        self.log_dir = log_dir
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.n_starts = 0

    def start(self, timeout_s: float = 90) -> None:
        exe = shutil.which("facetrack", path=str(Path(sys.executable).parent)) or "facetrack"
        env = dict(os.environ, FACETRACK_IDLE_TIMEOUT_S="30", FACETRACK_MAX_FPS="30", **self.env)
        self.n_starts += 1
        log = (self.log_dir / f"serve-{self.port}-{self.n_starts}.log").open("w")
        self.proc = subprocess.Popen(
            [exe, "serve", "--host", "127.0.0.1", "--port", str(self.port), "--workers", "1",
             "--compute-processes", "1", "--log-level", "warning"],
            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
        )
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"facetrack serve exited: {self.log()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"facetrack serve not ready in {timeout_s} s: {self.log()}")

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()  # SIGTERM: uvicorn closes the sessions with 1012
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc = None

    def log(self) -> str:
        return (self.log_dir / f"serve-{self.port}-{self.n_starts}.log").read_text()[-3000:]

    def has_rooms(self) -> bool:
        """Whether the server speaks the room protocol (``/v1/rooms/{room}``)."""
        import json

        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        try:
            with connect(f"ws://127.0.0.1:{self.port}/v1/rooms/probe", open_timeout=5) as ws:
                ws.send(json.dumps({"type": "watch", "protocol": 1, "api_key": None}))
                return json.loads(ws.recv(timeout=5)).get("type") == "room"
        except (InvalidStatus, WebSocketException, OSError, TimeoutError, ValueError):
            return False


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = Serve(tmp_path_factory.mktemp("serve"))
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def browser(chromium, webcam):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=chromium,
            headless=True,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--use-fake-ui-for-media-stream",
                "--use-fake-device-for-media-stream",
                f"--use-file-for-fake-video-capture={webcam}",
                "--autoplay-policy=no-user-gesture-required",
            ],
        )
        yield b
        b.close()


@pytest.fixture()
def new_page(browser, tmp_path):
    """Pages in fresh contexts with the camera allowed; page errors fail the test."""
    contexts, errors = [], []

    def make(url: str):
        ctx = browser.new_context(viewport={"width": 1300, "height": 900})
        ctx.grant_permissions(["camera"])
        contexts.append(ctx)
        page = ctx.new_page()
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        return page

    yield make
    for ctx in contexts:
        ctx.close()
    assert not errors, errors


def wait_for(page, expr: str, timeout_s: float = 60.0, what: str = ""):
    """Poll a JavaScript expression until truthy; fail with the page's state otherwise."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = page.evaluate(expr)
        if v:
            return v
        time.sleep(0.25)
    state = page.evaluate(
        "JSON.stringify({status: facetrack.status, n: facetrack.nReplies, far: facetrack.far,"
        " errors: facetrack.errors.slice(-5), closed: facetrack.closed})"
    )
    pytest.fail(f"timed out waiting for {what or expr}: {state}")
