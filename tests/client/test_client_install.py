"""The sample client installs on its own: ``pip install facetrack`` (no ``server`` extra).

A fresh venv gets the project's wheel with its base dependencies only (numpy, OpenCV,
websockets, httpx, pydantic), has none of the service's (numba, scipy, FastAPI, uvicorn), and
its ``facetrack-client`` streams a real clip to the live server on loopback.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from service.fap.fba import decode

from .conftest import REPO, clip_path

SERVER_ONLY = ("numba", "scipy", "fastapi", "uvicorn", "starlette", "prometheus_client")


def _run(*cmd, timeout=600, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True,
                          timeout=timeout, **kw)  # fmt: skip


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("client-install")
    # the wheel from the tracked sources (as docker/build_local.sh does), not the worktree
    src = tmp / "src"
    files = _run("git", "ls-files", "-co", "--exclude-standard", "--", "pyproject.toml",
                 "README.md", "service", "client", cwd=REPO, check=True).stdout.split()  # fmt: skip
    for f in files:
        if (REPO / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            (src / f).write_bytes((REPO / f).read_bytes())
    wheel = _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp / "dist", src)
    assert wheel.returncode == 0, wheel.stderr
    (whl,) = (tmp / "dist").glob("facetrack-*.whl")
    venv = tmp / "venv"
    assert _run(sys.executable, "-m", "venv", venv).returncode == 0
    pip = _run(venv / "bin" / "pip", "install", "-q", whl, timeout=900)
    assert pip.returncode == 0, pip.stderr
    return venv


def test_client_only_install_has_no_server_dependencies(client_venv):
    py = client_venv / "bin" / "python"
    for mod in SERVER_ONLY:
        r = _run(py, "-c", f"import {mod}")
        assert r.returncode != 0, f"{mod} is installed by the client-only install"
    r = _run(py, "-c", "import client, client.api, client.stream, client.sources")
    assert r.returncode == 0, r.stderr
    serve = _run(client_venv / "bin" / "facetrack", "serve")
    assert serve.returncode == 2 and "facetrack[server]" in serve.stderr


def test_client_only_install_streams_a_clip(client_venv, server, tmp_path):
    fba = tmp_path / "client-only.fba"
    r = _run(client_venv / "bin" / "facetrack-client", "stream", clip_path(), "--url",
             server.ws_url, "--mode", "lossless", "--fast", "--max-frames", "20", "--fba", fba,
             "--quiet", cwd=tmp_path, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["frames"] == 20
    assert len(decode(fba.read_bytes())) == 20
