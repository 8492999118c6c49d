"""Small immutable value types shared by the tracker, the detectors and their users."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from .candide import ActionUnit

__all__ = ["Box", "Pose", "TrackStatus", "TrackResult", "POSE_NAMES", "AU_NAMES"]

#: Names of the six pose parameters, in parameter order.
POSE_NAMES: tuple[str, ...] = ("rx", "ry", "rz", "tx", "ty", "scale")
#: JSON names of the tracked action units, in ``ActionUnit`` order.
AU_NAMES: tuple[str, ...] = tuple(a.name.lower() for a in ActionUnit)


class TrackStatus(StrEnum):
    """Tracker state reported on every frame."""

    DETECTING = "detecting"  # no face yet; looking for one
    TRACKING = "tracking"  # the fit is good
    RECOVERING = "recovering"  # fit went bad; re-detecting while keeping the last pose
    LOST = "lost"  # no face found for a while


@dataclass(frozen=True)
class Box:
    """An oriented face candidate in image pixels.

    Attributes
    ----------
    x, y : float
        Centre of the face, pixels.
    width, height : float
        Size of the face box, pixels.
    angle : float
        In-plane rotation in radians (image frame, positive = clockwise as seen).
    score : float
        Detector confidence (source dependent, larger is better).
    source : str
        ``"skin"``, ``"cascade"``, ``"motion"``, ``"combined"`` or ``"track"``.
    """

    x: float
    y: float
    width: float
    height: float
    angle: float = 0.0
    score: float = 1.0
    source: str = "cascade"

    def corners_xywh(self) -> tuple[float, float, float, float]:
        """Axis-aligned ``(left, top, width, height)`` (angle ignored)."""
        return (self.x - self.width / 2, self.y - self.height / 2, self.width, self.height)


@dataclass(frozen=True)
class Pose:
    """Head pose: rotations in radians, image translation in pixels, pixels per model unit."""

    rx: float = 0.0
    ry: float = 0.0
    rz: float = 0.0
    tx: float = 0.0
    ty: float = 0.0
    scale: float = 1.0

    def as_array(self) -> NDArray[np.float64]:
        """The pose as ``(6,)`` float64 in ``POSE_NAMES`` order."""
        return np.array([self.rx, self.ry, self.rz, self.tx, self.ty, self.scale])

    @classmethod
    def from_array(cls, a: NDArray[np.float64]) -> Pose:
        """Build from a ``(6,)`` array in ``POSE_NAMES`` order."""
        return cls(*(float(v) for v in a[:6]))


def _empty(n: int, d: int) -> NDArray[np.float64]:
    return np.zeros((n, d))


@dataclass(frozen=True)
class TrackResult:
    """What the tracker says about one frame.

    Attributes
    ----------
    status : TrackStatus
    timestamp_ms : int
    pose : Pose
    action_units : ndarray of shape (7,), float64
        In ``ActionUnit`` order; relative to the person's resting expression once the
        tracker has calibrated (``vertices`` stay absolute).
    shape_units : ndarray of shape (14,), float64
        The person's static shape (file order of the shape units).
    points : ndarray of shape (113, 2), float64
        All CANDIDE-3 vertices projected to image pixels ``(x, y)``.
    vertices : ndarray of shape (113, 3), float64
        Animated model-frame vertices ``s_bar + S sigma + A alpha`` (before pose).
    landmarks : ndarray of shape (68, 2), float64
        The face read out as the iBUG-68 markup (image pixels), when the model has that head.
    error : float
        Fit error (mode dependent; larger is worse).
    n_iters : int
        Search iterations (or cascade stages) used.
    converged : bool
    ms : float
        Processing time of the frame excluding decode, milliseconds.
    """

    status: TrackStatus
    timestamp_ms: int
    pose: Pose = field(default_factory=Pose)
    action_units: NDArray[np.float64] = field(default_factory=lambda: np.zeros(len(ActionUnit)))
    shape_units: NDArray[np.float64] = field(default_factory=lambda: np.zeros(14))
    points: NDArray[np.float64] = field(default_factory=lambda: _empty(0, 2))
    vertices: NDArray[np.float64] = field(default_factory=lambda: _empty(0, 3))
    landmarks: NDArray[np.float64] = field(default_factory=lambda: _empty(0, 2))
    error: float = float("nan")
    n_iters: int = 0
    converged: bool = False
    ms: float = 0.0

    @property
    def has_face(self) -> bool:
        """True when the result carries a mesh (tracking or recovering with a last pose)."""
        return self.points.shape[0] > 0

    def to_json(self, *, with_points: bool = True) -> dict[str, object]:
        """A JSON-ready dict with named pose and action-unit values."""
        d: dict[str, object] = {
            "status": str(self.status),
            "timestamp_ms": int(self.timestamp_ms),
            "pose": dict(zip(POSE_NAMES, (float(v) for v in self.pose.as_array()), strict=True)),
            "action_units": dict(
                zip(AU_NAMES, (float(v) for v in self.action_units), strict=True)
            ),
            "error": None if not np.isfinite(self.error) else float(self.error),
            "n_iters": int(self.n_iters),
            "converged": bool(self.converged),
            "ms": round(float(self.ms), 3),
        }
        if with_points:
            d["points"] = np.round(self.points, 2).tolist()
            if self.landmarks.shape[0]:
                d["landmarks68"] = np.round(self.landmarks, 2).tolist()
        return d
