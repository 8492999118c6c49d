"""Closed loop: tracked CANDIDE-3 meshes -> FAPs -> FBA stream -> decoded FAPs -> player.

The check of issue 4: map each tracked frame to FAPs (FAPU from the person's neutral face),
encode them, decode the stream, re-animate the same neutral face with the decoded FAPs and
compare the result with the tracked mesh in the model frame (pose removed; the head rotation
is compared separately through FAPs 48-50).

Two error measures, both per feature point and as a fraction of the inter-ocular distance
(ES0 of the neutral face):

- ``axis``: the FAP-driven coordinates only (for each feature point the axes its FAPs move, as
  :func:`player.feature_error`). This is what the bitstream can carry; quantisation is the
  only loss.
- ``full``: the Euclidean 3-D distance of the same feature points. It adds the motion that
  MPEG-4 defines no FAP for (the depth of the lip corners, the sideways motion of the lip
  midpoints), which no FAP stream can reproduce; ``floor`` is that part alone (all
  measurable FAPs, unquantised, no stream).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..core.candide import Wireframe
from .faps import FAP_INFO, Fap
from .fapu import (
    MODEL_FAPS,
    FapUnits,
    FeatureMap,
    faps_from_model,
    fapu_from_neutral,
    load_feature_map,
)
from .fba import EncoderOptions, FbaEncoder, decode
from .player import FapPlayer

__all__ = ["ClosedLoop", "TrackedFrame", "closed_loop"]


@dataclass(frozen=True)
class TrackedFrame:
    """What the loop needs of one tracked frame.

    Attributes
    ----------
    vertices : ndarray of shape (113, 3), float64
        Animated model-frame vertices (``TrackResult.vertices``).
    rotation : tuple of float
        ``(rx, ry, rz)`` radians (``TrackResult.pose``).
    neutral : ndarray of shape (113, 3), float64, optional
        This frame's own neutral face (``vertices - A @ action_units``: its shape units and
        the person's resting expression). Before calibration the tracker fits the shape units per
        frame, so the difference to the calibrated neutral is identity, not expression:
        FAPs are measured from this face, and the target is the tracked expression
        ``vertices - neutral`` placed on the calibrated neutral. None: the calibrated one.
    """

    vertices: NDArray[np.float64]
    rotation: tuple[float, float, float]
    neutral: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class ClosedLoop:
    """Result of :func:`closed_loop`.

    Attributes
    ----------
    stream : bytes
        The whole FBA stream (header, one chunk per frame, end code).
    faps : list of dict
        Decoded FAPs per frame (left/right interpolation applied).
    animated : ndarray of shape (F, 113, 3), float64
        The neutral face re-animated with the decoded FAPs (model frame).
    targets : ndarray of shape (F, 113, 3), float64
        The tracked expression on the same neutral face (what ``animated`` should be).
    axis_error, full_error, floor_error : ndarray of shape (F, K), float64
        Per frame and feature point, fractions of the inter-ocular distance (see the module
        docstring).
    rotation_error : ndarray of shape (F, 3), float64
        Decoded minus tracked ``(rx, ry, rz)``, radians.
    points : tuple of str
        The K feature points (those moved by a translational FAP of the mask).
    fapu : FapUnits
    """

    stream: bytes
    faps: list[dict[Fap, int]]
    animated: NDArray[np.float64]
    targets: NDArray[np.float64]
    axis_error: NDArray[np.float64]
    full_error: NDArray[np.float64]
    floor_error: NDArray[np.float64]
    rotation_error: NDArray[np.float64]
    points: tuple[str, ...]
    fapu: FapUnits

    def kbit_per_s(self, frame_rate: float = 25.0) -> float:
        """Bitrate of :attr:`stream` at ``frame_rate`` frames per second."""
        return len(self.stream) * 8 * frame_rate / max(1, len(self.faps)) / 1000


def closed_loop(
    wireframe: Wireframe,
    neutral_vertices: NDArray[np.float64],
    frames: Sequence[TrackedFrame],
    options: EncoderOptions | None = None,
    feature_map: FeatureMap | None = None,
) -> ClosedLoop:
    """Run tracked frames through FAP mapping, the FBA encoder, the decoder and the player.

    Parameters
    ----------
    wireframe : Wireframe
        CANDIDE-3 (its FAP units).
    neutral_vertices : ndarray of shape (113, 3), float64
        The person's neutral face (``Tracker.neutral_vertices``).
    frames : sequence of TrackedFrame
        The tracked frames to code (frames without a face left out by the caller).
    options : EncoderOptions, optional
        Default ``EncoderOptions()``.
    feature_map : FeatureMap, optional

    Returns
    -------
    ClosedLoop
    """
    if not frames:
        raise ValueError("closed_loop needs at least one tracked frame")
    fm = feature_map if feature_map is not None else load_feature_map()
    opts = options if options is not None else EncoderOptions()
    neutral = np.asarray(neutral_vertices, dtype=np.float64)
    fu = fapu_from_neutral(neutral, fm)
    player = FapPlayer(wireframe, neutral, fu, fm)
    coded = sorted(opts.mask)
    enc = FbaEncoder(opts)
    chunks = [enc.header()]
    own = [neutral if fr.neutral is None else np.asarray(fr.neutral, np.float64)
           for fr in frames]
    targets = [neutral + (fr.vertices - n0) for fr, n0 in zip(frames, own, strict=True)]
    for fr, n0 in zip(frames, own, strict=True):
        chunks.append(enc.encode_frame(faps_from_model(n0, fr.vertices, *fr.rotation, fu,
                                                       faps=coded, feature_map=fm)))
    chunks.append(enc.end())
    stream = b"".join(chunks)
    decoded = [fr.interpolated() for fr in decode(stream)]
    if len(decoded) != len(frames):
        raise RuntimeError(f"decoded {len(decoded)} frames, encoded {len(frames)}")
    iod = fu.inter_ocular
    axes: dict[str, list[int]] = {}
    for f in decoded[0]:
        info = FAP_INFO[Fap(int(f))]
        if info.axis >= 0 and info.feature_point in fm.points:
            axes.setdefault(info.feature_point, []).append(info.axis)
    points = tuple(sorted(axes))
    axis_idx = [sorted(set(axes[p])) for p in points]
    animated, axis, full, floor, rot = [], [], [], [], []
    for fr, target, faps in zip(frames, targets, decoded, strict=True):
        a = player.animate(faps)
        animated.append(a)
        d = [fm.position(a, p) - fm.position(target, p) for p in points]
        axis.append(np.array([np.linalg.norm(v[i]) for v, i in zip(d, axis_idx, strict=True)])
                    / iod)
        full.append(_point_distances(a, target, points, fm) / iod)
        best = player.animate(faps_from_model(neutral, target, 0.0, 0.0, 0.0, fu,
                                              faps=[f for f in MODEL_FAPS
                                                    if f not in (48, 49, 50)],
                                              feature_map=fm))
        floor.append(_point_distances(best, target, points, fm) / iod)
        rot.append(np.subtract(player.rotation(faps), fr.rotation))
    return ClosedLoop(stream=stream, faps=[{Fap(int(k)): v for k, v in f.items()}
                                           for f in decoded],
                      animated=np.stack(animated),
                      targets=np.stack(targets), axis_error=np.stack(axis),
                      full_error=np.stack(full), floor_error=np.stack(floor),
                      rotation_error=np.stack(rot), points=points, fapu=fu)


def _point_distances(a: NDArray[np.float64], b: NDArray[np.float64], points: Sequence[str],
                     fm: FeatureMap) -> NDArray[np.float64]:
    return np.array([np.linalg.norm(fm.position(a, p) - fm.position(b, p)) for p in points])
