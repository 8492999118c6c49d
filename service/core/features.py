"""Gradient-orientation descriptors sampled around projected CANDIDE-3 vertices.

A face frame is a similarity-normalised grey patch (``FrameSpec``) cut from the image
around the current pose. In it, signed gradient orientations are soft-binned into
``n_bins`` magnitude-weighted maps, pooled over ``cell`` x ``cell`` boxes, and read as a
``grid x grid`` array of cells around each landmark (a SIFT/HOG-like descriptor:
L2-normalised, clipped, renormalised).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["FrameSpec", "face_frame", "orientation_maps", "sample_descriptors", "frame_transform"]


@dataclass(frozen=True)
class FrameSpec:
    """Geometry of the normalised face frame and of the descriptors.

    Attributes
    ----------
    size : int
        Frame width and height in pixels.
    ref_scale : float
        Pixels per CANDIDE unit in the frame.
    centre_y : float
        Model y coordinate placed at the frame centre.
    n_bins : int
        Signed orientation bins.
    cell : int
        Cell size in frame pixels.
    grid : int
        Cells per side of a descriptor.
    clip : float
        SIFT-style clipping value.
    """

    size: int = 96
    ref_scale: float = 50.0
    centre_y: float = -0.25
    n_bins: int = 8
    cell: int = 4
    grid: int = 4
    clip: float = 0.2

    def __post_init__(self) -> None:
        if self.size < 32 or self.ref_scale <= 0 or self.n_bins < 2 or self.grid < 1:
            raise ValueError(f"invalid FrameSpec {self}")

    @property
    def desc_len(self) -> int:
        """Length of one landmark descriptor."""
        return self.grid * self.grid * self.n_bins

    def cell_offsets(self) -> NDArray[np.float64]:
        """Offsets of the cell centres around a landmark, shape ``(grid*grid, 2)``."""
        o = (np.arange(self.grid) - (self.grid - 1) / 2.0) * self.cell
        gx, gy = np.meshgrid(o, o)
        return np.stack([gx.ravel(), gy.ravel()], axis=1)


def frame_transform(
    spec: FrameSpec, tx: float, ty: float, scale: float, rz: float, scale_factor: float = 1.0
) -> NDArray[np.float64]:
    """Affine ``(2, 3)`` map from image pixels to frame pixels for a pose.

    The frame removes roll and brings the face to ``spec.ref_scale`` pixels per model unit.
    ``scale_factor`` accounts for an image that was already resized by that factor.
    """
    k = spec.ref_scale / (scale * scale_factor)
    # model roll rz rotates counter-clockwise in the model (y up) = clockwise-looking
    # in the image; undo it
    c, s = np.cos(rz), np.sin(rz)
    rot = np.array([[c, -s], [s, c]]) * k
    centre = np.array([spec.size / 2.0, spec.size / 2.0 + spec.centre_y * spec.ref_scale])
    t = centre - rot @ (np.array([tx, ty]) * scale_factor)
    return np.hstack([rot, t[:, None]])


def face_frame(
    image_grey: NDArray[np.uint8], spec: FrameSpec, pose: NDArray[np.float64]
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """Cut the normalised face frame for ``pose`` out of a grey image.

    Downscaling by more than 1.5x first resizes the face region with area averaging, so
    small and large faces look alike in the frame.

    Parameters
    ----------
    image_grey : ndarray of shape (H, W), uint8
    spec : FrameSpec
    pose : ndarray of shape (6,), float64
        ``rx, ry, rz, tx, ty, scale``.

    Returns
    -------
    frame : ndarray of shape (size, size), float32
    affine : ndarray of shape (2, 3), float64
        Image → frame map.
    """
    _, _, rz, tx, ty, scale = pose
    k = spec.ref_scale / scale
    src = image_grey
    factor = 1.0
    ox = oy = 0
    if k < 1 / 1.5:
        # area-resize the region around the face first
        half = spec.size / k * 0.75
        h, w = image_grey.shape
        x0, x1 = int(max(0, tx - half)), int(min(w, tx + half + 1))
        y0, y1 = int(max(0, ty - half)), int(min(h, ty + half + 1))
        if x1 - x0 > 2 and y1 - y0 > 2:
            factor = k * 1.25
            roi = image_grey[y0:y1, x0:x1]
            src = cv2.resize(roi, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
            ox, oy = x0, y0
    a = frame_transform(spec, tx - ox, ty - oy, scale, rz, factor)
    frame = cv2.warpAffine(
        src, a, (spec.size, spec.size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    # full image → frame affine
    a_full = a.copy()
    a_full[:, :2] = a[:, :2] * factor
    a_full[:, 2] = a[:, 2] - a_full[:, :2] @ np.array([ox, oy], dtype=np.float64)
    return frame.astype(np.float32), a_full


def _cell_index(size: int, n_bins: int) -> NDArray[np.int64]:
    """Index of each frame pixel's 2x2 block, times ``n_bins`` (cached per geometry)."""
    key = (size, n_bins)
    if key not in _CELL_INDEX:
        yy, xx = np.mgrid[0:size, 0:size]
        idx = ((yy // 2) * (size // 2) + (xx // 2)).ravel().astype(np.int64) * n_bins
        idx.setflags(write=False)
        _CELL_INDEX[key] = idx
    return _CELL_INDEX[key]


_CELL_INDEX: dict[tuple[int, int], NDArray[np.int64]] = {}


def orientation_maps(frame: NDArray[np.float32], spec: FrameSpec) -> NDArray[np.float32]:
    """Cell-pooled, soft-binned signed gradient-orientation maps on a stride-2 grid.

    Gradient magnitudes are soft-binned by orientation into ``n_bins`` bins and summed over
    2x2 pixel blocks (one ``bincount``), then over ``cell/2`` x ``cell/2`` blocks.

    Returns
    -------
    maps : ndarray of shape (G, G, n_bins), float32
        ``maps[i, j, b]``: orientation ``b`` summed over the ``cell`` x ``cell`` box whose
        centre is frame pixel ``(2 j + cell/2 - 0.5, 2 i + cell/2 - 0.5)``;
        ``G = size/2 - cell/2 + 1``.
    """
    gx = cv2.Sobel(frame, cv2.CV_32F, 1, 0, ksize=1)
    gy = cv2.Sobel(frame, cv2.CV_32F, 0, 1, ksize=1)
    mag, ang = cv2.cartToPolar(gx, gy)
    nb = spec.n_bins
    pos = (ang * np.float32(nb / (2 * np.pi))).ravel()
    b0 = pos.astype(np.int64)
    frac = pos - b0
    b0 %= nb
    b1 = b0 + 1
    b1[b1 == nb] = 0
    m = mag.ravel()
    w1 = m * frac
    cells = _cell_index(frame.shape[0], nb)
    half = frame.shape[0] // 2
    pooled = np.bincount(
        np.concatenate([cells + b0, cells + b1]),
        weights=np.concatenate([m - w1, w1]),
        minlength=half * half * nb,
    ).reshape(half, half, nb)
    k = spec.cell // 2
    g = half - k + 1
    out = np.zeros((g, g, nb))
    for dy in range(k):
        for dx in range(k):
            out += pooled[dy : dy + g, dx : dx + g]
    return out.astype(np.float32)


def sample_descriptors(
    maps: NDArray[np.float32], spec: FrameSpec, points: NDArray[np.float64]
) -> NDArray[np.float32]:
    """Descriptors of the landmarks ``points`` (frame pixels), one row per landmark.

    Parameters
    ----------
    maps : ndarray of shape (G, G, n_bins), float32
        From :func:`orientation_maps`.
    spec : FrameSpec
    points : ndarray of shape (K, 2), float64
        Landmark positions in frame pixels.

    Returns
    -------
    desc : ndarray of shape (K, desc_len), float32
    """
    offs = spec.cell_offsets()
    # frame pixel -> stride-2 grid coordinate of the cell box centred there
    p = ((points[:, None, :] + offs[None]) - (spec.cell / 2 - 0.5)) * 0.5
    p = p.reshape(-1, 2)
    g = maps.shape[0]
    np.clip(p, 0, g - 1.001, out=p)
    i = p.astype(np.int32)
    f = (p - i).astype(np.float32)
    i00 = i[:, 1] * g + i[:, 0]
    vals = maps.reshape(g * g, -1)[np.concatenate([i00, i00 + 1, i00 + g, i00 + g + 1])]
    vals = vals.reshape(4, len(i00), -1)
    fx = f[:, 0:1]
    fy = f[:, 1:2]
    gx = 1 - fx
    gy = 1 - fy
    v = vals[0] * (gx * gy) + vals[1] * (fx * gy) + vals[2] * (gx * fy) + vals[3] * (fx * fy)
    d = v.reshape(points.shape[0], spec.desc_len)
    n = np.sqrt(np.einsum("ij,ij->i", d, d))[:, None] + np.float32(1e-6)
    d = np.minimum(d / n, np.float32(spec.clip))
    n = np.sqrt(np.einsum("ij,ij->i", d, d))[:, None] + np.float32(1e-6)
    return d / n
