"""Settings of the web service, built from ``FACETRACK_*`` environment variables on request.

Nothing is read at import time: :func:`settings_from_env` is called by the app factory (or a
test builds :class:`WebSettings` directly and passes it to ``create_app``).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path

__all__ = ["WebSettings", "available_cpus", "compute_processes", "n_workers", "settings_from_env"]


@dataclass(frozen=True)
class WebSettings:
    """Limits and knobs of the tracking service (one per process, immutable).

    Each field ``name`` is read from the environment variable ``FACETRACK_<NAME>``.

    Attributes
    ----------
    api_keys : frozenset of str
        Accepted API keys (comma separated in the environment); empty: no key needed.
    max_message_bytes : int
        Largest WebSocket message; a larger one closes the socket with 1009.
    max_pixels : int
        Largest ``width * height`` of a frame, checked from the image header before decoding.
    max_sessions : int
        WebSocket sessions per worker process; more get close 1013.
    max_fps : float
        Frames per second processed per session (0: unlimited). Live mode drops the excess,
        lossless mode slows the client down.
    max_queue : int
        Lossless mode: frames buffered per session before the server stops reading.
    idle_timeout_s : float
        A session that receives nothing for this long is closed with 4008.
    send_timeout_s : float
        A reply that cannot be written for this long (the client stopped reading) closes the
        session with 4009.
    ws_deflate : bool
        Accept permessage-deflate on WebSockets (``1``/``true``). Off by default: frames are
        JPEG/PNG, replies are small, and deflate costs more CPU per frame than the network
        saves on the links this service is for.
    compute : {"process", "inline", "thread"}
        Where a worker runs its sessions: ``process`` (default) spreads them over
        ``compute_processes`` spawned compute processes, least-loaded first, so the event loop
        never waits for the tracker's GIL and every core works; ``inline`` tracks them in the
        worker's own event loop, one worker per CPU, each new connection handed to the worker
        with the fewest (:mod:`service.web.balancer`): no process hop per frame, and rooms
        across workers need ``rooms_redis_url``; ``thread`` runs them in a thread pool inside
        the worker (one core per worker process).
    compute_processes : int
        Compute processes per worker (``process``); 0 (default): the CPUs this process may
        use (affinity and cgroup CPU quota) divided among the workers.
    compute_threads : int
        Threads per worker process that run decode + track + encode off the event loop
        (``thread``).
    detect_processes : int
        ``process`` compute: 1 (default) starts one more compute process, at CPU priority
        ``detect_nice``, for the expensive frames: a session moves there while its tracker
        looks for a face (its first frames, a lost face) or while its frames exceed
        ``heavy_pixels``, so a detection never delays other sessions' frames; 0: every frame
        is computed in the session's own process.
    detect_nice : int
        Niceness added to the detection process (0-19; default 10).
    heavy_pixels : int
        Frames of more pixels than this (width x height) are computed in the detection
        process (default 1,000,000: above 1280x720 = 921,600).
    max_upload_bytes : int
        Largest HTTP upload (all files together).
    max_upload_frames : int
        Most frames tracked from one upload.
    model_path : Path or None
        A trained model to load; ``None``: the default model (built if absent).
    workers : int
        uvicorn worker processes started by ``facetrack serve``; 0 (default): one per CPU
        with ``inline`` compute, else 1 (one event loop feeding the compute processes; more
        only with ``thread`` compute).
    host, port : str, int
        Where ``facetrack serve`` listens.
    max_header_bytes : int
        Largest request line + headers of an HTTP request (also a WebSocket handshake);
        more is answered 431 and the connection closed (``facetrack serve``'s protocol).
    header_timeout_s : float
        The request line and headers must arrive within this many seconds of the connection
        opening (or of the previous response's end); else 408 and close (slowloris, idle
        connections without a request).
    body_timeout_s : float
        An upload whose body sends nothing for this long is answered 408.
    max_jpeg_scans : int
        Most scans of a progressive JPEG frame (each costs a pass over the whole image);
        more is refused with ``too_complex``.
    reduced_decode : bool
        While a session follows a large face in grey, decode its JPEG frames at half size
        (libjpeg's DCT scaling), standing in for the tracker's first pyramid level (default
        on: 15-17 % less decode + track per frame, the same accuracy; BENCHMARKS.md).
    fine_landmarks : bool
        Sessions run the model's fine landmark refinement (``TrackerOptions.fine_landmarks``):
        3.5-4.5 % lower landmark error for about 0.15 of a JPEG decode per frame; off (``0``)
        serves more sessions per core with the first refinement's points.
    protect_docs_metrics : bool
        ``/metrics``, ``/docs``, ``/redoc`` and ``/openapi.json`` need an API key too (when
        ``api_keys`` is set): ``X-API-Key``, ``Authorization: Bearer`` or HTTP Basic with the
        key as password (what a browser prompts for). ``/healthz`` and ``/readyz`` are
        always open.
    ws_send_buffer_bytes : int
        Kernel send buffer of each WebSocket connection (``SO_SNDBUF``; 0: the kernel's
        autotuning, up to 4 MiB): what a client that stops reading can hold.
    max_watchers : int
        Room watchers (``/v1/rooms/{room}``) per worker process; more get close 1013.
    max_watcher_queue : int
        Frames queued for one watcher before it counts as too slow: its queued frames are
        dropped and it restarts at the next intra frame.
    allowed_origins : frozenset of str
        Browser Origins (``scheme://host[:port]``, comma separated) allowed to open WebSockets
        and make CORS requests; empty: any. Requests without an Origin header and from the
        service's own origin are always allowed.
    rooms_redis_url : str or None
        ``redis://host:port/db``: relay rooms through Redis pub/sub so publishers and
        watchers may be on different replicas; None: rooms are local to the process.
    ssl_certfile, ssl_keyfile : Path or None
        Serve HTTPS/WSS (``facetrack serve``); both or neither.
    """

    api_keys: frozenset[str] = field(default_factory=frozenset)
    max_message_bytes: int = 4 * 1024 * 1024
    max_pixels: int = 3840 * 2160
    max_sessions: int = 64
    max_fps: float = 60.0
    max_queue: int = 8
    idle_timeout_s: float = 30.0
    send_timeout_s: float = 10.0
    ws_deflate: bool = False
    compute: str = "process"
    compute_processes: int = 0
    compute_threads: int = 1
    detect_processes: int = 1
    detect_nice: int = 10
    heavy_pixels: int = 1_000_000
    max_upload_bytes: int = 512 * 1024 * 1024
    max_upload_frames: int = 100_000
    model_path: Path | None = None
    workers: int = 0
    host: str = "127.0.0.1"
    port: int = 8000
    max_header_bytes: int = 64 * 1024
    header_timeout_s: float = 10.0
    body_timeout_s: float = 30.0
    max_jpeg_scans: int = 16
    reduced_decode: bool = True
    fine_landmarks: bool = True
    protect_docs_metrics: bool = False
    ws_send_buffer_bytes: int = 256 * 1024
    max_watchers: int = 256
    max_watcher_queue: int = 50
    allowed_origins: frozenset[str] = field(default_factory=frozenset)
    rooms_redis_url: str | None = None
    ssl_certfile: Path | None = None
    ssl_keyfile: Path | None = None

    def __post_init__(self) -> None:
        for name in (
            "max_message_bytes",
            "max_pixels",
            "max_sessions",
            "max_queue",
            "compute_threads",
            "max_upload_bytes",
            "max_upload_frames",
            "max_header_bytes",
            "max_jpeg_scans",
            "max_watchers",
            "max_watcher_queue",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"FACETRACK_{name.upper()} must be at least 1")
        if self.workers < 0:
            raise ValueError("FACETRACK_WORKERS must be 0 (automatic) or more")
        if self.ws_send_buffer_bytes < 0:
            raise ValueError("FACETRACK_WS_SEND_BUFFER_BYTES must be 0 (autotuning) or more")
        if self.detect_processes not in (0, 1):
            raise ValueError("FACETRACK_DETECT_PROCESSES must be 0 or 1")
        if not 0 <= self.detect_nice <= 19:
            raise ValueError("FACETRACK_DETECT_NICE must be 0-19")
        if self.heavy_pixels < 1:
            raise ValueError("FACETRACK_HEAVY_PIXELS must be at least 1")
        if self.compute_processes < 0:
            raise ValueError("FACETRACK_COMPUTE_PROCESSES must be 0 (one per CPU) or more")
        for name in ("idle_timeout_s", "send_timeout_s", "header_timeout_s", "body_timeout_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"FACETRACK_{name.upper()} must be positive")
        if self.compute not in ("thread", "process", "inline"):
            raise ValueError("FACETRACK_COMPUTE must be 'process', 'inline' or 'thread'")
        if self.max_fps < 0:
            raise ValueError("FACETRACK_MAX_FPS must be 0 (unlimited) or positive")
        for origin in self.allowed_origins:
            if origin != "*" and not _ORIGIN.match(origin):
                raise ValueError(
                    f"FACETRACK_ALLOWED_ORIGINS: {origin!r} is not an origin "
                    "(scheme://host[:port], no path)"
                )
        if (self.ssl_certfile is None) != (self.ssl_keyfile is None):
            raise ValueError("FACETRACK_SSL_CERTFILE and FACETRACK_SSL_KEYFILE go together")


_ORIGIN = re.compile(r"^[a-z][a-z0-9+.-]*://[^/\s?#]+$")


def settings_from_env(environ: Mapping[str, str] | None = None) -> WebSettings:
    """Build :class:`WebSettings` from ``FACETRACK_*`` variables (defaults for the rest).

    Parameters
    ----------
    environ : mapping, optional
        The environment to read; default ``os.environ``.

    Raises
    ------
    ValueError
        A variable does not parse or is out of range; the message names it.
    """
    env = os.environ if environ is None else environ
    kwargs: dict[str, object] = {}
    for f in fields(WebSettings):
        key = f"FACETRACK_{f.name.upper()}"
        raw = env.get(key)
        if raw is None or raw == "":
            continue
        try:
            if f.name == "api_keys":
                kwargs[f.name] = frozenset(k.strip() for k in raw.split(",") if k.strip())
            elif f.name == "allowed_origins":
                kwargs[f.name] = frozenset(
                    k.strip().rstrip("/").lower() for k in raw.split(",") if k.strip()
                )
            elif f.name in ("model_path", "ssl_certfile", "ssl_keyfile"):
                kwargs[f.name] = Path(raw)
            elif f.type in ("bool", bool):
                low = raw.strip().lower()
                if low not in ("1", "true", "yes", "on", "0", "false", "no", "off"):
                    raise ValueError("expected 1/true/yes/on or 0/false/no/off")
                kwargs[f.name] = low in ("1", "true", "yes", "on")
            elif f.name in ("host", "compute", "rooms_redis_url"):
                kwargs[f.name] = raw
            elif f.name.endswith("_s") or f.name == "max_fps":
                kwargs[f.name] = float(raw)
            else:
                kwargs[f.name] = int(raw)
        except ValueError as exc:
            raise ValueError(f"{key}={raw!r}: {exc}") from None
    return WebSettings(**kwargs)  # type: ignore[arg-type]


def available_cpus() -> int:
    """CPUs this process may use: its affinity mask, capped by a cgroup v2 CPU quota."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            n = min(n, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return max(1, n)


def compute_processes(settings: WebSettings) -> int:
    """Compute processes one worker starts.

    ``settings.compute_processes`` when set; otherwise the CPUs shared out among the workers
    (at least one each).
    """
    return settings.compute_processes or max(1, available_cpus() // n_workers(settings))


def n_workers(settings: WebSettings) -> int:
    """Worker processes ``facetrack serve`` runs.

    ``settings.workers`` when set; otherwise one per CPU with ``inline`` compute (each worker
    tracks its own sessions) and one with ``process`` or ``thread`` compute.
    """
    if settings.workers:
        return settings.workers
    return available_cpus() if settings.compute == "inline" else 1
