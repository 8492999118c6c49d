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

import math
import os
import shutil
from dataclasses import dataclass
from typing import Any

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
    "face_frame_reference",
    "frame_maps",
    "frame_transform",
    "gradient_maps",
    "orientation_maps",
    "orientation_maps_reference",
    "sample_descriptors",
    "warm_up",
]


# the face frame's geometry: IEEE arithmetic as written (no contraction), as numpy's
_EXACT_GEOM: dict[str, Any] = {"cache": True, "nogil": True}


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
    kind : str
        ``"orientation"``: soft-binned gradient orientations (:func:`orientation_maps`);
        ``"gradient"``: the signed and absolute gradient sums of SURF (:func:`gradient_maps`,
        ``n_bins`` 4).
    """

    size: int = 96
    ref_scale: float = 50.0
    centre_y: float = -0.25
    n_bins: int = 8
    cell: int = 4
    grid: int = 4
    clip: float = 0.2
    kind: str = "orientation"

    def __post_init__(self) -> None:
        if self.size < 32 or self.ref_scale <= 0 or self.n_bins < 2 or self.grid < 1:
            raise ValueError(f"invalid FrameSpec {self}")
        if self.kind not in ("orientation", "gradient") or (
                self.kind == "gradient" and self.n_bins != 4):
            raise ValueError(f"FrameSpec: kind {self.kind!r} (gradient maps have 4 channels)")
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

    The region is the square of half-width ``0.75 size / k`` around the face (clipped to
    the image), but only the part of it the frame's pixels read (through the pyramid's
    5-tap filters and the bilinear warp) is converted and reduced, cut on the square's own
    decimation grid: the frame is the one the whole square gives
    (:func:`face_frame_reference`, tested equal), at about half the work for upright faces.
    The geometry (region, pyramid levels, both affine maps) is one compiled call
    (:func:`_frame_geometry`).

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
    return face_frame_scaled(image, spec, pose, 1)


def face_frame_scaled(
    image: NDArray[np.uint8], spec: FrameSpec, pose: NDArray[np.float64], image_scale: int
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """:func:`face_frame` from a frame decoded at ``1 / image_scale`` by JPEG DCT scaling.

    ``pose`` is in the full frame's pixels. A DCT-scaled pixel ``j`` is the mean of the full
    pixels ``s j .. s j + s - 1`` (centred on ``s j + (s - 1) / 2``), so the pose is mapped
    into the reduced image, cut there (one ``pyrDown`` level fewer per halving), and the
    returned affine maps full-frame pixels to the face frame as :func:`face_frame`'s does.
    """
    h, w = image.shape[:2]
    rz, tx, ty, scale = float(pose[2]), float(pose[3]), float(pose[4]), float(pose[5])
    if not (abs(rz) < _POSE_LIMIT and abs(tx) < _POSE_LIMIT and abs(ty) < _POSE_LIMIT
            and abs(scale) < _POSE_LIMIT):  # NaN fails these too
        raise ValueError(f"face frame of a pose out of range: {np.asarray(pose)[2:6]}")
    box, a_roi, a_full = _frame_geometry(h, w, spec.size, spec.ref_scale, spec.centre_y, rz,
                                         tx, ty, scale, float(image_scale))
    x0, y0, x1, y1, n = box
    roi = image[y0:y1, x0:x1]
    if roi.ndim == 3:
        roi = cv2.cvtColor(roi, cv2.COLOR_BGR2GRAY)
    # roi pixel (u, v) = image (x0 + u, y0 + v); pyrDown's output pixel i is centred on input
    # pixel 2 i, so after n levels u' = u / 2^n
    for _ in range(n):
        roi = cv2.pyrDown(roi)
    frame = cv2.warpAffine(roi, a_roi, (spec.size, spec.size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return frame.astype(np.float32), a_full


#: Poses with a coordinate this large (or not finite) are refused: the compiled geometry
#: converts pixel coordinates to 64-bit integers.
_POSE_LIMIT = 1e12


@njit(**_EXACT_GEOM)
def _frame_geometry(h, w, size, ref_scale, centre_y, rz, tx, ty, scale, s):
    """Where :func:`face_frame_scaled` cuts, and its maps: one compiled call per frame.

    The pose ``(rz, tx, ty, scale)`` is in full-frame pixels, the image decoded at ``1 / s``.
    Returns ``(x0, y0, x1, y1, n)`` (the region of the reduced image and its ``pyrDown``
    levels), the region -> frame affine and the full frame -> frame affine.
    """
    c0 = (s - 1.0) / 2.0
    rtx, rty, rscale = (tx - c0) / s, (ty - c0) / s, scale / s
    k = ref_scale / rscale
    x0, y0, x1, y1 = _square_box(h, w, size, rtx, rty, k)
    # pyramid levels as the whole square would get them
    n, rh, rw = 0, y1 - y0, x1 - x0
    while k * 2.0**n < 0.75 and min(rh, rw) >= 8:
        rh, rw = (rh + 1) // 2, (rw + 1) // 2
        n += 1
    f = 0.5**n
    # the frame's footprint in the square's level-n pixels: frame pixel q comes from image
    # point (tx, ty) + R(-rz) (q - centre) / k; the bilinear warp reads floor(u) ..
    # floor(u) + 1 (one more for its fixed-point rounding), a level's pixel i reads pixels
    # 2i - 2 .. 2i + 2 of the level below
    c, sn = math.cos(rz) / k, math.sin(rz) / k
    cx, cy = size / 2.0, size / 2.0 + centre_y * ref_scale
    s1 = size - 1.0
    umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
    for corner in range(4):
        qx = (s1 if corner & 1 else 0.0) - cx
        qy = (s1 if corner & 2 else 0.0) - cy
        u = c * qx + sn * qy
        v = -sn * qx + c * qy
        umin, umax, vmin, vmax = min(umin, u), max(umax, u), min(vmin, v), max(vmax, v)
    lo_x = math.floor((umin + rtx - x0) * f) - 2
    lo_y = math.floor((vmin + rty - y0) * f) - 2
    hi_x = math.floor((umax + rtx - x0) * f) + 3
    hi_y = math.floor((vmax + rty - y0) * f) + 3
    for _ in range(n):
        lo_x, lo_y, hi_x, hi_y = 2 * lo_x - 2, 2 * lo_y - 2, 2 * hi_x + 2, 2 * hi_y + 2
    step = 1 << n  # keep the square's decimation phase
    cx0 = x0 + max(0, lo_x // step * step)
    cy0 = y0 + max(0, lo_y // step * step)
    cx1, cy1 = min(x1, x0 + hi_x + 1), min(y1, y0 + hi_y + 1)
    if cx1 - cx0 >= 2 and cy1 - cy0 >= 2:
        x0, y0, x1, y1 = cx0, cy0, cx1, cy1
    a_roi, a_red = _warp_maps(size, ref_scale, centre_y, rz, k, f, rtx, rty, x0, y0)
    a_full = np.empty((2, 3))
    for i in range(2):  # reduced-image map -> full-frame map
        a_full[i, 0] = a_red[i, 0] / s
        a_full[i, 1] = a_red[i, 1] / s
        a_full[i, 2] = a_red[i, 2] - (a_red[i, 0] + a_red[i, 1]) * (c0 / s)
    return (x0, y0, x1, y1, n), a_roi, a_full


@njit(**_EXACT_GEOM)
def _square_box(h, w, size, tx, ty, k):
    """The square region ``x0, y0, x1, y1`` around the face, clipped to an ``h x w`` image.

    Half-width ``0.75 size / k + 2``; a border strip when the face is off the image.
    """
    half = 0.75 * size / k + 2.0
    x0, x1 = int(max(0.0, tx - half)), int(min(float(w), tx + half + 1))
    y0, y1 = int(max(0.0, ty - half)), int(min(float(h), ty + half + 1))
    if x1 - x0 < 2 or y1 - y0 < 2:  # the face is off the image: use a border strip
        x0, x1 = max(0, min(x0, w - 2)), max(2, min(x1, w))
        y0, y1 = max(0, min(y0, h - 2)), max(2, min(y1, h))
    return x0, y0, x1, y1


@njit(**_EXACT_GEOM)
def _warp_maps(size, ref_scale, centre_y, rz, k, f, tx, ty, ox, oy):
    """Region -> frame and image -> frame affines of a region reduced by ``f`` at ``(ox, oy)``.

    image -> roi (reduced): p' = f (p - o);  frame = (lin / f) p' + c - lin t
    """
    c, sn = math.cos(rz) * k, math.sin(rz) * k
    lin00, lin01, lin10, lin11 = c, -sn, sn, c
    cx, cy = size / 2.0, size / 2.0 + centre_y * ref_scale
    a_roi = np.empty((2, 3))
    a_full = np.empty((2, 3))
    a_roi[0, 0], a_roi[0, 1] = lin00 / f, lin01 / f
    a_roi[1, 0], a_roi[1, 1] = lin10 / f, lin11 / f
    dx, dy = tx - ox, ty - oy
    a_roi[0, 2] = cx - (lin00 * dx + lin01 * dy)
    a_roi[1, 2] = cy - (lin10 * dx + lin11 * dy)
    a_full[0, 0], a_full[0, 1], a_full[1, 0], a_full[1, 1] = lin00, lin01, lin10, lin11
    a_full[0, 2] = cx - (lin00 * tx + lin01 * ty)
    a_full[1, 2] = cy - (lin10 * tx + lin11 * ty)
    return a_roi, a_full


def face_frame_reference(
    image: NDArray[np.uint8], spec: FrameSpec, pose: NDArray[np.float64]
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """:func:`face_frame` over the whole region around the face (the reference).

    The frame as the model was first trained with it: the square region of half-width
    ``0.75 size / k`` around the face, converted to grey and reduced as a whole.
    """
    _, _, rz, tx, ty, scale = pose
    k = spec.ref_scale / scale
    x0, y0, x1, y1 = _square_box(image.shape[0], image.shape[1], spec.size, float(tx),
                                 float(ty), float(k))
    roi = image[y0:y1, x0:x1]
    if roi.ndim == 3:
        roi = cv2.cvtColor(roi, cv2.COLOR_BGR2GRAY)
    # roi pixel (u, v) = image (x0 + u, y0 + v); pyrDown's output pixel i is centred on input
    # pixel 2 i, so after n levels u' = u / 2^n
    n = 0
    while k * 2**n < 0.75 and min(roi.shape) >= 8:
        roi = cv2.pyrDown(roi)
        n += 1
    return _warp_region(roi, spec, rz, k, 0.5**n, (tx, ty), (x0, y0))


def _warp_region(
    roi: NDArray[np.uint8], spec: FrameSpec, rz: float, k: float, f: float,
    t: tuple[float, float], origin: tuple[int, int],
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """The face frame from a grey region reduced by ``f``, its pixel (0, 0) at ``origin``.

    Returns the frame and the full-image affine (image -> frame).
    """
    a_roi, a_full = _warp_maps(spec.size, spec.ref_scale, spec.centre_y, float(rz), float(k),
                               float(f), float(t[0]), float(t[1]), int(origin[0]),
                               int(origin[1]))
    frame = cv2.warpAffine(roi, a_roi, (spec.size, spec.size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    return frame.astype(np.float32), a_full


def _frame_linear(spec: FrameSpec, rz: float, k: float) -> NDArray[np.float64]:
    c, s = np.cos(rz), np.sin(rz)
    return np.array([[c, -s], [s, c]]) * k


def orientation_maps(frame: NDArray[np.float32], spec: FrameSpec) -> NDArray[np.float32]:
    """Cell-pooled, soft-binned signed gradient-orientation maps on a stride-2 grid.

    Central-difference gradients (OpenCV's ``Sobel`` with ``ksize=1``, reflected border),
    their magnitude and OpenCV's polynomial ``atan2`` (``cartToPolar``), magnitudes
    soft-binned by orientation into ``n_bins`` bins and summed over 2x2 pixel blocks, then
    over ``cell/2`` x ``cell/2`` blocks: one compiled pass (:func:`orientation_maps_reference`
    is the same arithmetic through OpenCV; a test holds them equal).

    Returns
    -------
    maps : ndarray of shape (G, G, n_bins), float32
        ``maps[i, j, b]``: orientation ``b`` summed over the ``cell`` x ``cell`` box whose
        centre is frame pixel ``(2 j + cell/2 - 0.5, 2 i + cell/2 - 0.5)``;
        ``G = size/2 - cell/2 + 1``.
    """
    f = frame if frame.dtype == np.float32 else frame.astype(np.float32)
    return _orientation_cells(np.ascontiguousarray(f), spec.n_bins, spec.cell // 2)


def gradient_maps(frame: NDArray[np.float32], spec: FrameSpec) -> NDArray[np.float32]:
    """Cell sums of ``dx, dy, |dx|, |dy|`` (SURF's), on :func:`orientation_maps`' grid.

    Central differences (none across the frame's border: reflected, as ``cv2.Sobel``),
    summed over 2x2 pixel blocks, then over ``cell/2`` x ``cell/2`` blocks (one compiled
    pass, :func:`_gradient_cells`). A quarter of the orientation maps' work per pixel: no
    angle, no bins to scatter into.

    Returns
    -------
    maps : ndarray of shape (G, G, 4), float32
    """
    f = frame if frame.dtype == np.float32 else frame.astype(np.float32)
    return _gradient_cells(np.ascontiguousarray(f), spec.cell // 2)


def frame_maps(frame: NDArray[np.float32], spec: FrameSpec) -> NDArray[np.float32]:
    """The cell maps ``spec.kind`` names (:func:`orientation_maps` or :func:`gradient_maps`)."""
    if spec.kind == "gradient":
        return gradient_maps(frame, spec)
    return orientation_maps(frame, spec)


def orientation_maps_reference(frame: NDArray[np.float32],
                               spec: FrameSpec) -> NDArray[np.float32]:
    """:func:`orientation_maps` through OpenCV (``Sobel``, ``cartToPolar``) and one kernel.

    The implementation the model was first trained with, kept as the reference of the fused
    kernel.
    """
    gx = cv2.Sobel(frame, cv2.CV_32F, 1, 0, ksize=1)
    gy = cv2.Sobel(frame, cv2.CV_32F, 0, 1, ksize=1)
    mag, ang = cv2.cartToPolar(gx, gy)
    return _pool_orientations(mag, ang, spec.n_bins, spec.cell // 2)


# OpenCV's fastAtan32f (modules/core/src/mathfuncs_core.simd.hpp): a degree-7 polynomial in
# degrees, scaled to radians; with FMA contraction allowed, the kernel's result equals
# ``cv2.cartToPolar``'s bit for bit on every integer gradient pair (tested exhaustively).
_ATAN_P1 = np.float32(0.9997878412794807 * np.float32(180 / np.pi))
_ATAN_P3 = np.float32(-0.3258083974640975 * np.float32(180 / np.pi))
_ATAN_P5 = np.float32(0.1555786518463281 * np.float32(180 / np.pi))
_ATAN_P7 = np.float32(-0.04432655554792128 * np.float32(180 / np.pi))
_ATAN_EPS = np.float32(np.finfo(np.float64).eps)
_DEG_TO_RAD = np.float32(np.pi / 180)


# error_model="numpy": no zero-division branches, so the pixel loops vectorise. "contract"
# (fused multiply-add) only where OpenCV's own SIMD code uses it; elsewhere IEEE as written.
_FAST: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": {"contract"},
                         "error_model": "numpy"}
_EXACT: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_FAST)
def _atan_cv(y: np.float32, x: np.float32) -> np.float32:
    ax = abs(x)
    ay = abs(y)
    steep = ax < ay
    lo = ax if steep else ay
    hi = ay if steep else ax
    c = lo / (hi + _ATAN_EPS)
    cc = c * c
    a = (((_ATAN_P7 * cc + _ATAN_P5) * cc + _ATAN_P3) * cc + _ATAN_P1) * c
    a = np.float32(90.0) - a if steep else a
    a = np.float32(180.0) - a if x < 0 else a
    a = np.float32(360.0) - a if y < 0 else a
    return a * _DEG_TO_RAD


@njit(**_FAST)
def _bin(gx: np.float32, gy: np.float32, nb: int, scale: np.float32
         ) -> tuple[np.int32, np.float64, np.float64]:
    """Lower bin, its weight and the next bin's weight of one gradient."""
    mag = np.float32(np.sqrt(gx * gx + gy * gy))
    pos = _atan_cv(gy, gx) * scale  # float32, as the bins were trained
    b0 = np.int32(pos)
    frac = np.float64(pos) - b0
    m = np.float64(mag)
    w1 = m * frac
    return (b0 if b0 < nb else np.int32(0)), m - w1, w1  # b0 == nb: an angle of exactly 2 pi


@njit(**_FAST)
def _row_bins(up: NDArray[np.float32], row: NDArray[np.float32], down: NDArray[np.float32],
              nb: int, b0s: NDArray[np.int32], w0s: NDArray[np.float64],
              w1s: NDArray[np.float64]) -> None:
    """Soft bins of the pixels of ``row`` (``up``/``down``: its neighbour rows)."""
    w = row.shape[0]
    scale = np.float32(nb / (2 * np.pi))
    for x in range(1, w - 1):
        b0s[x], w0s[x], w1s[x] = _bin(row[x + 1] - row[x - 1], down[x] - up[x], nb, scale)
    # the reflected border leaves no horizontal gradient in the end columns
    zero = np.float32(0.0)
    b0s[0], w0s[0], w1s[0] = _bin(zero, down[0] - up[0], nb, scale)
    b0s[w - 1], w0s[w - 1], w1s[w - 1] = _bin(zero, down[w - 1] - up[w - 1], nb, scale)


@njit(**_FAST)
def _orientation_cells(frame: NDArray[np.float32], nb: int, k: int) -> NDArray[np.float32]:
    h, w = frame.shape
    half_h, half_w = h // 2, w // 2
    g = half_h - k + 1
    gw = half_w - k + 1
    n = gw * nb
    b0s = np.empty(w, np.int32)
    w0s = np.empty(w, np.float64)
    w1s = np.empty(w, np.float64)
    # the last k rows of 2x2 sums, (row % k, column * nb + bin), float64 as the reference
    pooled = np.empty((k, half_w * nb), np.float64)
    cell = np.zeros((g, n), np.float32)
    for yy in range(half_h):
        prow = pooled[yy % k]
        prow[:] = 0.0
        for y in range(2 * yy, 2 * yy + 2):
            # BORDER_REFLECT_101 rows, as cv2.Sobel
            _row_bins(frame[y - 1 if y > 0 else 1], frame[y],
                      frame[y + 1 if y < h - 1 else h - 2], nb, b0s, w0s, w1s)
            for x in range(2 * half_w):  # in pixel order, as the reference accumulates
                b0 = b0s[x]
                o = (x >> 1) * nb
                prow[o + b0] += w0s[x]
                prow[o + (b0 + 1 if b0 + 1 < nb else 0)] += w1s[x]
        i = yy - k + 1
        if i < 0:
            continue
        crow = cell[i]  # box sums over whole rows: long, contiguous loops
        for dy in range(k):
            src_row = pooled[(i + dy) % k]
            for dx in range(k):
                src = src_row[dx * nb : dx * nb + n]
                for t in range(n):
                    crow[t] += np.float32(src[t])
    return cell.reshape(g, gw, nb)


@njit(**_FAST)
def _gradient_cells(frame: NDArray[np.float32], k: int) -> NDArray[np.float32]:
    h, w = frame.shape
    half_h, half_w = h // 2, w // 2
    g = half_h - k + 1
    gw = half_w - k + 1
    pooled = np.empty((half_h, half_w * 4), np.float32)
    zero = np.float32(0.0)
    for yy in range(half_h):  # a 2x2 block at a time: each sum is written once
        prow = pooled[yy]
        y0, y1 = 2 * yy, 2 * yy + 1
        r0, r1 = frame[y0], frame[y1]
        # reflected rows at the border: no vertical gradient there
        u0 = frame[y0 - 1] if y0 > 0 else r1
        d0 = r1
        u1 = r0
        d1 = frame[y1 + 1] if y1 < h - 1 else r0
        for xx in range(half_w):
            x0, x1 = 2 * xx, 2 * xx + 1
            a0 = r0[x0 + 1] - r0[x0 - 1] if x0 > 0 else zero
            a1 = r0[x1 + 1] - r0[x1 - 1] if x1 < w - 1 else zero
            b0 = r1[x0 + 1] - r1[x0 - 1] if x0 > 0 else zero
            b1 = r1[x1 + 1] - r1[x1 - 1] if x1 < w - 1 else zero
            c0, c1 = d0[x0] - u0[x0], d0[x1] - u0[x1]
            e0, e1 = d1[x0] - u1[x0], d1[x1] - u1[x1]
            o = xx * 4
            prow[o] = (a0 + a1) + (b0 + b1)
            prow[o + 1] = (c0 + c1) + (e0 + e1)
            prow[o + 2] = (abs(a0) + abs(a1)) + (abs(b0) + abs(b1))
            prow[o + 3] = (abs(c0) + abs(c1)) + (abs(e0) + abs(e1))
    n = gw * 4
    cell = np.zeros((g, n), np.float32)
    for i in range(g):
        crow = cell[i]
        for dy in range(k):
            src_row = pooled[i + dy]
            for dx in range(k):
                for t in range(n):
                    crow[t] += src_row[dx * 4 + t]
    return cell.reshape(g, gw, 4)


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
    maps: NDArray[np.float32], spec: FrameSpec, points: NDArray[np.float64], dilation: int = 1
) -> NDArray[np.float32]:
    """Descriptors of the landmarks ``points`` (frame pixels), one row per landmark.

    ``dilation``: the cells ``dilation`` times ``spec.cell`` apart (each still pooling
    ``spec.cell`` pixels): a descriptor that reaches further for as many numbers.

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
    return _sample(np.ascontiguousarray(m), pts, spec.cell_offsets_first, spec.cell,
                   spec.grid, np.float32(spec.clip), int(dilation))


@njit(**_EXACT)
def _sample(
    maps: NDArray[np.float32],
    points: NDArray[np.float64],
    first_offset: float,
    cell: int,
    grid: int,
    clip: np.float32,
    dilation: int,
) -> NDArray[np.float32]:
    out = np.empty((points.shape[0], grid * grid * maps.shape[2]), np.float32)
    for p in range(points.shape[0]):
        interpolate_point(maps, points[p, 0], points[p, 1], first_offset, cell, grid, out[p],
                          dilation)
    normalise_rows(out, clip)
    return out


@njit(**_EXACT)
def interpolate_point(
    maps: NDArray[np.float32],
    px: float,
    py: float,
    first_offset: float,
    cell: int,
    grid: int,
    out: NDArray[np.float32],
    dilation: int,
) -> None:
    """One landmark's raw descriptor at frame pixel ``(px, py)`` into ``out`` (compiled).

    Its cells are ``dilation * cell`` pixels apart; ``first_offset`` is the first one's offset
    at dilation 1 (``FrameSpec.cell_offsets_first``), so ``dilation`` times it here.

    With :func:`normalise_rows`, the one implementation of the sampling:
    :func:`sample_descriptors` (training) and the per-frame cascade kernel
    (``sdm.run_cascade``) both call them.
    """
    g = maps.shape[0]
    nb = maps.shape[2]
    step = (cell // 2) * dilation
    span = (grid - 1) * step
    hi = g - 1.001 - span
    one = np.float32(1.0)
    # landmark -> stride-2 grid coordinate of its first cell; cells sit at whole steps
    off = first_offset * dilation
    fx64 = (px + off) * 0.5 - (cell / 2 - 0.5) * 0.5
    fy64 = (py + off) * 0.5 - (cell / 2 - 0.5) * 0.5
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
    rows = maps.reshape(g, g * nb)
    for cy in range(grid):
        top = rows[iy + cy * step]
        bottom = rows[iy + cy * step + 1]
        for cx in range(grid):
            a = (ix + cx * step) * nb
            o = (cy * grid + cx) * nb
            if nb == 8:  # the default: a fixed count the compiler turns into one vector op
                for b in range(8):
                    out[o + b] = (top[a + b] * w0 + top[a + 8 + b] * w1
                                  + bottom[a + b] * w2 + bottom[a + 8 + b] * w3)
            elif nb == 4:  # gradient maps (kind "gradient"), fixed too: 68 points 19 -> 13.5 us
                for b in range(4):
                    out[o + b] = (top[a + b] * w0 + top[a + 4 + b] * w1
                                  + bottom[a + b] * w2 + bottom[a + 4 + b] * w3)
            else:
                for b in range(nb):  # the bilinear interpolation of the four nodes
                    out[o + b] = (top[a + b] * w0 + top[a + nb + b] * w1
                                  + bottom[a + b] * w2 + bottom[a + nb + b] * w3)


@njit(**_EXACT)
def normalise_rows(desc: NDArray[np.float32], clip: np.float32) -> None:
    """SIFT normalisation of each row in place: L2-normalise, clip, renormalise.

    Every row's sum of squares runs in element order (float32), as one row at a time would;
    the rows are only interleaved so that their additions overlap, and the divisions run
    row by row (vectorised).
    """
    n_rows, n = desc.shape
    eps = np.float32(1e-6)
    norm = np.empty(n_rows, np.float32)
    for rep in range(2):
        ss = np.zeros(n_rows, np.float32)
        for o in range(n):
            for p in range(n_rows):
                ss[p] += desc[p, o] * desc[p, o]
        for p in range(n_rows):
            norm[p] = np.float32(np.sqrt(ss[p])) + eps
        for p in range(n_rows):
            row = desc[p]
            d = norm[p]
            if rep == 0:
                for o in range(n):
                    row[o] = min(row[o] / d, clip)
            else:
                for o in range(n):
                    row[o] = row[o] / d


def warm_up(spec: FrameSpec | None = None) -> None:
    """Compile (first run on a machine, a few seconds) or load the cached kernels now.

    Every per-frame kernel: these of the features (the face frame's geometry, orientations,
    gradient sums, sampling), the compiled cascade (``sdm``), the read-out
    (``face.read_out``) and the landmark refinements (``refine._refine_kernel``), called
    with arrays typed as a loaded model's (read-only weights and geometry), so the first
    frame of a session does not compile or load any.
    """
    spec = spec or FrameSpec()
    face_frame(np.zeros((64, 64), np.uint8), spec, np.array([0.0, 0.0, 0.0, 32.0, 32.0, 20.0]))
    maps = orientation_maps(np.zeros((spec.size, spec.size), np.float32), spec)
    sample_descriptors(maps, spec, np.full((1, 2), spec.size / 2.0))
    gmaps = gradient_maps(np.zeros((spec.size, spec.size), np.float32), spec)
    from . import face, refine, sdm  # here, not at import: they import this module

    def ro(a: NDArray) -> NDArray:
        a = np.ascontiguousarray(a)
        a.setflags(write=False)
        return a

    n_par, k = 27, 2
    th = np.zeros(n_par)
    th[5] = 50.0
    sdm._cascade(maps, np.eye(2, 3), th, ro(np.zeros(3 * k)), ro(np.zeros((3 * k, n_par - 6))),
                 ro(np.zeros((1, n_par, k * spec.desc_len), np.int16)),
                 ro(np.zeros((1, n_par), np.float32)), ro(np.zeros((1, n_par), np.float32)),
                 ro(np.ones(1, np.int64)), spec.cell_offsets_first, spec.cell,
                 spec.grid, np.float32(spec.clip), 0, 0)
    face.read_out(th, ro(np.zeros(3 * k)), ro(np.zeros((3 * k, n_par - 6))),
                  ro(np.zeros(1, np.int64)), ro(np.zeros((1, 3))))
    for m in (maps, gmaps):  # both refinements, blending two banks (one signature)
        w = ro(np.zeros((1, 2, spec.grid * spec.grid * m.shape[2]), np.float32))  # weights_t
        off = np.zeros((1, 2), np.float32)
        refine._refine_kernel(m, np.eye(2, 3), np.full((1, 2), spec.size / 2.0),
                              spec.cell_offsets_first, spec.cell, spec.grid,
                              np.float32(spec.clip), w, off, w, off, np.float32(0.5),
                              *refine._NO_JOINT)
