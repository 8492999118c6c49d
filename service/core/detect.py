"""Face detectors that start (and restart) the tracker: skin colour, Haar cascade, motion.

Three sources of face candidates, all returning :class:`~service.core.types.Box`:

- **Skin colour** (Ahlberg 2002, Section 4): per-pixel skin / non-skin log-likelihood ratio by
  table lookup (:class:`~service.core.skin.SkinModel`), Gaussian blur, threshold, connected
  components; each blob's image moments give centre, size and in-plane rotation
  (:func:`blob_box`). :func:`detect_skin` returns the largest blob.
- **Haar cascade**: OpenCV's ``haarcascade_frontalface_default.xml`` (loaded once per process),
  boxes mapped to the landmark-box convention of :func:`landmark_box` (:func:`detect_cascade`).
- **Motion**: :class:`FaceFinder`, one per session, keeps the previous frame and a per-pixel
  time of last change. A skin blob becomes a candidate only if it moved recently or a cascade
  box confirms it, so a static skin-coloured background (a wooden door, a beige wall) is never
  offered to the tracker on colour alone. The cascade scans the whole frame every 500 ms
  and, in between, only a region around the largest skin blob and the moving-skin blob
  (:func:`detect_cascade_near`).

The stateless functions take one image; :meth:`FaceFinder.candidates` is the temporal mode and
rejects timestamps that go backwards. All images are BGR ``uint8`` arrays of shape
``(H, W, 3)`` (the cascade also takes ``(H, W)`` grey); a wrong dtype or shape raises
:class:`ValueError`.

Ground truth for evaluation is :func:`landmark_box`: the axis-aligned box of all annotated
points (iBUG-68: jaw 0-16, brows, nose, eyes, mouth; IMM-58: jaw 0-12, brows, eyes, nose,
mouth), i.e. brow top to chin, jaw side to jaw side. IoU (:func:`box_iou`) is axis-aligned and
ignores the angle.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from . import skin as _skin
from .annotations import load_pts
from .skin import ColourSpace, SkinModel
from .types import Box

__all__ = [
    "DetectorOptions",
    "FaceFinder",
    "SkinModel",
    "blob_box",
    "blob_ellipse",
    "box_iou",
    "detect_cascade",
    "detect_cascade_near",
    "detect_skin",
    "fit_skin_box_gain",
    "landmark_box",
    "load_skin_model",
    "skin_blobs",
    "skin_mask",
    "CASCADE_BOX_GAIN",
    "SOURCES",
]

#: Candidate sources, in the order :meth:`FaceFinder.candidates` ranks them.
SOURCES: tuple[str, ...] = ("combined", "cascade", "skin", "motion")

#: Haar box → landmark box: ``(width gain, height gain, dx, dy)``, with the centre shift in
#: units of the Haar box width. Median ratios measured on the HELEN-train crops
#: (``bench/bench_detect.py --calibrate --limit 300``: 268 boxes on 300 crops); the cascade's
#: square box is larger than the landmark box and sits 0.14 box widths higher.
CASCADE_BOX_GAIN: tuple[float, float, float, float] = (0.860, 0.825, -0.004, 0.143)

_CASCADE_FILE = "haarcascade_frontalface_default.xml"


@dataclass(frozen=True)
class DetectorOptions:
    """Settings of all three detectors (validated on construction).

    Attributes
    ----------
    work_max_side : int
        The skin and motion maps are computed on the frame downscaled so that its longer side
        is at most this many pixels.
    skin_blur_sigma : float
        Gaussian blur of the log-likelihood-ratio map, in working pixels.
    skin_threshold : float
        Skin where the blurred log-likelihood ratio exceeds this.
    min_blob_frac : float
        Smallest blob kept, as a fraction of the working image area.
    max_skin_blobs : int
        Largest blobs considered per frame by :class:`FaceFinder`.
    cascade_max_side : int
        The cascade runs on the grey frame downscaled to at most this longer side.
    cascade_scale_factor : float
    cascade_min_neighbors : int
    cascade_min_size : int
        Smallest face searched, pixels of the downscaled frame (at least 24, the model size).
    cascade_min_weight : float
        Boxes whose final-stage level weight is below this are dropped (real faces score
        about 1-11; weak hits on smooth synthetic shapes score below 0).
    cascade_contrast : str
        How the cascade's grey image is normalised: ``"global"`` (``equalizeHist``, the
        default) or ``"local"`` (CLAHE, 8x8 tiles, clip limit 2, instead): a face
        much darker or brighter than the rest of the frame (a person in front of a window)
        gets the contrast the cascade needs. The tracker's harder search uses it when the
        global pass finds nothing.
    motion_threshold : float
        Grey-level change (after a 5x5 blur) that counts as motion.
    motion_memory_ms : int
        A pixel counts as moving for this long after it last changed.
    min_motion_frac : float
        A skin blob passes the motion gate when this fraction of the pixels in its box
        moved recently.
    confirm_iou : float
        A skin blob and a cascade box with at least this IoU confirm each other.
    full_cascade_every_ms : int
        :class:`FaceFinder` runs the cascade on the whole frame at most this often (and on
        the first frame); in between only around the largest skin blob and the moving-skin
        blob (:func:`detect_cascade_near`), 4-5x cheaper. 0 = whole frame every time.
    roi_scale : float
        Side of a cascade region around a blob, in units of ``max(width, 0.75 height)`` of
        the blob's box.
    roi_side : int
        Pixels a cascade region is resampled to.
    """

    work_max_side: int = 160
    skin_blur_sigma: float = 1.5
    skin_threshold: float = 0.0
    min_blob_frac: float = 0.004
    max_skin_blobs: int = 3
    cascade_max_side: int = 320
    cascade_scale_factor: float = 1.1
    cascade_min_neighbors: int = 4
    cascade_min_size: int = 24
    cascade_min_weight: float = 1.0
    cascade_contrast: str = "global"
    motion_threshold: float = 10.0
    motion_memory_ms: int = 1000
    min_motion_frac: float = 0.05
    confirm_iou: float = 0.3
    full_cascade_every_ms: int = 500
    roi_scale: float = 2.0
    roi_side: int = 96

    def __post_init__(self) -> None:
        if self.work_max_side < 32:
            raise ValueError(f"work_max_side must be >= 32, got {self.work_max_side}")
        if self.cascade_max_side < 48:
            raise ValueError(f"cascade_max_side must be >= 48, got {self.cascade_max_side}")
        if not self.cascade_scale_factor > 1.0:
            raise ValueError("cascade_scale_factor must be > 1")
        if self.cascade_min_size < 24:
            raise ValueError("cascade_min_size must be >= 24 (the cascade's window)")
        if self.skin_blur_sigma < 0 or self.motion_threshold <= 0 or self.motion_memory_ms < 0:
            raise ValueError("skin_blur_sigma, motion_memory_ms must be >= 0, motion_threshold > 0")
        for name in ("min_blob_frac", "min_motion_frac", "confirm_iou"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if self.full_cascade_every_ms < 0 or self.roi_scale < 1.0 or self.roi_side < 48:
            raise ValueError("full_cascade_every_ms must be >= 0, roi_scale >= 1, roi_side >= 48")
        if self.cascade_contrast not in ("global", "local"):
            raise ValueError(f"cascade_contrast must be 'global' or 'local', "
                             f"got {self.cascade_contrast!r}")
        if self.max_skin_blobs < 1 or self.cascade_min_neighbors < 0:
            raise ValueError("max_skin_blobs must be >= 1 and cascade_min_neighbors >= 0")


_DEFAULT_OPTIONS = DetectorOptions()


def _check_bgr(image: object, *, allow_grey: bool = False) -> NDArray[np.uint8]:
    ok = (
        isinstance(image, np.ndarray)
        and image.dtype == np.uint8
        and ((image.ndim == 3 and image.shape[2] == 3) or (allow_grey and image.ndim == 2))
    )
    if not ok:
        what = (
            f"{image.dtype} array of shape {image.shape}"
            if isinstance(image, np.ndarray)
            else type(image).__name__
        )
        want = "(H, W, 3) BGR" + (" or (H, W) grey" if allow_grey else "")
        raise ValueError(
            f"expected a uint8 image of shape {want}, got {what}; "
            "decode frames with cv2.imdecode(..., cv2.IMREAD_COLOR)"
        )
    assert isinstance(image, np.ndarray)
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"image too small for face detection: {image.shape[:2]}")
    return image


def _downscale(image: NDArray, max_side: int) -> tuple[NDArray, float]:
    """Shrink so the longer side is at most ``max_side``; returns the image and its scale."""
    h, w = image.shape[:2]
    s = min(1.0, max_side / max(h, w))
    if s >= 1.0:
        return image, 1.0
    size = (max(1, round(w * s)), max(1, round(h * s)))
    k = int(1.0 / (2.0 * s))
    if k >= 2:  # large frames: subsample first, then average the last factor of about 2-4
        image = image[::k, ::k]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), size[0] / w


# -- geometry -----------------------------------------------------------------------------------


def landmark_box(points: NDArray, source: str = "truth") -> Box:
    """Ground-truth face box of an iBUG-68 or IMM-58 markup.

    The axis-aligned box of all points: for both markups that is brow top to chin and jaw side
    to jaw side (iBUG's jaw 0-16 starts at the ear, level with the eyes; IMM's jaw 0-12 starts
    a little lower, so IMM boxes are a few per cent narrower). Points must be 0-based pixels:
    subtract 1 from 300-W style (HELEN, menpo, 300-VW) ``.pts`` files first.

    Parameters
    ----------
    points : ndarray of shape (N, 2)
        ``(x, y)`` pixels, ``N >= 2``.
    source : str
        Stored in the box.

    Returns
    -------
    Box
        Angle 0, score 1.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"points must be a finite (N, 2) array with N >= 2, got {p.shape}")
    lo, hi = p.min(axis=0), p.max(axis=0)
    c, s = (lo + hi) / 2.0, hi - lo
    return Box(float(c[0]), float(c[1]), float(s[0]), float(s[1]), 0.0, 1.0, source)


def box_iou(a: Box, b: Box) -> float:
    """Intersection over union of the axis-aligned boxes (angles ignored)."""
    ax0, ay0 = a.x - a.width / 2, a.y - a.height / 2
    bx0, by0 = b.x - b.width / 2, b.y - b.height / 2
    iw = min(ax0 + a.width, bx0 + b.width) - max(ax0, bx0)
    ih = min(ay0 + a.height, by0 + b.height) - max(ay0, by0)
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = a.width * a.height + b.width * b.height - inter
    return float(inter / union) if union > 0 else 0.0


def _wrap_half_pi(a: float) -> float:
    """Wrap an axis angle to ``[-pi/2, pi/2)``."""
    return (a + math.pi / 2) % math.pi - math.pi / 2


def blob_ellipse(mask: NDArray) -> tuple[float, float, float, float, float] | None:
    """Centre, axis standard deviations and face angle of a binary blob from its moments.

    The longer axis is taken as the face's vertical unless that would tilt the face by more
    than 45 degrees, in which case the shorter one is (faces are rarely tilted further, and a
    blob wider than tall is a face with neck or hair cut off).

    Parameters
    ----------
    mask : ndarray of shape (H, W), uint8 or bool
        Non-zero on the blob.

    Returns
    -------
    (cx, cy, sd_vertical, sd_horizontal, angle) or None
        Pixels and radians; ``angle`` is the in-plane rotation of the face's vertical axis
        from the image's (positive = clockwise as seen, the :class:`Box` convention).
        ``None`` for an empty mask.
    """
    m = cv2.moments(np.asarray(mask, dtype=np.uint8), binaryImage=True)
    if m["m00"] <= 0:
        return None
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    a, b, c = m["mu20"] / m["m00"], m["mu11"] / m["m00"], m["mu02"] / m["m00"]
    root = math.sqrt(max(0.0, ((a - c) / 2) ** 2 + b * b))
    lam1, lam2 = (a + c) / 2 + root, max(0.0, (a + c) / 2 - root)
    theta_major = 0.5 * math.atan2(2 * b, a - c)  # from +x towards +y (down)
    angle = _wrap_half_pi(theta_major - math.pi / 2)
    sd_v, sd_h = math.sqrt(lam1), math.sqrt(lam2)
    if abs(angle) > math.pi / 4:
        angle = _wrap_half_pi(theta_major)  # the minor axis (theta + pi/2) is vertical
        sd_v, sd_h = sd_h, sd_v
    return cx, cy, sd_v, sd_h, angle


def blob_box(
    mask: NDArray,
    gain: NDArray | tuple[float, float, float] = (1.0, 1.0, 0.0),
    score: float = 1.0,
    source: str = "skin",
) -> Box | None:
    """Face box of a binary blob from its image moments.

    A uniform ellipse with semi-axes ``a`` and ``b`` has axis standard deviations ``a/2`` and
    ``b/2``, so the box is ``4 sd`` per axis times the calibration gain.

    Parameters
    ----------
    mask : ndarray of shape (H, W), uint8 or bool
    gain : array_like of shape (3,)
        ``(width gain, height gain, centre shift in vertical sd)`` (see ``SkinModel.box_gain``).
    score : float
    source : str

    Returns
    -------
    Box or None
        ``None`` for an empty mask.
    """
    e = blob_ellipse(mask)
    if e is None:
        return None
    cx, cy, sd_v, sd_h, angle = e
    gw, gh, shift = (float(v) for v in gain)
    # The face's "down" direction for angle phi (clockwise as seen, y down) is (-sin, cos).
    cx -= shift * sd_v * math.sin(angle)
    cy += shift * sd_v * math.cos(angle)
    return Box(cx, cy, 4.0 * sd_h * gw, 4.0 * sd_v * gh, angle, float(score), source)


def _scale_box(box: Box, s: float) -> Box:
    """Bring a box measured on an image scaled by ``s`` back to full resolution."""
    return Box(
        (box.x + 0.5) / s - 0.5,
        (box.y + 0.5) / s - 0.5,
        box.width / s,
        box.height / s,
        box.angle,
        box.score,
        box.source,
    )


# -- skin colour --------------------------------------------------------------------------------


def skin_mask(
    image_bgr: NDArray[np.uint8], skin_model: SkinModel, options: DetectorOptions | None = None
) -> tuple[NDArray[np.uint8], float]:
    """Binary skin map of a frame at working resolution.

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3), uint8
    skin_model : SkinModel
    options : DetectorOptions, optional

    Returns
    -------
    mask : ndarray of shape (h, w), uint8
        1 on skin, at the working scale.
    scale : float
        ``w / W``: working pixels per frame pixel.
    """
    opt = _DEFAULT_OPTIONS if options is None else options
    small, s = _downscale(_check_bgr(image_bgr), opt.work_max_side)
    lr: NDArray = skin_model.log_ratio_image(small)
    if opt.skin_blur_sigma > 0:
        lr = cv2.GaussianBlur(lr, (0, 0), opt.skin_blur_sigma)
    mask = (lr > opt.skin_threshold).astype(np.uint8)
    return mask, s


def _blobs_of(
    mask: NDArray[np.uint8], n_max: int, min_area: float, gain: NDArray, source: str
) -> list[Box]:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return []
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas)[:n_max]
    total = float(mask.shape[0] * mask.shape[1])
    out = []
    for i in order:
        if areas[i] < min_area:
            break
        k = int(i) + 1
        x, y, w, h = (int(v) for v in stats[k, :4])
        sub = (labels[y : y + h, x : x + w] == k).astype(np.uint8)
        b = blob_box(sub, gain, score=float(areas[i]) / total, source=source)
        if b is not None:
            out.append(Box(b.x + x, b.y + y, b.width, b.height, b.angle, b.score, b.source))
    return out


def skin_blobs(
    image_bgr: NDArray[np.uint8],
    skin_model: SkinModel,
    options: DetectorOptions | None = None,
    n_max: int = 1,
) -> list[Box]:
    """Boxes of the largest skin blobs, largest first, in frame pixels.

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3), uint8
    skin_model : SkinModel
    options : DetectorOptions, optional
    n_max : int
        Most blobs returned.

    Returns
    -------
    list of Box
        ``source="skin"``, ``score`` = blob area as a fraction of the image.
    """
    opt = _DEFAULT_OPTIONS if options is None else options
    mask, s = skin_mask(image_bgr, skin_model, opt)
    boxes = _blobs_of(mask, n_max, opt.min_blob_frac * mask.size, skin_model.box_gain, "skin")
    return [_scale_box(b, s) for b in boxes]


def detect_skin(
    image_bgr: NDArray[np.uint8], skin_model: SkinModel, options: DetectorOptions | None = None
) -> Box | None:
    """Find the largest skin blob as an oriented face box (the paper's colour start).

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3), uint8
    skin_model : SkinModel
    options : DetectorOptions, optional

    Returns
    -------
    Box or None
        ``None`` when no blob is large enough.
    """
    boxes = skin_blobs(image_bgr, skin_model, options, n_max=1)
    return boxes[0] if boxes else None


# -- Haar cascade -------------------------------------------------------------------------------


@functools.cache
def _cascade(name: str = _CASCADE_FILE) -> cv2.CascadeClassifier:
    """Load the cascade classifier once per process (read-only after loading)."""
    path = Path(cv2.data.haarcascades) / name  # type: ignore[attr-defined]
    clf = cv2.CascadeClassifier(str(path))
    if clf.empty():
        raise RuntimeError(f"could not load the Haar cascade {path}")
    return clf


def _xywh(r: NDArray) -> tuple[float, float, float, float]:
    return float(r[0]), float(r[1]), float(r[2]), float(r[3])


def _cascade_to_landmark(x: float, y: float, w: float, h: float, score: float) -> Box:
    gw, gh, dx, dy = CASCADE_BOX_GAIN
    return Box(x + w / 2 + dx * w, y + h / 2 + dy * w, w * gw, h * gh, 0.0, score, "cascade")


def detect_cascade(
    image_bgr: NDArray[np.uint8], options: DetectorOptions | None = None
) -> list[Box]:
    """Frontal faces found by OpenCV's Haar cascade, best first.

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3) or (H, W), uint8
    options : DetectorOptions, optional

    Returns
    -------
    list of Box
        ``source="cascade"``, angle 0, ``score`` = the cascade's level weight (at least
        ``cascade_min_weight``); boxes mapped
        to the landmark-box convention with :data:`CASCADE_BOX_GAIN`.
    """
    opt = _DEFAULT_OPTIONS if options is None else options
    image = _check_bgr(image_bgr, allow_grey=True)
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    small, s = _downscale(grey, opt.cascade_max_side)
    return sorted(_run_cascade(small, s, 0.0, 0.0, opt), key=lambda b: -b.score)


def _run_cascade(grey: NDArray, s: float, x0: float, y0: float,
                 opt: DetectorOptions) -> list[Box]:
    """Cascade on a grey image that is frame region ``(x0, y0, ...)`` scaled by ``s``."""
    if opt.cascade_contrast == "local":
        norm = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(grey)
    else:
        norm = cv2.equalizeHist(grey)
    rects, _, weights = _cascade().detectMultiScale3(
        norm,
        scaleFactor=opt.cascade_scale_factor,
        minNeighbors=opt.cascade_min_neighbors,
        minSize=(opt.cascade_min_size, opt.cascade_min_size),
        outputRejectLevels=True,
    )
    out = []
    for r, wt in zip(np.asarray(rects).reshape(-1, 4), np.asarray(weights).ravel(), strict=True):
        if wt >= opt.cascade_min_weight:
            b = _scale_box(_cascade_to_landmark(*_xywh(r), float(wt)), s)
            out.append(Box(b.x + x0, b.y + y0, b.width, b.height, 0.0, b.score, "cascade"))
    return out


def detect_cascade_near(
    image_bgr: NDArray[np.uint8], boxes: list[Box], options: DetectorOptions | None = None
) -> list[Box]:
    """Run the cascade only in square regions around given boxes (e.g. skin blobs).

    Each region is ``roi_scale`` times ``max(width, 0.75 height)`` of the box, centred on it
    (a skin blob's height often includes the neck), resampled so
    its side is ``roi_side`` pixels: faces from about ``24 / roi_side`` of the region up to
    the whole region are found, at a fraction of a full-frame pass.

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3) or (H, W), uint8
    boxes : list of Box
        Frame pixels.
    options : DetectorOptions, optional

    Returns
    -------
    list of Box
        Best first, duplicates across regions (IoU >= 0.5) merged to the higher score.
    """
    opt = _DEFAULT_OPTIONS if options is None else options
    image = _check_bgr(image_bgr, allow_grey=True)
    h, w = image.shape[:2]
    found: list[Box] = []
    for b in boxes:
        # A skin blob's height often includes the neck: trust it up to 4/3 of the width.
        side = opt.roi_scale * max(b.width, 0.75 * b.height)
        x0, y0 = int(max(0, b.x - side / 2)), int(max(0, b.y - side / 2))
        x1, y1 = int(min(w, b.x + side / 2 + 1)), int(min(h, b.y + side / 2 + 1))
        if x1 - x0 < 24 or y1 - y0 < 24:
            continue
        crop = image[y0:y1, x0:x1]
        grey = crop if crop.ndim == 2 else cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
        s = opt.roi_side / max(x1 - x0, y1 - y0)
        size = (max(24, round((x1 - x0) * s)), max(24, round((y1 - y0) * s)))
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        small = cv2.resize(grey, size, interpolation=interp)
        found += _run_cascade(small, size[0] / (x1 - x0), float(x0), float(y0), opt)
    out: list[Box] = []
    for c in sorted(found, key=lambda b: -b.score):
        if all(box_iou(c, o) < 0.5 for o in out):
            out.append(c)
    return out


# -- building the skin detector ----------------------------------------------------------------


def fit_skin_box_gain(
    skin_model: SkinModel,
    images: list[NDArray],
    truths: list[Box],
    options: DetectorOptions | None = None,
    min_iou: float = 0.2,
) -> NDArray[np.float64]:
    """Calibrate the blob → face-box mapping on annotated images.

    For every image whose uncalibrated largest blob overlaps the true box (IoU >= ``min_iou``),
    the ratios true width / (4 sd_h), true height / (4 sd_v) and the centre offset along the
    face's vertical (in sd_v) are collected; the medians are the gain.

    Parameters
    ----------
    skin_model : SkinModel
    images : list of ndarray of shape (H, W, 3), uint8
    truths : list of Box
        :func:`landmark_box` of each image.
    options : DetectorOptions, optional
    min_iou : float

    Returns
    -------
    ndarray of shape (3,), float64
        ``(width gain, height gain, centre shift)``; ``(1, 1, 0)`` if nothing overlapped.
    """
    raw = skin_model.with_box_gain(np.array([1.0, 1.0, 0.0]))
    rows = []
    for img, t in zip(images, truths, strict=True):
        b = detect_skin(img, raw, options)
        if b is None or box_iou(b, t) < min_iou:
            continue
        sd_h, sd_v = b.width / 4.0, b.height / 4.0
        # Offset of the true centre along the face's down direction (-sin, cos).
        off = (t.x - b.x) * -math.sin(b.angle) + (t.y - b.y) * math.cos(b.angle)
        rows.append((t.width / (4 * sd_h), t.height / (4 * sd_v), off / sd_v))
    if not rows:
        return np.array([1.0, 1.0, 0.0])
    return np.median(np.array(rows), axis=0)


def load_skin_model(
    space: ColourSpace | str = ColourSpace.CBCR,
    *,
    path: Path | None = None,
    seed: int = 0,
    refit: bool = False,
    n_calibration: int = 200,
) -> SkinModel:
    """Load the calibrated skin model for ``space`` from the model directory, or build it.

    Building (a few seconds on 2 cores): UCI + HELEN-train skin statistics
    (:func:`service.core.skin.skin_training_pixels`), EM fits of both mixtures, the table,
    and the blob → box calibration (:func:`fit_skin_box_gain`) on ``n_calibration`` other
    HELEN-train crops. The result is saved as ``.npz`` under
    :func:`service.settings.model_dir` (git-ignored).

    Parameters
    ----------
    space : ColourSpace or str
    path : Path, optional
        Defaults to :func:`service.core.skin.default_model_path`.
    seed : int
        Seed of the ``np.random.Generator`` for sampling and EM.
    refit : bool
        Rebuild even if the file exists.
    n_calibration : int
        HELEN-train crops used for the box calibration.

    Returns
    -------
    SkinModel
    """
    path = _skin.default_model_path(space) if path is None else Path(path)
    if path.exists() and not refit:
        return SkinModel.load(path)
    rng = np.random.default_rng(seed)
    skin_px, nonskin_px = _skin.skin_training_pixels(rng)
    model = SkinModel.fit(skin_px, nonskin_px, rng, space=space)
    files = _skin.face_crop_files(subset="helen_train")
    pick = rng.choice(len(files), min(n_calibration, len(files)), replace=False)
    images, truths = [], []
    for i in sorted(pick):
        img = cv2.imread(str(files[i]), cv2.IMREAD_COLOR)
        if img is not None:
            images.append(img)
            truths.append(landmark_box(load_pts(files[i].with_suffix(".pts"), one_based=False)))
    model = model.with_box_gain(fit_skin_box_gain(model, images, truths))
    model.save(path)
    return model


# -- per-session finder -------------------------------------------------------------------------


@dataclass
class _MotionState:
    grey: NDArray  # (h, w) uint8 blurred grey of the last frame, working scale
    last_moved_ms: NDArray[np.float64]  # (h, w) timestamp each pixel last changed; -inf never
    timestamp_ms: int
    last_full_cascade_ms: int | None = None


@dataclass
class FaceFinder:
    """Per-session face candidates from skin colour, the cascade and motion.

    Holds the previous frame (for frame differencing) and, per working pixel, when it last
    changed. Not shared between sessions; the skin model it holds is.

    Parameters
    ----------
    skin_model : SkinModel
    options : DetectorOptions, optional
    """

    skin_model: SkinModel
    options: DetectorOptions = field(default_factory=DetectorOptions)
    _state: _MotionState | None = field(default=None, init=False, repr=False)

    def reset(self) -> None:
        """Forget the previous frame (e.g. after a cut or a resolution change)."""
        self._state = None

    def _motion(self, image: NDArray[np.uint8], timestamp_ms: int) -> NDArray[np.bool_]:
        """Update the motion history; returns the recently-moved map at working scale."""
        small, _ = _downscale(image, self.options.work_max_side)
        grey = cv2.GaussianBlur(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), (5, 5), 0)
        st = self._state
        if st is None or st.grey.shape != grey.shape:
            st = _MotionState(grey, np.full(grey.shape, -np.inf), timestamp_ms)
        else:
            moved = cv2.absdiff(grey, st.grey) > self.options.motion_threshold
            st.last_moved_ms[moved] = timestamp_ms
            st.grey = grey
            st.timestamp_ms = timestamp_ms
        self._state = st
        return (timestamp_ms - st.last_moved_ms) <= self.options.motion_memory_ms

    def candidates(self, image_bgr: NDArray[np.uint8], timestamp_ms: int) -> list[Box]:
        """Face candidates of one frame, best first.

        A skin blob confirmed by a cascade box (IoU >= ``confirm_iou``; the highest-weight
        such box) gives one ``"combined"`` candidate (the cascade's box with the blob's
        in-plane angle). Cascade
        boxes without a blob are ``"cascade"`` candidates. An unconfirmed skin blob is kept
        (``"skin"``) only if at least ``min_motion_frac`` of the pixels in its box changed within
        ``motion_memory_ms``; the largest blob of moving skin pixels is a ``"motion"``
        candidate unless it duplicates one already listed (IoU >= 0.5). Order: combined,
        cascade, skin, motion; by score within a source. The cascade scans the whole frame
        on the first call and then every ``full_cascade_every_ms``; in between it runs only
        around the largest skin blob and the moving-skin blob (a face the colour misses is
        found at the next full pass).

        Parameters
        ----------
        image_bgr : ndarray of shape (H, W, 3), uint8
        timestamp_ms : int
            Must not be earlier than the previous call's.

        Returns
        -------
        list of Box
            Possibly empty. Motion needs two frames: on the first frame only cascade-backed
            candidates are returned.

        Raises
        ------
        ValueError
            Bad image, or a timestamp that goes backwards.
        """
        image = _check_bgr(image_bgr)
        timestamp_ms = int(timestamp_ms)
        if self._state is not None and timestamp_ms < self._state.timestamp_ms:
            raise ValueError(
                f"timestamp_ms went backwards: {timestamp_ms} < {self._state.timestamp_ms}; "
                "call reset() for a new stream"
            )
        first = self._state is None
        opt = self.options
        moving = self._motion(image, timestamp_ms)
        mask, s = skin_mask(image, self.skin_model, opt)
        if moving.shape != mask.shape:  # same downscale rule; guard anyway
            moving = cv2.resize(
                moving.astype(np.uint8), mask.shape[::-1], interpolation=cv2.INTER_NEAREST
            ).astype(bool)
        min_area = opt.min_blob_frac * mask.size
        gain = self.skin_model.box_gain
        blobs = _blobs_of(mask, opt.max_skin_blobs, min_area, gain, "skin")
        motion_blob: Box | None = None
        if not first:
            moving_skin = (mask.astype(bool) & moving).astype(np.uint8)
            mb = _blobs_of(moving_skin, 1, min_area, gain, "motion")
            motion_blob = _scale_box(mb[0], s) if mb else None
        st = self._state
        assert st is not None
        if (st.last_full_cascade_ms is None or opt.full_cascade_every_ms == 0
                or timestamp_ms - st.last_full_cascade_ms >= opt.full_cascade_every_ms):
            cascade = detect_cascade(image, opt)
            st.last_full_cascade_ms = timestamp_ms
        else:
            # Regions around the largest skin blob and the moving-skin blob (one if they
            # overlap); the other blobs wait for the next full pass.
            near = [_scale_box(b, s) for b in blobs[:1]]
            if motion_blob is not None and all(box_iou(motion_blob, o) < 0.5 for o in near):
                near.append(motion_blob)
            cascade = detect_cascade_near(image, near, opt)

        combined: list[Box] = []
        skin: list[Box] = []
        used = [False] * len(cascade)
        for b in blobs:
            full = _scale_box(b, s)
            # Of the cascade boxes that overlap the blob enough, the most face-like one (by
            # level weight) confirms it; the overlap only has to pass the threshold.
            hits = [j for j, c in enumerate(cascade) if box_iou(full, c) >= opt.confirm_iou]
            if hits:
                free = [j for j in hits if not used[j]]
                if free:
                    j = max(free, key=lambda k: cascade[k].score)
                    used[j] = True
                    c = cascade[j]
                    combined.append(
                        Box(c.x, c.y, c.width, c.height, full.angle, c.score, "combined")
                    )
                continue
            if first:
                continue
            frac = _moving_fraction(moving, b)
            if frac >= opt.min_motion_frac:
                skin.append(Box(full.x, full.y, full.width, full.height, full.angle, frac, "skin"))
        lone = [c for c, u in zip(cascade, used, strict=True) if not u]
        def by_score(boxes: list[Box]) -> list[Box]:
            return sorted(boxes, key=lambda b: -b.score)

        out = by_score(combined) + lone + by_score(skin)
        if motion_blob is not None and all(box_iou(motion_blob, o) < 0.5 for o in out):
            out.append(motion_blob)
        return out


def _moving_fraction(moving: NDArray[np.bool_], b: Box) -> float:
    """Fraction of recently moved pixels inside a (working-scale) box."""
    h, w = moving.shape
    x0, x1 = max(0, int(b.x - b.width / 2)), min(w, int(math.ceil(b.x + b.width / 2)))
    y0, y1 = max(0, int(b.y - b.height / 2)), min(h, int(math.ceil(b.y + b.height / 2)))
    if x1 <= x0 or y1 <= y0:
        return 0.0
    return float(moving[y0:y1, x0:x1].mean())


def detect_cascade_rotated(
    image_bgr: NDArray[np.uint8],
    angles_deg: tuple[float, ...] = (-25.0, 25.0),
    options: DetectorOptions | None = None,
) -> list[Box]:
    """The Haar cascade on copies of the image rotated by ``angles_deg``, best first.

    For faces tilted beyond what the upright cascade accepts (about ±15°). A face found in
    the copy rotated counter-clockwise by ``a`` degrees is tilted clockwise by ``a``: its box
    is mapped back to the original image with ``angle = radians(a)``.

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3) or (H, W), uint8
    angles_deg : tuple of float
        Counter-clockwise rotations to try.
    options : DetectorOptions, optional
    """
    image = _check_bgr(image_bgr, allow_grey=True)
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    out: list[Box] = []
    for a in angles_deg:
        m = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), a, 1.0)
        rotated = cv2.warpAffine(grey, m, (w, h), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
        inv = cv2.invertAffineTransform(m)
        for b in detect_cascade(rotated, options):
            x, y = inv @ np.array([b.x, b.y, 1.0])
            out.append(Box(float(x), float(y), b.width, b.height, float(np.radians(a)),
                           b.score, "cascade"))
    return sorted(out, key=lambda b: -b.score)
