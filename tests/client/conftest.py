from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.web.conftest import clip_frames, clip_path, jpegs, model  # noqa: F401

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tree_rss_kib(pid: int) -> int:
    """Resident memory (KiB) of a process and all its descendants, from /proc."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except OSError:  # exited meanwhile
            continue
    return total


class Server:
    def __init__(self, proc: subprocess.Popen, port: int, log) -> None:
        self.log = log
        self.proc = proc
        self.port = port
        self.ws_url = f"ws://127.0.0.1:{port}/v1/track"
        self.http_url = f"http://127.0.0.1:{port}"

    def rss_kib(self) -> int:
        """Resident memory of the server's whole process tree (workers, compute processes)."""
        return tree_rss_kib(self.proc.pid)

    def metric(self, name: str) -> float:
        text = httpx.get(self.http_url + "/metrics", timeout=5).text
        total = 0.0
        for line in text.splitlines():
            if line.startswith(name + " ") or line.startswith(name + "{"):
                total += float(line.rsplit(" ", 1)[1])
        return total


def start_server(tmp: Path, workers: int = 1, **env: str) -> Server:
    port = free_port()
    e = dict(os.environ)
    e.update(
        FACETRACK_MAX_FPS="100",
        FACETRACK_SEND_TIMEOUT_S="1.0",
        FACETRACK_IDLE_TIMEOUT_S="10",
        FACETRACK_MAX_MESSAGE_BYTES="1000000",
        PYTHONPATH=str(REPO),
    )
    e.update(env)
    log = (tmp / f"server-{port}.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.web.server_main", "--port", str(port), "--workers",
         str(workers), "--log-level", "warning"],
        cwd=REPO, env=e, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log.close()
            raise RuntimeError(f"server exited: {(tmp / f'server-{port}.log').read_text()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return Server(proc, port, log)
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    proc.wait()
    log.close()
    raise RuntimeError("server did not become ready in 60 s")


def stop_server(server: Server) -> None:
    server.proc.terminate()
    try:
        server.proc.wait(10)
    except subprocess.TimeoutExpired:
        server.proc.kill()
        server.proc.wait()
    server.log.close()


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory.mktemp("server"))  # as deployed: 1 worker, 2 compute
    yield s
    stop_server(s)
