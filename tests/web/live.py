"""Helpers for tests against a real ``facetrack serve``: raw HTTP, a canary session, metrics."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from websockets.sync.client import connect

from service.web.protocol import pack_frame

from .conftest import LIVE_KEY


def hello(**kw) -> str:
    d = {"type": "hello", "frame": {"encoding": "jpeg"}, "mode": "live", "api_key": LIVE_KEY,
         "outputs": {"fba": False}}  # fmt: skip
    d.update(kw)
    return json.dumps(d)


def face_jpeg() -> bytes:
    """The first frame of the test clip as a JPEG (a face: replies carry the mesh)."""
    import cv2

    from .conftest import clip_path

    cap = cv2.VideoCapture(str(clip_path()))
    ok, img = cap.read()
    cap.release()
    assert ok
    return cv2.imencode(".jpg", img)[1].tobytes()


def metric(server, name: str) -> float:
    text = httpx.get(server.http_url + "/metrics", headers={"X-API-Key": LIVE_KEY}, timeout=5).text
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            total += float(line.rsplit(" ", 1)[1])
    return total


def raw_http(port: int, request: bytes, timeout: float = 10.0) -> tuple[bytes, float]:
    """Send raw bytes; returns everything the server sent until it closed, and when (s)."""
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        with contextlib.suppress(OSError):
            s.sendall(request)
        return read_until_closed(s), time.monotonic() - t0


def read_until_closed(s: socket.socket) -> bytes:
    out = b""
    with contextlib.suppress(OSError):  # a reset after the answer is a close too
        while chunk := s.recv(65536):
            out += chunk
    return out


def server_connections(port: int) -> set[int]:
    """Remote ports of the TCP connections the server (local ``port``) still has, any state
    but LISTEN and TIME_WAIT (from /proc/net/tcp: loopback, both ends are in it)."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        parts = line.split()
        local, remote, state = parts[1], parts[2], parts[3]
        if int(local.split(":")[1], 16) == port and state not in ("0A", "06"):
            out.add(int(remote.split(":")[1], 16))
    return out


@dataclass
class Window:
    """Replies the canary got between ``t0`` and ``t1`` (monotonic seconds)."""

    t0: float
    t1: float = 0.0
    reply_times: list[float] = field(default_factory=list)
    before: float = 0.0  # the last reply before t0
    client_lag_s: float = 0.0  # how late the canary's own sends were (client starvation)

    @property
    def max_gap_s(self) -> float:
        times = [self.before or self.t0, *self.reply_times, self.t1]
        return max(b - a for a, b in zip(times, times[1:], strict=False))

    @property
    def server_gap_s(self) -> float:
        """The largest gap less the canary's own lateness: what the server is responsible for."""
        return max(0.0, self.max_gap_s - self.client_lag_s)


class Canary:
    """An honest live session streaming real JPEG frames at ``fps``; records reply times.

    A sender thread paces the frames by the clock (and records how late it ran: a starved
    client is not the server's fault); the receiver thread records when each frame reply
    arrives. :meth:`window` gives the largest reply gap during a ``with`` block.
    """

    def __init__(self, url: str, jpegs: list[bytes], fps: float = 25.0) -> None:
        self.url = url
        self.jpegs = jpegs
        self.period = 1.0 / fps
        self.replies: list[tuple[float, dict]] = []
        self.errors: list[dict] = []
        self.lags: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.ws = connect(url, max_size=None, open_timeout=20).__enter__()
        self.ws.send(hello())
        ready = json.loads(self.ws.recv(timeout=20))
        assert ready["type"] == "ready", ready
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._send, self._recv)]
        for t in self._threads:
            t.start()

    def _send(self) -> None:
        t_start = time.monotonic()
        k = 0
        while not self._stop.is_set():
            due = t_start + k * self.period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            now = time.monotonic()
            with self._lock:
                self.lags.append((now, now - due))
            try:
                self.ws.send(pack_frame(k, 1 + k * 40, self.jpegs[k % len(self.jpegs)]))
            except Exception:
                return
            k += 1
            if now - due > 1.0:  # fell far behind (machine starved): restart the clock
                t_start = now - (k - 1) * self.period

    def _recv(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:
                return
            if isinstance(msg, bytes):
                continue
            d = json.loads(msg)
            with self._lock:
                if d["type"] == "frame":
                    self.replies.append((time.monotonic(), d))
                elif d["type"] == "error":
                    self.errors.append(d)

    @contextlib.contextmanager
    def window(self, settle_s: float = 0.6) -> Iterator[Window]:
        """Measure reply gaps from entry until ``settle_s`` after the block."""
        w = Window(time.monotonic())
        with self._lock:
            before = [t for t, _ in self.replies]
        w.before = before[-1] if before else 0.0
        yield w
        time.sleep(settle_s)
        w.t1 = time.monotonic()
        with self._lock:
            w.reply_times = [t for t, _ in self.replies if w.t0 <= t <= w.t1]
            lags = [lag for t, lag in self.lags if w.t0 <= t <= w.t1]
        w.client_lag_s = max(lags, default=0.0)

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(Exception):
            self.ws.send(json.dumps({"type": "end"}))
        time.sleep(0.2)
        with contextlib.suppress(Exception):
            self.ws.close()
        for t in self._threads:
            t.join(5)
