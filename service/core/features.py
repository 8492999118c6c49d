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
    maps : ndarray of shape (G, G, 4, n_bins), float32
        ``maps[i, j, 0, b]``: orientation ``b`` summed over the ``cell`` x ``cell`` box whose
        centre is frame pixel ``(2 j + cell/2 - 0.5, 2 i + cell/2 - 0.5)``;
        ``G = size/2 - cell/2 + 1``. Corners 1-3 repeat the nodes ``(i, j+1)``,
        ``(i+1, j)`` and ``(i+1, j+1)`` (zero past the edge).
    """
    gx = cv2.Sobel(frame, cv2.CV_32F, 1, 0, ksize=1)
    gy = cv2.Sobel(frame, cv2.CV_32F, 0, 1, ksize=1)
    mag, ang = cv2.cartToPolar(gx, gy)
    nb = spec.n_bins
    pos = (ang * np.float32(nb / (2 * np.pi))).ravel()
    b0 = pos.astype(np.intp)
    frac = pos - b0
    b0[b0 == nb] = 0  # an angle of exactly 2 pi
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
    ).astype(np.float32).reshape(half, half, nb)
    k = spec.cell // 2
    g = half - k + 1
    cell = pooled[0:g, 0:g].copy()
    for dy in range(k):
        for dx in range(k):
            if dy or dx:
                cell += pooled[dy : dy + g, dx : dx + g]
    # stack each grid node with its right, lower and lower-right neighbours, so one gather
    # fetches the four corners of a bilinear interpolation
    out = np.empty((g, g, 4, nb), np.float32)
    out[:, :, 0] = cell
    out[:, :-1, 1] = cell[:, 1:]
    out[:, -1, 1] = 0
    out[:-1, :, 2] = cell[1:, :]
    out[-1, :, 2] = 0
    out[:-1, :-1, 3] = cell[1:, 1:]
    out[-1, :, 3] = 0
    out[:, -1, 3] = 0
    return out


def sample_descriptors(
    maps: NDArray[np.float32], spec: FrameSpec, points: NDArray[np.float64]
) -> NDArray[np.float32]:
    """Descriptors of the landmarks ``points`` (frame pixels), one row per landmark.

    Parameters
    ----------
    maps : ndarray of shape (G, G, 4, n_bins), float32
        From :func:`orientation_maps`.
    spec : FrameSpec
    points : ndarray of shape (K, 2), float64
        Landmark positions in frame pixels.

    Returns
    -------
    desc : ndarray of shape (K, desc_len), float32
    """
    g = maps.shape[0]
    cells = _cell_grid(spec, g)
    # landmark -> stride-2 grid coordinate of its first cell; cells sit at whole-grid steps
    first = (points + spec.cell_offsets_first) * 0.5 - (spec.cell / 2 - 0.5) * 0.5
    span = (spec.grid - 1) * (spec.cell // 2)
    np.clip(first, 0, g - 1.001 - span, out=first)
    i = first.astype(np.int32)
    f = (first - i).astype(np.float32)
    base = i[:, 1] * g + i[:, 0]
    idx = (base[:, None] + cells[None, :]).ravel()  # (K * grid*grid,)
    corners = maps.reshape(g * g, 4, -1)[idx]  # (K*cells, 4, n_bins)
    fx, fy = f[:, 0], f[:, 1]
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    wts = np.repeat(wts, cells.size, axis=0)  # (K*cells, 4)
    d = np.einsum("nkb,nk->nb", corners, wts).reshape(points.shape[0], spec.desc_len)
    n = np.sqrt(np.einsum("ij,ij->i", d, d))[:, None] + np.float32(1e-6)
    d = np.minimum(d / n, np.float32(spec.clip))
    n = np.sqrt(np.einsum("ij,ij->i", d, d))[:, None] + np.float32(1e-6)
    return d / n


_CELL_GRID: dict[tuple, NDArray[np.int64]] = {}


def _cell_grid(spec: FrameSpec, g: int) -> NDArray[np.int64]:
    """Flat grid offsets of a descriptor's cells from its first cell (cached)."""
    key = (spec.grid, spec.cell, g)
    if key not in _CELL_GRID:
        step = spec.cell // 2
        yy, xx = np.mgrid[0 : spec.grid, 0 : spec.grid] * step
        arr = (yy * g + xx).ravel().astype(np.int64)
        arr.setflags(write=False)
        _CELL_GRID[key] = arr
    return _CELL_GRID[key]
