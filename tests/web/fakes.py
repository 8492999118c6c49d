"""Test doubles for the tracker and the FAP mapper, used only while the real ones are absent.

They are installed into ``sys.modules`` by ``conftest.py`` *only* when ``service.core.tracker``
/ ``service.core.model`` / ``service.fap.fapu`` cannot be imported; once the real modules land
the tests run against them.
"""

from __future__ import annotations

import sys
import types

import numpy as np

from service.core.types import Pose, TrackResult, TrackStatus


class FakeModel:
    n_vertices = 113


class TrackerOptions:
    pass


class Tracker:
    def __init__(self, model, options=None, calibration=None):
        self._last = None
        self._n = 0
        self._cal = calibration
        self.neutral_vertices = np.linspace(0, 1, 339).reshape(113, 3) if calibration else None

    def track(self, image, timestamp_ms):
        if image.ndim not in (2, 3) or image.dtype != np.uint8:
            raise ValueError("bad image")
        if self._last is not None and timestamp_ms < self._last:
            raise ValueError("timestamp going backwards")
        self._last = timestamp_ms
        self._n += 1
        if self._n >= 3 and self._cal is None:
            self._cal = {"shape_units": [0.1] * 14}
            self.neutral_vertices = np.linspace(0, 1, 339).reshape(113, 3)
        m = float(image.mean()) / 255.0
        verts = np.linspace(0, 1, 339).reshape(113, 3) * (1 + m)
        return TrackResult(
            status=TrackStatus.TRACKING,
            timestamp_ms=timestamp_ms,
            pose=Pose(rx=m, ry=0.0, rz=0.0, tx=10.0, ty=10.0, scale=100.0),
            points=np.zeros((113, 2)) + m,
            vertices=verts,
            error=m,
            n_iters=3,
            converged=True,
        )

    def reset(self):
        self._last = None

    def calibration(self):
        return self._cal


def fapu_from_neutral(neutral):
    return 1.0


def faps_from_model(neutral, animated, rx, ry, rz, fapu):
    return {3: int(round(float(animated.mean()) * 100)), 48: int(rx * 1000)}


def install() -> list[str]:
    installed = []
    for name, attrs in (
        ("service.core.tracker", {"Tracker": Tracker, "TrackerOptions": TrackerOptions}),
        (
            "service.core.model",
            {"ensure_model": lambda *a, **k: FakeModel(), "load_model": lambda p: FakeModel()},
        ),
        (
            "service.fap.fapu",
            {"fapu_from_neutral": fapu_from_neutral, "faps_from_model": faps_from_model},
        ),
    ):
        try:
            __import__(name)
        except ModuleNotFoundError:
            mod = types.ModuleType(name)
            mod.__dict__.update(attrs)
            sys.modules[name] = mod
            installed.append(name)
    return installed
