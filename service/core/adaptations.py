"""Training adaptations: CANDIDE-3 fitted to every annotated face, and normalised crops.

``fit_dataset`` fits each annotated image (robust least squares, see ``fitting``) and
rejects bad fits with a logged reason. ``make_crops`` cuts each accepted face out of its
image at a chosen resolution (pixels per model unit) so training sees faces as small as
the webcam clips, and adds the mirrored face.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .annotations import Annotated, iter_dataset, markup_targets
from .candide import load_wfm
from .face import N_POSE, N_SU, SU, FaceGeometry
from .fitting import FitOptions, fit_landmarks

__all__ = [
    "Adaptation",
    "Crop",
    "fit_dataset",
    "make_crops",
    "mirror_permutation",
    "mirror_theta",
    "degrade",
    "IBUG68_MIRROR",
    "MAX_FIT_RESIDUAL",
]

log = logging.getLogger(__name__)

#: Fits whose weighted RMS point residual exceeds this fraction of the IOD are rejected
#: (179 of 2,567 faces, most just over it, median 0.089; many are the rare ones, a quarter
#: of the wide-open mouths and the strongest yaws). Measured at 0.11 (20 rejected): held-out
#: stills' failures and open mouths better, the typical closed-mouth face and the synthetic
#: video worse (BENCHMARKS.md, issue 10 session 9), so it stays.
MAX_FIT_RESIDUAL = 0.08
#: Faces smaller than this inter-ocular distance (pixels) are rejected.
MIN_IOD = 18.0
#: Index of the shape unit "Eyes vertical difference" (antisymmetric under mirroring).
SU_EYES_VERTICAL_DIFFERENCE = 12


@dataclass(frozen=True)
class Adaptation:
    """One accepted fit of CANDIDE-3 to an annotated image (image pixel coordinates)."""

    ann: Annotated
    theta: NDArray[np.float64]
    residual: float


@dataclass(frozen=True)
class Crop:
    """A face cut out and rescaled for training.

    Attributes
    ----------
    image : ndarray of shape (H, W, 3), uint8
        BGR crop.
    theta : ndarray of shape (27,), float64
        The fit in crop pixels.
    targets : ndarray of shape (K, 2), float64
        Annotated landmark targets in crop pixels (for evaluation against the markup).
    target_vertices : ndarray of shape (K,), int64
    iod : float
        Annotated inter-ocular distance in crop pixels.
    person : str
    mirrored : bool
    """

    image: NDArray[np.uint8]
    theta: NDArray[np.float64]
    targets: NDArray[np.float64]
    target_vertices: NDArray[np.int64]
    target_weights: NDArray[np.float64]
    iod: float
    person: str
    mirrored: bool
    points: NDArray[np.float64] | None = None  # the whole markup, crop pixels (iBUG-68 only)


#: iBUG-68 point of the mirrored face: point ``i`` of the flipped image is ``IBUG68_MIRROR[i]``.
IBUG68_MIRROR = np.array(
    list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30, 35, 34, 33, 32, 31]
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]
    + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]
    + [64, 63, 62, 61, 60, 67, 66, 65], dtype=np.int64)


def _fit_one(
    args: tuple[Annotated, str, float, float],
) -> tuple[NDArray[np.float64] | None, float, str]:
    ann, wfm_path, depth_scale, max_residual = args
    geom = _geometry(wfm_path, depth_scale)
    if ann.iod < MIN_IOD:
        return None, float("nan"), f"face too small (IOD {ann.iod:.1f} px)"
    t, v, w = markup_targets(ann)
    fit = fit_landmarks(geom, t, v, w, ann.iod, FitOptions())
    if not np.all(np.isfinite(fit.theta)):
        return None, float("nan"), "fit diverged"
    if fit.residual > max_residual:
        return None, fit.residual, f"residual {fit.residual:.3f} > {max_residual}"
    return fit.theta, fit.residual, ""


_GEOM_CACHE: dict[tuple[str, float], FaceGeometry] = {}


def _geometry(wfm_path: str, depth_scale: float = 1.0) -> FaceGeometry:
    key = (wfm_path, float(depth_scale))
    if key not in _GEOM_CACHE:
        g = FaceGeometry.from_wireframe(load_wfm(wfm_path))
        _GEOM_CACHE[key] = g if depth_scale == 1.0 else g.depth_scaled(depth_scale)
    return _GEOM_CACHE[key]


def fit_dataset(
    data_dir: Path,
    wfm_path: Path,
    *,
    n_workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    anns: Sequence[Annotated] | None = None,
    depth_scale: float = 1.0,
    max_residual: float | None = None,
) -> tuple[list[Adaptation], list[tuple[Annotated, str]]]:
    """Fit CANDIDE-3 (its depth times ``depth_scale``) to every annotated face.

    A fit whose residual is over ``max_residual`` (default :data:`MAX_FIT_RESIDUAL`) is
    rejected.

    Returns
    -------
    accepted : list of Adaptation
    rejected : list of (Annotated, reason)
    """
    items = list(iter_dataset(data_dir)) if anns is None else list(anns)
    accepted: list[Adaptation] = []
    rejected: list[tuple[Annotated, str]] = []
    limit = MAX_FIT_RESIDUAL if max_residual is None else float(max_residual)
    args = [(a, str(wfm_path), float(depth_scale), limit) for a in items]
    if n_workers > 1:
        with ProcessPoolExecutor(n_workers) as ex:
            results = ex.map(_fit_one, args, chunksize=16)
            for k, (a, res) in enumerate(zip(items, results, strict=True)):
                _collect(a, res, accepted, rejected)
                if progress:
                    progress(k + 1, len(items))
    else:
        for k, a in enumerate(items):
            _collect(a, _fit_one((a, str(wfm_path), float(depth_scale), limit)), accepted,
                     rejected)
            if progress:
                progress(k + 1, len(items))
    for a, why in rejected:
        log.info("rejected %s: %s", a.image_path.name, why)
    return accepted, rejected


def _collect(a: Annotated, res: tuple, accepted: list, rejected: list) -> None:
    theta, resid, why = res
    if theta is None:
        rejected.append((a, why))
    else:
        accepted.append(Adaptation(a, theta, resid))


def mirror_permutation(geom: FaceGeometry) -> NDArray[np.int64]:
    """Vertex ``i`` of the mirrored face is vertex ``perm[i]`` of the original, x negated.

    Matched on positions *and* unit displacements: CANDIDE-3's inner-lip vertices coincide
    in the neutral shape and are told apart only by how the units move them.
    """
    flip = np.array([-1.0, 1.0, 1.0])
    su_sign = np.ones(geom.shape_basis.shape[2])
    su_sign[SU_EYES_VERTICAL_DIFFERENCE] = -1.0

    def signature(mirrored: bool) -> NDArray[np.float64]:
        f = flip if mirrored else np.ones(3)
        sb = geom.shape_basis * (su_sign if mirrored else 1.0)
        parts = [
            geom.mean * f,
            (sb * f[None, :, None]).reshape(geom.n_vertices, -1),
            (geom.au_basis * f[None, :, None]).reshape(geom.n_vertices, -1),
        ]
        return np.concatenate(parts, axis=1)

    a, b = signature(False), signature(True)
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return np.argmin(d, axis=1).astype(np.int64)


def mirror_theta(theta: NDArray[np.float64], width: int) -> NDArray[np.float64]:
    """Parameters of the horizontally flipped image (``x -> width - 1 - x``)."""
    th = theta.copy()
    th[1] = -theta[1]
    th[2] = -theta[2]
    th[3] = width - 1 - theta[3]
    th[N_POSE + SU_EYES_VERTICAL_DIFFERENCE] = -theta[N_POSE + SU_EYES_VERTICAL_DIFFERENCE]
    return th


def make_crops(
    adaptations: Sequence[Adaptation],
    *,
    rng: np.random.Generator,
    scale_range: tuple[float, float] = (28.0, 60.0),
    margin: float = 2.2,
    mirror_perm: NDArray[np.int64] | None = None,
) -> list[Crop]:
    """Cut each adaptation's face out at a random resolution (pixels per model unit).

    Parameters
    ----------
    adaptations : sequence of Adaptation
    rng : numpy.random.Generator
    scale_range : (float, float)
        Range of the crop's pixels per CANDIDE unit (the clips show 30-60).
    margin : float
        Half-size of the crop in model units.
    mirror_perm : ndarray of shape (N,), int64, optional
        Vertex mirror permutation (:func:`mirror_permutation`); when given, the
        horizontally flipped crop is added too.
    """
    crops: list[Crop] = []
    for ad in adaptations:
        img = cv2.imread(str(ad.ann.image_path), cv2.IMREAD_COLOR)
        if img is None:
            log.warning("cannot read %s", ad.ann.image_path)
            continue
        th = ad.theta
        s_target = float(rng.uniform(*scale_range))
        k = min(1.0, s_target / th[5])
        half = margin * th[5]
        x0 = int(max(0, np.floor(th[3] - half)))
        y0 = int(max(0, np.floor(th[4] - half)))
        x1 = int(min(img.shape[1], np.ceil(th[3] + half)))
        y1 = int(min(img.shape[0], np.ceil(th[4] + half)))
        roi = img[y0:y1, x0:x1]
        if k < 1.0:
            w = max(8, round(roi.shape[1] * k))
            h = max(8, round(roi.shape[0] * k))
            roi = cv2.resize(roi, (w, h), interpolation=cv2.INTER_AREA)
            kx, ky = w / (x1 - x0), h / (y1 - y0)
        else:
            kx = ky = 1.0
        th_c = th.copy()
        th_c[3] = (th[3] - x0 + 0.5) * kx - 0.5
        th_c[4] = (th[4] - y0 + 0.5) * ky - 0.5
        th_c[5] = th[5] * (kx + ky) / 2
        t, v, wts = markup_targets(ad.ann)
        t_c = np.stack([(t[:, 0] - x0 + 0.5) * kx - 0.5, (t[:, 1] - y0 + 0.5) * ky - 0.5], 1)
        iod = ad.ann.iod * (kx + ky) / 2
        roi = np.ascontiguousarray(roi)
        pts = None
        if ad.ann.points.shape[0] == 68:
            q = ad.ann.points
            pts = np.stack([(q[:, 0] - x0 + 0.5) * kx - 0.5, (q[:, 1] - y0 + 0.5) * ky - 0.5], 1)
        crops.append(Crop(roi, th_c, t_c, v, wts, iod, ad.ann.person, False, pts))
        if mirror_perm is not None:
            wdt = roi.shape[1]
            flipped = np.ascontiguousarray(roi[:, ::-1])
            t_m = t_c.copy()
            t_m[:, 0] = wdt - 1 - t_c[:, 0]
            p_m = None
            if pts is not None:
                p_m = pts[IBUG68_MIRROR].copy()
                p_m[:, 0] = wdt - 1 - p_m[:, 0]
            crops.append(
                Crop(
                    flipped,
                    mirror_theta(th_c, wdt),
                    t_m,
                    mirror_perm[v],
                    wts,
                    iod,
                    ad.ann.person,
                    True,
                    p_m,
                )
            )
    return crops


def degrade(image: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
    """The image as a video-phone camera might deliver it (a random degradation).

    One or two of: defocus or motion blur, low light (gain, gamma, sensor noise), JPEG
    compression.
    """
    out = image
    kinds = rng.choice(4, size=int(rng.integers(1, 3)), replace=False)
    for kind in sorted(kinds):
        if kind == 0:  # defocus
            out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.6, 1.6)))
        elif kind == 1:  # motion blur, a short line kernel at a random angle
            n = int(rng.integers(3, 8))
            ker = np.zeros((n, n), np.float32)
            ker[n // 2, :] = 1.0 / n
            rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.uniform(0, 180)),
                                          1.0)
            ker = cv2.warpAffine(ker, rot, (n, n))
            ker /= max(float(ker.sum()), 1e-6)
            out = cv2.filter2D(out, -1, ker)
        elif kind == 2:  # low light: dark, flat, noisy
            f = out.astype(np.float32) / 255.0
            f = np.power(f, float(rng.uniform(0.8, 1.5))) * float(rng.uniform(0.25, 0.7))
            f = f * 255.0 + rng.normal(0, rng.uniform(2.0, 7.0), f.shape).astype(np.float32)
            out = np.clip(f, 0, 255).astype(np.uint8)
        else:  # JPEG artefacts
            q = int(rng.integers(15, 60))
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
            if ok:
                out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(out)


def mean_shape(adaptations: Sequence[Adaptation]) -> NDArray[np.float64]:
    """Population-mean shape units ``(14,)`` of the adaptations."""
    if not adaptations:
        return np.zeros(N_SU)
    return np.mean([a.theta[SU] for a in adaptations], axis=0)
