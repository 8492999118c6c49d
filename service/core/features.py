"""Gradient-orientation descriptors sampled around projected CANDIDE-3 vertices.

The two per-pixel loops (orientation binning and pooling, descriptor sampling) are compiled
with numba (``cache=True``: compiled once per machine into ``__pycache__``, or into
``NUMBA_CACHE_DIR`` where the package directory is read-only); :func:`warm_up` compiles or
loads them ahead of the first frame.

A face frame is a similarity-normalised grey patch (``FrameSpec``) cut from the image
around the current pose. In it, signed gradient orientations are soft-binned into
``n_bins`` magnitude-weighted maps, pooled over ``cell`` x ``cell`` boxes, and read as a
``grid x grid`` array of cells around each landmark (a SIFT/HOG-like descriptor:
L2-normalised, clipped, renormalised).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray


def _seed_kernel_cache() -> None:
    """Copy prebuilt kernels into an empty ``NUMBA_CACHE_DIR`` (before numba is imported).

    ``FACETRACK_NUMBA_CACHE_SEED`` names a read-only folder of kernels compiled when the
    container image was built; the cache itself must be writable (numba refuses a read-only
    one), so the first process of a container copies the seed into it (a tmpfs) and starts
    without compiling (about 3 s less). A cache built for another CPU is simply recompiled.
    """
    seed, cache = os.environ.get("FACETRACK_NUMBA_CACHE_SEED"), os.environ.get("NUMBA_CACHE_DIR")
    if seed and cache and os.path.isdir(seed) and not os.path.exists(cache):
        try:
            shutil.copytree(seed, cache)
        except OSError:  # another process got there first, or no room: numba compiles
            pass


_seed_kernel_cache()

from numba import njit  # noqa: E402  (after the cache is seeded)

__all__ = [
    "FrameSpec",
    "face_frame",
    "frame_transform",
    "orientation_maps",
    "sample_descriptors",
    "warm_up",
]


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
        if self.cell < 2 or self.cell % 2 or self.size % 2:
            raise ValueError("FrameSpec: cell and size must be even (cells pool a stride-2 grid)")

    @property
    def desc_len(self) -> int:
        """Length of one landmark descriptor."""
        return self.grid * self.grid * self.n_bins

    @property
    def cell_offsets_first(self) -> float:
        """Offset of a descriptor's first cell centre from its landmark, frame pixels."""
        return -(self.grid - 1) / 2.0 * self.cell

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
    # model roll rz turns the face counter-clockwise as seen in the image; undo it
    rot = _frame_linear(spec, rz, k)
    centre = np.array([spec.size / 2.0, spec.size / 2.0 + spec.centre_y * spec.ref_scale])
    t = centre - rot @ (np.array([tx, ty]) * scale_factor)
    return np.hstack([rot, t[:, None]])


def face_frame(
    image: NDArray[np.uint8], spec: FrameSpec, pose: NDArray[np.float64]
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """Cut the normalised face frame for ``pose`` out of a grey or BGR image.

    Only the region under the frame is converted to grey. When the face must shrink by
    more than 4/3, the region is first halved with ``pyrDown`` (Gaussian, then decimation)
    as often as needed, so small and large faces look alike in the frame.

    Parameters
    ----------
    image : ndarray of shape (H, W) or (H, W, 3), uint8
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
    h, w = image.shape[:2]
    half = 0.75 * spec.size / k + 2.0
    x0, x1 = int(max(0, tx - half)), int(min(w, tx + half + 1))
    y0, y1 = int(max(0, ty - half)), int(min(h, ty + half + 1))
    if x1 - x0 < 2 or y1 - y0 < 2:  # the face is off the image: use a border strip
        x0, x1 = max(0, min(x0, w - 2)), max(2, min(x1, w))
        y0, y1 = max(0, min(y0, h - 2)), max(2, min(y1, h))
    roi = image[y0:y1, x0:x1]
    if roi.ndim == 3:
        roi = cv2.cvtColor(roi, cv2.COLOR_BGR2GRAY)
    # roi pixel (u, v) = image (x0 + u, y0 + v); pyrDown's output pixel i is centred on input
    # pixel 2 i, so after n levels u' = u / 2^n
    n = 0
    while k * 2**n < 0.75 and min(roi.shape) >= 8:
        roi = cv2.pyrDown(roi)
        n += 1
    f = 0.5**n
    lin = _frame_linear(spec, rz, k)
    centre = np.array([spec.size / 2.0, spec.size / 2.0 + spec.centre_y * spec.ref_scale])
    # image -> roi (level n): p' = f (p - o);  frame = (lin / f) p' + t
    o = np.array([x0, y0], dtype=np.float64)
    a_roi = np.empty((2, 3))
    a_roi[:, :2] = lin / f
    a_roi[:, 2] = centre - lin @ (np.array([tx, ty]) - o)
    frame = cv2.warpAffine(roi, a_roi, (spec.size, spec.size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    a_full = np.empty((2, 3))
    a_full[:, :2] = lin
    a_full[:, 2] = centre - lin @ np.array([tx, ty])
    return frame.astype(np.float32), a_full


def _frame_linear(spec: FrameSpec, rz: float, k: float) -> NDArray[np.float64]:
    c, s = np.cos(rz), np.sin(rz)
    return np.array([[c, -s], [s, c]]) * k


def orientation_maps(frame: NDArray[np.float32], spec: FrameSpec) -> NDArray[np.float32]:
    """Cell-pooled, soft-binned signed gradient-orientation maps on a stride-2 grid.

    Gradient magnitudes are soft-binned by orientation into ``n_bins`` bins and summed over
    2x2 pixel blocks, then over ``cell/2`` x ``cell/2`` blocks (one compiled pass after
    OpenCV's gradients).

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
    return _pool_orientations(mag, ang, spec.n_bins, spec.cell // 2)


@njit(cache=True, nogil=True)
def _pool_orientations(
    mag: NDArray[np.float32], ang: NDArray[np.float32], nb: int, k: int
) -> NDArray[np.float32]:
    h, w = mag.shape
    half = h // 2
    scale = np.float32(nb / (2 * np.pi))
    pooled = np.zeros((half, w // 2, nb), np.float64)
    for y in range(2 * half):
        for x in range(2 * (w // 2)):
            pos = ang[y, x] * scale  # float32, as the bins were trained
            b0 = int(pos)
            frac = np.float64(pos) - b0
            if b0 >= nb:  # an angle of exactly 2 pi
                b0 = 0
            b1 = b0 + 1
            if b1 >= nb:
                b1 = 0
            m = np.float64(mag[y, x])
            w1 = m * frac
            pooled[y >> 1, x >> 1, b0] += m - w1
            pooled[y >> 1, x >> 1, b1] += w1
    g = half - k + 1
    cell = np.zeros((g, g, nb), np.float32)
    for i in range(g):
        for j in range(g):
            for dy in range(k):
                for dx in range(k):
                    for b in range(nb):
                        cell[i, j, b] += np.float32(pooled[i + dy, j + dx, b])
    return cell


def sample_descriptors(
    maps: NDArray[np.float32], spec: FrameSpec, points: NDArray[np.float64]
) -> NDArray[np.float32]:
    """Descriptors of the landmarks ``points`` (frame pixels), one row per landmark.

    Parameters
    ----------
    maps : ndarray of shape (G, G, n_bins), float32 (or float16)
        From :func:`orientation_maps`.
    spec : FrameSpec
    points : ndarray of shape (K, 2), float64
        Landmark positions in frame pixels.

    Returns
    -------
    desc : ndarray of shape (K, desc_len), float32
    """
    m = maps if maps.dtype == np.float32 else maps.astype(np.float32)
    pts = np.ascontiguousarray(points, dtype=np.float64)
    return _sample(np.ascontiguousarray(m), pts, spec.cell_offsets_first, spec.cell, spec.grid,
                   np.float32(spec.clip))


@njit(cache=True, nogil=True)
def _sample(
    maps: NDArray[np.float32],
    points: NDArray[np.float64],
    first_offset: float,
    cell: int,
    grid: int,
    clip: np.float32,
) -> NDArray[np.float32]:
    g = maps.shape[0]
    nb = maps.shape[2]
    step = cell // 2
    span = (grid - 1) * step
    hi = g - 1.001 - span
    n_pts = points.shape[0]
    out = np.empty((n_pts, grid * grid * nb), np.float32)
    one = np.float32(1.0)
    eps = np.float32(1e-6)
    for p in range(n_pts):
        # landmark -> stride-2 grid coordinate of its first cell; cells sit at whole steps
        fx64 = (points[p, 0] + first_offset) * 0.5 - (cell / 2 - 0.5) * 0.5
        fy64 = (points[p, 1] + first_offset) * 0.5 - (cell / 2 - 0.5) * 0.5
        fx64 = min(max(fx64, 0.0), hi)
        fy64 = min(max(fy64, 0.0), hi)
        ix = int(fx64)
        iy = int(fy64)
        fx = np.float32(fx64 - ix)
        fy = np.float32(fy64 - iy)
        w0 = (one - fx) * (one - fy)
        w1 = fx * (one - fy)
        w2 = (one - fx) * fy
        w3 = fx * fy
        o = 0
        for cy in range(grid):
            for cx in range(grid):
                yy = iy + cy * step
                xx = ix + cx * step
                for b in range(nb):  # the bilinear interpolation of the four nodes
                    out[p, o] = (maps[yy, xx, b] * w0 + maps[yy, xx + 1, b] * w1
                                 + maps[yy + 1, xx, b] * w2 + maps[yy + 1, xx + 1, b] * w3)
                    o += 1
        # L2 normalise, clip, renormalise (SIFT)
        ss = np.float32(0.0)
        for o in range(out.shape[1]):
            ss += out[p, o] * out[p, o]
        n = np.float32(np.sqrt(ss)) + eps
        ss = np.float32(0.0)
        for o in range(out.shape[1]):
            v = min(out[p, o] / n, clip)
            out[p, o] = v
            ss += v * v
        n = np.float32(np.sqrt(ss)) + eps
        for o in range(out.shape[1]):
            out[p, o] = out[p, o] / n
    return out


def warm_up(spec: FrameSpec | None = None) -> None:
    """Compile (first run on a machine, about 3 s) or load the cached kernels now."""
    spec = spec or FrameSpec()
    maps = orientation_maps(np.zeros((spec.size, spec.size), np.float32), spec)
    sample_descriptors(maps, spec, np.full((1, 2), spec.size / 2.0))
