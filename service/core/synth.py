"""Synthetic video from an annotated still: known landmarks and parameters on every frame.

The still moves along a smooth random similarity trajectory (rotation, translation, scale)
inside a video-phone-sized canvas, with a slow lighting drift (gain, bias) and sensor noise.
Used for person-independent evaluation (``bench/eval_tracker.py``) and tests.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SynthFrame", "similarity_theta", "synthetic_sequence", "background_only", "insert_gaps",
    "render_expression", "expression_sequence", "EXPRESSION_SCHEDULE",
]


@dataclass(frozen=True)
class SynthFrame:
    """One frame: image, transformed markup points and CANDIDE parameters."""

    image: NDArray[np.uint8]
    points: NDArray[np.float64]
    theta: NDArray[np.float64]
    timestamp_ms: int


def similarity_theta(theta: NDArray[np.float64], affine: NDArray[np.float64]) -> NDArray:
    """CANDIDE parameters after the image similarity ``affine`` (2, 3)."""
    th = theta.copy()
    k = float(np.sqrt(abs(np.linalg.det(affine[:, :2]))))
    ang = float(np.arctan2(affine[1, 0], affine[0, 0]))
    th[3:5] = affine[:, :2] @ theta[3:5] + affine[:, 2]
    th[5] = theta[5] * k
    th[2] = theta[2] - ang
    return th


def _smooth(rng: np.random.Generator, n: int, amp: float, n_waves: int = 3) -> NDArray:
    t = np.arange(n)
    out = np.zeros(n)
    for _ in range(n_waves):
        period = rng.uniform(40, 160)
        out += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * t / period + rng.uniform(0, 6.3))
    return amp * out / n_waves


def synthetic_sequence(
    image: NDArray[np.uint8],
    points: NDArray[np.float64],
    theta: NDArray[np.float64],
    rng: np.random.Generator,
    *,
    n_frames: int = 150,
    size: tuple[int, int] = (640, 480),
    iod_px: float = 55.0,
    max_rot_deg: float = 15.0,
    max_shift: float = 0.15,
    max_scale: float = 0.2,
    noise_sd: float = 3.0,
    fps: float = 25.0,
) -> Iterator[SynthFrame]:
    """Yield ``n_frames`` frames of the still moving smoothly in a ``size`` canvas.

    Parameters
    ----------
    image : ndarray of shape (H, W, 3), uint8
    points : ndarray of shape (P, 2), float64
        The still's markup (0-based pixels).
    theta : ndarray of shape (27,), float64
        The still's CANDIDE fit.
    rng : numpy.random.Generator
    iod_px : float
        Mean inter-ocular distance of the face in the video.
    """
    w, h = size
    scale0 = iod_px / (0.94 * theta[5])
    rot = _smooth(rng, n_frames, np.radians(max_rot_deg))
    dx = _smooth(rng, n_frames, max_shift * w)
    dy = _smooth(rng, n_frames, max_shift * h)
    sc = np.exp(_smooth(rng, n_frames, max_scale))
    gain = 1.0 + _smooth(rng, n_frames, 0.25)
    bias = _smooth(rng, n_frames, 20.0)
    # downscale the still once (area filter), then warp each frame from it
    k0 = min(1.0, scale0 * 1.3)
    base = cv2.resize(image, None, fx=k0, fy=k0, interpolation=cv2.INTER_AREA) if k0 < 1 else image
    for i in range(n_frames):
        k = scale0 * sc[i] / k0
        c, s = np.cos(rot[i]) * k, np.sin(rot[i]) * k
        lin = np.array([[c, -s], [s, c]])
        centre = theta[3:5] * k0
        t = np.array([w / 2 + dx[i], h / 2 + dy[i]]) - lin @ centre
        a_base = np.hstack([lin, t[:, None]])
        frame = cv2.warpAffine(base, a_base, (w, h), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
        f = frame.astype(np.float32) * gain[i] + bias[i]
        f += rng.normal(0, noise_sd, f.shape).astype(np.float32)
        frame = np.clip(f, 0, 255).astype(np.uint8)
        # full-resolution still -> frame
        a_full = a_base.copy()
        a_full[:, :2] = lin * k0
        pts = points @ a_full[:, :2].T + a_full[:, 2]
        yield SynthFrame(frame, pts, similarity_theta(theta, a_full), round(i * 1000 / fps))


def background_only(
    frame: NDArray[np.uint8], face_box: tuple[int, int, int, int], shift: int
) -> NDArray[np.uint8]:
    """The frame with the face (and the body below it) inpainted, shifted sideways.

    Parameters
    ----------
    frame : ndarray of shape (H, W, 3), uint8
    face_box : (x, y, width, height)
        The face region, pixels.
    shift : int
        Horizontal shift (``np.roll``), pixels.
    """
    x, y, w, h = face_box
    mask = np.zeros(frame.shape[:2], np.uint8)
    cv2.rectangle(mask, (x - w // 3, y - h // 3), (x + w + w // 3, frame.shape[0]), 255, -1)
    small = cv2.resize(frame, None, fx=0.5, fy=0.5)
    msmall = cv2.resize(mask, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_NEAREST)
    filled = cv2.resize(cv2.inpaint(small, msmall, 5, cv2.INPAINT_TELEA), frame.shape[1::-1])
    out = np.where(mask[:, :, None] > 0, filled, frame)
    return np.roll(out, shift, axis=1)


def insert_gaps(
    frames: list[NDArray[np.uint8]],
    at: list[int],
    n_gap: int,
    kind: str,
    face_box: tuple[int, int, int, int],
) -> list[tuple[NDArray[np.uint8], str]]:
    """Frames with ``n_gap`` face-free frames inserted before each index in ``at``.

    ``kind`` is ``"blank"`` (mid grey) or ``"background"`` (:func:`background_only`).
    Returns ``(frame, label)`` pairs, label ``"face"`` or ``"gap"``.
    """
    if kind not in ("blank", "background"):
        raise ValueError(f"kind must be 'blank' or 'background', got {kind!r}")
    seq: list[tuple[NDArray[np.uint8], str]] = []
    k = 0
    for g in sorted(at):
        seq += [(f, "face") for f in frames[k:g]]
        filler = (np.full_like(frames[g], 128) if kind == "blank"
                  else background_only(frames[g], face_box, int(0.3 * frames[g].shape[1])))
        seq += [(filler, "gap")] * n_gap
        k = g
    seq += [(f, "face") for f in frames[k:]]
    return seq


def render_expression(
    image: NDArray[np.uint8], faces: NDArray[np.int64], src: NDArray[np.float64],
    dst: NDArray[np.float64],
) -> NDArray[np.uint8]:
    """The image with the mesh's texture moved from vertices ``src`` to ``dst`` (pixels).

    A piecewise-affine warp, triangle by triangle (CANDIDE-3's 184): each triangle of the
    output inside the mesh samples the image through the affine map of its own vertices;
    outside the mesh the image is unchanged. With ``dst`` the projection of the same pose
    and other action units, the face changes expression and the head does not move.
    """
    out = image.copy()
    h, w = image.shape[:2]
    for tri in faces:
        d = dst[tri].astype(np.float32)
        sv = src[tri].astype(np.float32)
        area = (d[1, 0] - d[0, 0]) * (d[2, 1] - d[0, 1]) - (d[2, 0] - d[0, 0]) * (d[1, 1] - d[0, 1])
        if abs(area) < 1e-3:
            continue
        x0, y0 = np.floor(d.min(0)).astype(int)
        x1, y1 = np.ceil(d.max(0)).astype(int) + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            continue
        a = cv2.getAffineTransform(d - np.float32([x0, y0]), sv)  # output rect -> image
        patch = cv2.warpAffine(image, a, (x1 - x0, y1 - y0),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REFLECT)
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillConvexPoly(mask, np.round((d - np.float32([x0, y0])) * 16).astype(np.int32),
                           1, lineType=cv2.LINE_8, shift=4)
        roi = out[y0:y1, x0:x1]
        roi[mask > 0] = patch[mask > 0]
    return out


def warp_points(points: NDArray[np.float64], faces: NDArray[np.int64], src: NDArray[np.float64],
                dst: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points ``(P, 2)`` moved as :func:`render_expression` moves the texture under them.

    Each point keeps its barycentric coordinates in the triangle of ``src`` that holds it
    (outside the mesh: the triangle it is nearest to inside, by its most negative
    coordinate), placed on that triangle of ``dst``.
    """
    a, b, c = (src[faces[:, k]] for k in range(3))  # (F, 2) each
    v0, v1 = b - a, c - a
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    ok = np.abs(det) > 1e-9
    det = np.where(ok, det, 1.0)
    d = points[:, None, :] - a[None]  # (P, F, 2)
    l1 = (d[..., 0] * v1[:, 1] - d[..., 1] * v1[:, 0]) / det
    l2 = (v0[:, 0] * d[..., 1] - v0[:, 1] * d[..., 0]) / det
    bary = np.stack([1.0 - l1 - l2, l1, l2], axis=2)  # (P, F, 3)
    worst = np.where(ok, bary.min(axis=2), -np.inf)
    k = np.argmax(worst, axis=1)  # inside (>= 0) where any triangle holds the point
    w = bary[np.arange(len(points)), k]  # (P, 3)
    return np.einsum("pk,pkd->pd", w, dst[faces[k]])


#: Action-unit changes of :func:`expression_sequence`: (name, first frame, length, AU deltas in
#: ``ActionUnit`` order). Each is a raised-cosine bump from and back to the resting face.
EXPRESSION_SCHEDULE: tuple[tuple[str, int, int, tuple[float, ...]], ...] = (
    ("smile", 20, 40, (0.4, 0.0, 0.6, 0.0, -0.6, 0.0, 0.0)),
    ("upper_lip_raiser", 70, 30, (0.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
    ("jaw_drop", 110, 30, (0.0, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0)),
    ("brows", 150, 30, (0.0, 0.0, 0.0, 0.6, 0.0, -0.4, 0.0)),
)


def expression_sequence(
    image: NDArray[np.uint8],
    theta: NDArray[np.float64],
    geom,
    rng: np.random.Generator,
    *,
    n_frames: int = 190,
    size: tuple[int, int] = (640, 480),
    iod_px: float = 60.0,
    noise_sd: float = 2.0,
    fps: float = 25.0,
    schedule=EXPRESSION_SCHEDULE,
) -> Iterator[SynthFrame]:
    """A still with a known CANDIDE-3 fit, its head fixed, its expression changing.

    The still is placed once in a ``size`` canvas (similarity, face of ``iod_px``), then each
    frame renders the mesh with the fit's action units plus the schedule's change
    (:func:`render_expression`), with sensor noise. ``SynthFrame.theta`` holds the true
    parameters of each frame: the pose never changes, the action units do; ``points`` are the
    projected CANDIDE-3 vertices.
    """
    from .face import AU

    w, h = size
    k = iod_px / (0.94 * theta[5])
    a_full = np.array([[k, 0.0, w / 2 - k * theta[3]], [0.0, k, h / 2 - k * theta[4]]])
    canvas = cv2.warpAffine(cv2.resize(image, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
                            if k < 1 else image,
                            np.array([[1.0, 0, a_full[0, 2]], [0, 1.0, a_full[1, 2]]])
                            if k < 1 else a_full, (w, h), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
    th0 = similarity_theta(theta, a_full)
    src = geom.project(th0)
    for i in range(n_frames):
        th = th0.copy()
        for _, start, length, delta in schedule:
            if start <= i < start + length:
                bump = 0.5 - 0.5 * np.cos(2 * np.pi * (i - start) / length)
                th[AU] = th[AU] + bump * np.asarray(delta)
        dst = geom.project(th)
        frame = render_expression(canvas, geom.faces, src, dst)
        f = frame.astype(np.float32) + rng.normal(0, noise_sd, frame.shape).astype(np.float32)
        yield SynthFrame(np.clip(f, 0, 255).astype(np.uint8), dst, th, round(i * 1000 / fps))
