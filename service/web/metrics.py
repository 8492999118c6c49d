"""Prometheus metrics of one app instance (``GET /metrics``).

Each :func:`~service.web.app.create_app` call owns its own :class:`Metrics` (no module-level
metric objects), so several apps in one process (tests) do not collide. With several worker
processes, ``facetrack serve`` sets ``PROMETHEUS_MULTIPROC_DIR`` and ``/metrics`` aggregates
every worker's values through prometheus_client's multiprocess collector.
"""

from __future__ import annotations

import os

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

__all__ = ["Metrics", "CONTENT_TYPE_LATEST"]

_LATENCY_BUCKETS = (0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.5)


def _multiprocess() -> bool:
    return bool(os.environ.get("PROMETHEUS_MULTIPROC_DIR"))


class Metrics:
    """The service's counters, gauges and histograms."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.sessions_active = Gauge(
            "facetrack_sessions_active",
            "Open WebSocket sessions.",
            registry=r,
            multiprocess_mode="livesum",
        )
        self.sessions_total = Counter(
            "facetrack_sessions", "WebSocket sessions opened.", ["mode"], registry=r
        )
        self.sessions_refused = Counter(
            "facetrack_sessions_refused", "Sessions closed at the hello.", ["reason"], registry=r
        )
        self.sessions_closed = Counter(
            "facetrack_sessions_closed",
            "WebSocket sessions the server closed, by close code (4009: client not reading).",
            ["code"],
            registry=r,
        )
        self.compute_lost = Counter(
            "facetrack_sessions_compute_lost",
            "Sessions ended because their compute process died.",
            registry=r,
        )
        self.frames = Counter("facetrack_frames", "Frames processed.", ["mode"], registry=r)
        self.drops = Counter("facetrack_frames_dropped", "Live-mode frames dropped.", registry=r)
        self.frame_errors = Counter(
            "facetrack_frame_errors", "Frames or messages refused.", ["code"], registry=r
        )
        self.reinits = Counter(
            "facetrack_reinitialisations", "Tracker lost the face and re-initialised.", registry=r
        )
        self.latency = Histogram(
            "facetrack_frame_latency_seconds",
            "Frame received to reply queued.",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.track_time = Histogram(
            "facetrack_track_seconds",
            "Decode + track + encode time of one frame.",
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.uploads = Counter("facetrack_uploads", "HTTP uploads tracked.", registry=r)
        self.watchers_active = Gauge(
            "facetrack_room_watchers_active",
            "Open room watcher WebSockets.",
            registry=r,
            multiprocess_mode="livesum",
        )
        self.watchers_refused = Counter(
            "facetrack_room_watchers_refused",
            "Watchers refused or closed early.",
            ["reason"],
            registry=r,
        )
        self.relay_latency = Histogram(
            "facetrack_room_relay_seconds",
            "Room frame relayed through Redis: published on the publisher's replica to "
            "dispatched on this one.",
            buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0),
            registry=r,
        )
        self.watcher_drops = Counter(
            "facetrack_room_watcher_frames_dropped",
            "Room frames not sent to a slow watcher (it restarts at an intra frame).",
            registry=r,
        )

    def render(self) -> bytes:
        """Render all metrics as exposition text (all workers when multiprocess)."""
        if _multiprocess():
            from prometheus_client import multiprocess

            registry = CollectorRegistry()
            multiprocess.MultiProcessCollector(registry)
            return generate_latest(registry)
        return generate_latest(self.registry)
