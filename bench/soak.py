"""Bounded soak of a real ``facetrack serve``: honest sessions with churn, periodic bad inputs,
memory of the whole process tree (issue 12).

- ``--sessions`` honest live sessions (default 16), each streaming the test clip's JPEG frames
  at 25 fps for a random 20-60 s, then ``end``; a new one takes its place (churn). Every
  honest session must end with ``EndReply`` and close 1000, get no ``ErrorReply``, and its
  binary messages must decode as one FBA stream: anything else counts as an honest error.
- every ``--bad-every`` seconds one bad client from a fixed cycle: a bad hello, garbage and
  crafted frames (100 kB repeated-scan JPEG, 1 MB PNG bomb, 30000x30000 header, truncated
  JPEG), an oversize message, a 1 MB request header, a slowloris and an idle connection, a
  client that stops reading, a ``.txt`` upload and an upload with a bad calibration.
- the RSS of the server's process tree (event loop + compute processes) every 5 s; growth is
  the mean of the last minute over the mean of the minute after ``--warmup`` (default 120 s).

    .venv/bin/python bench/soak.py --minutes 10 [--sessions 16] [--json out.json]

The server runs as deployed (``facetrack serve``: one worker, one compute process per CPU).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import os
import random
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_service import load_jpegs  # noqa: E402

from client.api import TrackClient  # noqa: E402
from service.fap.fba import decode  # noqa: E402
from service.web.protocol import ErrorReply, pack_frame  # noqa: E402
from tests.client.conftest import free_port, start_server, stop_server, tree_rss_kib  # noqa: E402
from tests.web.crafted import png_bomb, repeated_scan_jpeg  # noqa: E402
from tests.web.helpers import jpeg_header  # noqa: E402

KEY = "soak-key"


def hello(**kw) -> str:
    d = {"type": "hello", "frame": {"encoding": "jpeg"}, "mode": "live", "api_key": KEY}
    d.update(kw)
    return json.dumps(d)


class Stats:
    def __init__(self) -> None:
        self.sessions = 0
        self.frames = 0
        self.replies = 0
        self.reconnects = 0
        self.honest_errors: list[str] = []
        self.bad_inputs: dict[str, int] = {}
        self.rss: list[tuple[float, dict[str, int]]] = []
        self.restarts: list[dict[str, object]] = []


async def honest(url: str, jpegs: list[bytes], stats: Stats, until: float, rng: random.Random):
    """One honest session through the sample client (``TrackClient``, which resumes after a
    1011/1012 on any replica); returns when it ended (well or not)."""
    duration = rng.uniform(20, 60)
    fba = io.BytesIO()
    try:
        client = TrackClient(url, frame={"encoding": "jpeg"}, mode="live", fps=25, api_key=KEY,
                             fba_file=fba, max_reconnects=20, open_timeout_s=30)  # fmt: skip
        async with client:

            async def reader() -> None:
                async for ev in client.events():
                    if isinstance(ev, ErrorReply):
                        stats.honest_errors.append(f"error reply: {ev.model_dump()}")

            task = asyncio.create_task(reader())
            t0 = time.monotonic()
            k = 0
            while time.monotonic() - t0 < duration and time.monotonic() < until:
                await client.send(jpegs[k % len(jpegs)], 1 + k * 40)
                stats.frames += 1
                k += 1
                await asyncio.sleep(max(0.0, t0 + k * 0.04 - time.monotonic()))
            end = await client.end(timeout_s=60)
            await asyncio.wait_for(task, 30)
        stats.replies += client.stats.n_replies
        stats.reconnects += client.stats.n_reconnects
        if end.n_frames != client.stats.n_replies:
            stats.honest_errors.append(f"end says {end.n_frames} frames, got "
                                       f"{client.stats.n_replies} replies")  # fmt: skip
        try:
            decode(fba.getvalue())  # the stream the session got is a valid FBA file
        except Exception:
            dump = Path(tempfile.gettempdir()) / f"soak-fail-{id(fba):x}.fba"
            dump.write_bytes(fba.getvalue())
            stats.honest_errors.append(f"FBA stream does not decode (saved to {dump})")
            raise
        stats.sessions += 1
    except Exception as exc:  # any failure of an honest session is counted
        stats.honest_errors.append(f"{type(exc).__name__}: {exc}")


async def honest_slot(url, jpegs, stats, until, seed):
    rng = random.Random(seed)
    await asyncio.sleep(rng.uniform(0, 3))
    while time.monotonic() < until - 5:
        await honest(url, jpegs, stats, until, rng)


# -- bad inputs --------------------------------------------------------------------------------


async def _bad_session(url: str, hello_text: str, frames: list[bytes], read: bool = True) -> None:
    with contextlib.suppress(Exception):
        async with connect(url, max_size=None, open_timeout=30) as ws:
            await ws.send(hello_text)
            for f in frames:
                await ws.send(f)
            if read:
                with contextlib.suppress(asyncio.TimeoutError, ConnectionClosed):
                    async with asyncio.timeout(3):
                        async for _ in ws:
                            pass


def _raw(port: int, data: bytes, wait: float = 0.0) -> None:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 10) as s:
        s.sendall(data)
        time.sleep(wait)
        s.settimeout(15)
        while s.recv(65536):
            pass


async def bad_input(kind: str, server, jpegs: list[bytes], payloads: dict[str, bytes]) -> None:
    url, port = server.ws_url, server.port
    if kind == "bad_hello":
        await _bad_session(url, '{"type": "hello", "frame": {"encoding": "webp"}}', [])
    elif kind == "bad_calibration":
        await _bad_session(url, hello(calibration={"shape_units": [1]}), [])
    elif kind == "garbage_frames":
        await _bad_session(url, hello(), [b"\x00" * 8, pack_frame(0, 1, b"junk" * 50),
                                          pack_frame(1, 2, jpeg_header(30000, 30000)),
                                          pack_frame(2, 3, jpegs[0][:-100])])  # fmt: skip
    elif kind == "repeated_scans":
        await _bad_session(url, hello(), [pack_frame(k, k + 1, payloads["scans"])
                                          for k in range(3)])  # fmt: skip
    elif kind == "png_bomb":
        await _bad_session(url, hello(frame={"encoding": "png"}),
                           [pack_frame(k, k + 1, payloads["bomb"]) for k in range(2)])  # fmt: skip
    elif kind == "oversize":
        await _bad_session(url, hello(), [pack_frame(0, 1, b"\xff\xd8" + bytes(5 << 20))])
    elif kind == "big_header":
        await asyncio.to_thread(_raw, port, b"GET /healthz HTTP/1.1\r\nX: " + b"a" * (1 << 20))
    elif kind == "slowloris":
        await asyncio.to_thread(_raw, port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n", 1.0)
    elif kind == "idle":
        await asyncio.to_thread(_raw, port, b"", 0.0)
    elif kind == "not_reading":
        with contextlib.suppress(Exception):
            async with connect(url, max_size=None, max_queue=1) as ws:
                await ws.send(hello(outputs={"points": True}))
                for k in range(300):
                    await ws.send(pack_frame(k, 1 + k * 10, jpegs[k % len(jpegs)]))
                    await asyncio.sleep(0.01)
    elif kind in ("txt_upload", "calibration_upload"):
        files = {"files": ("notes.txt", b"hello world\n" * 100, "text/plain")}
        data = {}
        if kind == "calibration_upload":
            files = {"files": ("a.jpg", jpegs[0], "image/jpeg")}
            data = {"options": json.dumps({"calibration": {"shape_units": [1]}})}
        async with httpx.AsyncClient(timeout=30) as c:
            await c.post(server.http_url + "/v1/track/file", files=files, data=data,
                         headers={"X-API-Key": KEY})  # fmt: skip
    else:
        raise KeyError(kind)


BAD_CYCLE = ["bad_hello", "garbage_frames", "repeated_scans", "png_bomb", "oversize",
             "big_header", "slowloris", "idle", "not_reading", "txt_upload",
             "calibration_upload", "bad_calibration"]  # fmt: skip


async def bad_loop(server, jpegs, stats, until, every: float) -> None:
    payloads = {"scans": repeated_scan_jpeg(3840, 2160, 100_000),
                "bomb": png_bomb(3840, 2160, 1 << 30)}  # fmt: skip
    k = 0
    while time.monotonic() < until - 10:
        await asyncio.sleep(every)
        kind = BAD_CYCLE[k % len(BAD_CYCLE)]
        k += 1
        asyncio.create_task(bad_input(kind, server, jpegs, payloads))
        stats.bad_inputs[kind] = stats.bad_inputs.get(kind, 0) + 1


# -- where it runs: a local ``facetrack serve`` or the compose stack ---------------------------


class LocalTarget:
    """One ``facetrack serve`` on loopback (one worker, a compute process per CPU)."""

    def __init__(self, tmp: Path) -> None:
        self.server = start_server(tmp, **SERVER_ENV)
        self.ws_url, self.http_url, self.port = (self.server.ws_url, self.server.http_url,
                                                 self.server.port)  # fmt: skip
        self.replicas = ["server"]

    def rss_kib(self) -> dict[str, int]:
        return {"server": self.server.rss_kib()}

    def metrics(self) -> list[str]:
        return [httpx.get(self.http_url + "/metrics", timeout=5).text]

    def close(self) -> None:
        stop_server(self.server)


class StackTarget:
    """The compose stack (docker/compose.yaml): nginx in front of ``replicas`` replicas.

    Needs dockerd and the image (``bash docker/build_local.sh all`` provides both)."""

    PROJECT = "facetrack-soak"

    def __init__(self, replicas: int) -> None:
        from service.settings import data_dir, model_dir

        self.port = free_port()
        self.env = {**os.environ, **SERVER_ENV, "FACETRACK_HTTP_PORT": str(self.port),
                    "FACETRACK_HOST_DATA_DIR": str(data_dir().resolve())}  # fmt: skip
        if (model_dir() / "default.npz").is_file():  # the host's model: no build in the stack
            self.env.setdefault("FACETRACK_MODELS", str(model_dir().resolve()))
        self.compose("down", "-v", "--remove-orphans", check=False)
        self.compose("up", "-d", "--scale", f"app={replicas}", timeout=1800)
        ids = self.compose("ps", "-q", "app").stdout.split()
        self.replicas = sorted(self._inspect(i, "{{.Name}}").lstrip("/") for i in ids)
        for c in self.replicas:
            self.wait_healthy(c)
        self.ws_url = f"ws://127.0.0.1:{self.port}/v1/track"
        self.http_url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.http_url + "/readyz", timeout=2).status_code == 200:
                    break
            time.sleep(0.5)

    def compose(self, *args: str, check: bool = True, timeout: float = 600):
        cmd = ["docker-compose", "-p", self.PROJECT, "-f", str(ROOT / "docker/compose.yaml"),
               *args]  # fmt: skip
        return subprocess.run(cmd, env=self.env, check=check, timeout=timeout,
                              capture_output=True, text=True)  # fmt: skip

    @staticmethod
    def _inspect(container: str, fmt: str) -> str:
        out = subprocess.run(["docker", "inspect", "-f", fmt, container], capture_output=True,
                             text=True, check=False)  # fmt: skip
        return out.stdout.strip()

    def wait_healthy(self, container: str, timeout: float = 240) -> float:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self._inspect(container, "{{.State.Health.Status}}") == "healthy":
                return time.monotonic() - t0
            time.sleep(0.5)
        raise RuntimeError(f"{container} not healthy after {timeout} s")

    def rss_kib(self) -> dict[str, int]:
        out = {}
        for c in self.replicas:
            pid = int(self._inspect(c, "{{.State.Pid}}") or 0)
            out[c] = tree_rss_kib(pid) if pid else 0
        return out

    def metrics(self) -> list[str]:
        texts = []
        for c in self.replicas:
            ip = self._inspect(c, "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}")
            with contextlib.suppress(httpx.HTTPError):
                texts.append(httpx.get(f"http://{ip}:8000/metrics", timeout=5).text)
        return texts

    def restart(self, name: str) -> float:
        """``docker restart`` (SIGTERM: its sessions close 1012 and resume elsewhere);
        returns the seconds until it is healthy again."""
        t0 = time.monotonic()
        subprocess.run(["docker", "restart", "--time", "20", name], check=True,
                       capture_output=True)  # fmt: skip
        return time.monotonic() - t0 + self.wait_healthy(name)

    def close(self) -> None:
        self.compose("down", "-v", "--remove-orphans", "--timeout", "20", check=False)


SERVER_ENV = {"FACETRACK_API_KEYS": KEY, "FACETRACK_MAX_FPS": "60",
              "FACETRACK_SEND_TIMEOUT_S": "2", "FACETRACK_IDLE_TIMEOUT_S": "10",
              "FACETRACK_MAX_MESSAGE_BYTES": str(4 << 20)}  # fmt: skip


async def rss_loop(target, stats, until) -> None:
    t0 = time.monotonic()
    while time.monotonic() < until:
        stats.rss.append((time.monotonic() - t0, await asyncio.to_thread(target.rss_kib)))
        await asyncio.sleep(5)


async def restart_loop(target, stats, t_start: float, at_s: float | None) -> None:
    if at_s is None:
        return
    await asyncio.sleep(max(0.0, t_start + at_s - time.monotonic()))
    name = target.replicas[0]
    t = time.monotonic() - t_start
    back_s = await asyncio.to_thread(target.restart, name)
    stats.restarts.append({"replica": name, "at_s": round(t, 1), "healthy_after_s":
                           round(back_s, 1)})  # fmt: skip


async def run(target, args, jpegs) -> Stats:
    stats = Stats()
    t_start = time.monotonic()
    until = t_start + args.minutes * 60
    url = target.ws_url
    tasks = [honest_slot(url, jpegs, stats, until, seed) for seed in range(args.sessions)]
    tasks += [bad_loop(target, jpegs, stats, until, args.bad_every),
              rss_loop(target, stats, until), restart_loop(target, stats, t_start,
                                                           args.restart_at)]  # fmt: skip
    await asyncio.gather(*tasks)
    return stats


def growth(stats: Stats, warmup: float) -> dict[str, dict[str, float | None]]:
    """Per process tree: mean RSS of the last minute over the mean of the minute after warm-up
    (for a restarted replica, warm-up counts from its restart)."""
    restarted = {r["replica"]: r["at_s"] + r["healthy_after_s"] for r in stats.restarts}
    out = {}
    names = stats.rss[0][1].keys() if stats.rss else []
    t_last = stats.rss[-1][0] if stats.rss else 0
    for name in names:
        t0 = restarted.get(name, 0.0) + warmup
        base = [r[name] for t, r in stats.rss if t0 <= t < t0 + 60 and r.get(name)]
        last = [r[name] for t, r in stats.rss if t >= t_last - 60 and r.get(name)]
        g = (statistics.mean(last) / statistics.mean(base) - 1) * 100 if base and last else None
        out[name] = {
            "rss_mib_warm": round(statistics.mean(base) / 1024, 1) if base else None,
            "rss_mib_last_minute": round(statistics.mean(last) / 1024, 1) if last else None,
            "rss_mib_max": round(max(r.get(name, 0) for _, r in stats.rss) / 1024, 1),
            "rss_growth_pct": round(g, 2) if g is not None else None,
        }  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--sessions", type=int, default=16)
    ap.add_argument("--bad-every", type=float, default=3.0)
    ap.add_argument("--warmup", type=float, default=120.0, help="seconds before the baseline")
    ap.add_argument("--stack", type=int, metavar="REPLICAS", default=0,
                    help="run against the compose stack with this many replicas (nginx in "
                         "front), not a local server")  # fmt: skip
    ap.add_argument(
        "--restart-at",
        type=float,
        metavar="S",
        help="restart the first replica this many seconds in (--stack)",
    )
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    jpegs = load_jpegs(100, size=None, quality=90)  # the clip as recorded (400x300)
    load0 = os.getloadavg()[0]
    if args.stack:
        target = StackTarget(args.stack)
    else:
        if args.restart_at is not None:
            ap.error("--restart-at needs --stack")
        target = LocalTarget(Path(tempfile.mkdtemp(prefix="facetrack-soak-")))
    t0 = time.monotonic()
    try:
        stats = asyncio.run(run(target, args, jpegs))
        metrics = target.metrics()
    finally:
        target.close()
    wall = time.monotonic() - t0
    closed = [ln for text in metrics for ln in text.splitlines()
              if ln.startswith("facetrack_sessions_closed_total{")]  # fmt: skip
    out = {
        "where": f"compose stack, {args.stack} replicas behind nginx" if args.stack
        else "local facetrack serve",
        "minutes": args.minutes, "sessions": args.sessions, "wall_s": round(wall, 1),
        "load_start": load0, "load_end": os.getloadavg()[0],
        "honest_sessions_completed": stats.sessions, "frames_sent": stats.frames,
        "frame_replies": stats.replies, "reconnects": stats.reconnects,
        "honest_errors": len(stats.honest_errors),
        "honest_error_samples": stats.honest_errors[:10], "bad_inputs": stats.bad_inputs,
        "restarts": stats.restarts, "memory": growth(stats, args.warmup),
        "server_closes": closed,
    }  # fmt: skip
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps({**out, "rss_series": stats.rss}, indent=1))
    return 0 if not stats.honest_errors else 1


if __name__ == "__main__":
    sys.exit(main())
