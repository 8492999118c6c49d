"""``facetrack serve``: build the default model if absent, then run the service under uvicorn."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

from .settings import n_workers, settings_from_env

__all__ = ["register", "MALLOC_MMAP_THRESHOLD", "WS_PING_INTERVAL_S", "WS_PING_TIMEOUT_S"]

#: The server pings every WebSocket this often and drops one whose pong does not come back
#: within the timeout (docs/protocol.md, "Keepalive").
WS_PING_INTERVAL_S = 20.0
WS_PING_TIMEOUT_S = 20.0
#: Allocations from this size up get their own mapping, returned to the system when freed
#: (glibc otherwise raises its threshold to the largest block freed, up to 32 MiB: after a
#: few 3840x2160 frames every frame buffer came from a heap that never shrinks again).
MALLOC_MMAP_THRESHOLD = 1 << 20


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``serve`` subcommand to the ``facetrack`` parser."""
    p = subparsers.add_parser(
        "serve",
        help="run the tracking service (WebSocket /v1/track, HTTP /v1/track/file)",
        description="Run the tracking service. Limits come from FACETRACK_* environment "
        "variables (see docs/protocol.md); the options below override the matching ones.",
    )
    p.add_argument("--host", help="listen address (FACETRACK_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="listen port (FACETRACK_PORT, default 8000)")
    p.add_argument("--workers", type=int,
                   help="uvicorn worker processes (FACETRACK_WORKERS; default: one per CPU with "
                   "inline compute, else 1)")
    p.add_argument("--compute", choices=["process", "thread", "inline"],
                   help="where sessions are tracked (FACETRACK_COMPUTE, default process)")
    p.add_argument("--compute-processes", type=int,
                   help="compute processes per worker (FACETRACK_COMPUTE_PROCESSES, "
                   "default 0 = one per CPU)")
    p.add_argument("--model", help="trained model to serve (FACETRACK_MODEL_PATH)")
    p.add_argument("--ssl-certfile",
                   help="serve HTTPS/WSS with this PEM certificate (FACETRACK_SSL_CERTFILE)")
    p.add_argument("--ssl-keyfile", help="its private key (FACETRACK_SSL_KEYFILE)")
    p.add_argument("--log-level", default="info", help="uvicorn log level (default info)")
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.core.model import ensure_model, load_model

    overrides = {
        "host": args.host,
        "port": args.port,
        "workers": args.workers,
        "compute": args.compute,
        "compute_processes": args.compute_processes,
        "model_path": args.model,
        "ssl_certfile": args.ssl_certfile,
        "ssl_keyfile": args.ssl_keyfile,
    }
    for name, value in overrides.items():
        if value is not None:
            os.environ[f"FACETRACK_{name.upper()}"] = str(value)  # the workers read these
    settings = settings_from_env()
    # Build (or check) the model once here, so workers only load it.
    if settings.model_path is not None:
        load_model(settings.model_path)
    else:
        ensure_model(progress=lambda msg: print(f"facetrack serve: {msg}", file=sys.stderr))
    workers = n_workers(settings)
    if workers > 1 or settings.compute != "thread":
        # One core per compute process (or worker); keep BLAS/OpenMP from oversubscribing.
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
    _bound_malloc()
    if workers > 1:
        if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="facetrack-prom-")
    from .edges import HttpProtocol, WebSocketProtocol

    config = dict(
        app="service.web.app:app_factory",
        factory=True,
        host=settings.host,
        port=settings.port,
        # header size limit, header timeout (431/408), no lingering on unread WebSockets
        http=HttpProtocol,
        ws=WebSocketProtocol,
        ws_max_size=settings.max_message_bytes,
        ws_per_message_deflate=settings.ws_deflate,
        ws_ping_interval=WS_PING_INTERVAL_S,
        ws_ping_timeout=WS_PING_TIMEOUT_S,
        log_level=args.log_level,
        timeout_graceful_shutdown=5,
        ssl_certfile=str(settings.ssl_certfile) if settings.ssl_certfile else None,
        ssl_keyfile=str(settings.ssl_keyfile) if settings.ssl_keyfile else None,
    )
    if settings.compute == "inline" and workers > 1:
        from .balancer import serve_balanced

        if not settings.rooms_redis_url:
            print(f"facetrack serve: {workers} inline workers without FACETRACK_ROOMS_REDIS_URL: "
                  "a room's publisher and watchers meet only on the same worker",
                  file=sys.stderr)  # fmt: skip
        return serve_balanced(config, workers, settings.host, settings.port)
    uvicorn.run(**config, workers=workers)
    return 0


def _bound_malloc() -> None:
    """Keep large frame buffers out of the heap, in this process and the ones it starts."""
    import ctypes

    # children (uvicorn workers, compute processes) read it when they start
    os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", str(MALLOC_MMAP_THRESHOLD))
    threshold = int(os.environ["MALLOC_MMAP_THRESHOLD_"])
    try:
        ctypes.CDLL("libc.so.6").mallopt(-3, threshold)  # M_MMAP_THRESHOLD, this process
    except (OSError, AttributeError):  # not glibc
        pass
