from __future__ import annotations

from pathlib import Path

import pytest

from service.web.settings import WebSettings, settings_from_env


def test_settings_from_env():
    s = settings_from_env({
        "FACETRACK_API_KEYS": "a, b,,",
        "FACETRACK_MAX_SESSIONS": "3",
        "FACETRACK_MAX_FPS": "12.5",
        "FACETRACK_MODEL_PATH": "/tmp/m",
        "FACETRACK_IDLE_TIMEOUT_S": "2",
        "FACETRACK_COMPUTE": "process",
        "FACETRACK_FINE_LANDMARKS": "0",
        "OTHER": "x",
    })  # fmt: skip
    assert s.api_keys == frozenset({"a", "b"}) and s.max_sessions == 3 and s.max_fps == 12.5
    assert s.fine_landmarks is False and WebSettings().fine_landmarks is True
    assert s.model_path == Path("/tmp/m") and s.idle_timeout_s == 2.0
    assert s.compute == "process"
    assert settings_from_env({}) == WebSettings()


@pytest.mark.parametrize("env", [{"FACETRACK_MAX_SESSIONS": "many"},
                                 {"FACETRACK_MAX_SESSIONS": "0"},
                                 {"FACETRACK_SEND_TIMEOUT_S": "-1"},
                                 {"FACETRACK_COMPUTE": "gpu"}])  # fmt: skip
def test_bad_settings_name_the_variable(env):
    with pytest.raises(ValueError, match="FACETRACK_"):
        settings_from_env(env)


def test_nothing_is_read_at_import():
    import subprocess
    import sys

    env = {"FACETRACK_MAX_SESSIONS": "not-a-number", "PATH": ""}
    code = "import service.web.app, service.web.cli, client; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)  # fmt: skip
    assert out.stdout.strip() == "ok"


def test_serve_subcommand_is_registered():
    from service.cli import build_parser

    args = build_parser().parse_args(["serve", "--port", "9", "--workers", "1"])
    assert args.port == 9 and args.workers == 1 and callable(args.func)


def test_compute_and_websocket_settings():
    from service.web.settings import available_cpus, compute_processes, n_workers

    s = settings_from_env({"FACETRACK_WS_DEFLATE": "true", "FACETRACK_COMPUTE_PROCESSES": "3"})
    assert s.ws_deflate is True and compute_processes(s) == 3
    assert settings_from_env({"FACETRACK_WS_DEFLATE": "0"}).ws_deflate is False
    d = WebSettings()
    assert d.compute == "process" and d.workers == 0 and d.ws_deflate is False
    assert n_workers(d) == 1 and n_workers(WebSettings(compute="thread")) == 1
    assert n_workers(WebSettings(compute="inline")) == available_cpus()
    assert n_workers(WebSettings(compute="inline", workers=3)) == 3
    assert compute_processes(d) == available_cpus() >= 1
    assert compute_processes(WebSettings(workers=2)) == max(1, available_cpus() // 2)
    with pytest.raises(ValueError, match="FACETRACK_WS_DEFLATE"):
        settings_from_env({"FACETRACK_WS_DEFLATE": "maybe"})
    with pytest.raises(ValueError, match="COMPUTE_PROCESSES"):
        WebSettings(compute_processes=-1)
