"""Learnt descent on gradient-orientation features (the default tracking mode).

The paper's training idea — perturb the fitted parameters of training adaptations and learn
a linear map from what the image looks like to the parameter update — applied to
SIFT/HOG-like descriptors at projected CANDIDE-3 vertices, in a cascade of ridge
regressions (supervised descent, Xiong & De la Torre 2013). Each stage is trained on the
residual perturbations the previous stages leave.

Updates are expressed in a pose-normalised parameter space (``to_norm_delta``), so the
regression does not depend on where the face is, how large or how rolled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

from .face import AU, N_POSE, SU, FaceGeometry, projection_rows
from .features import (
    FrameSpec,
    face_frame,
    face_frame_scaled,
    interpolate_point,
    normalise_rows,
    orientation_maps,
    sample_descriptors,
)

__all__ = [
    "SdmStage",
    "SdmOptions",
    "to_norm_delta",
    "apply_norm_delta",
    "perturb_start",
    "training_start",
    "extract",
    "fit_ridge",
    "cascade_step",
    "run_cascade",
    "run_cascade_reference",
]


@dataclass(frozen=True)
class SdmOptions:
    """Training options of the descent cascade."""

    n_stages: int = 4
    n_perturb: int = 6
    ridge_alphas: tuple[float, ...] = (0.3, 1.0, 3.0, 10.0, 30.0)
    track_fraction: float = 0.5  # share of small, frame-to-frame perturbations
    calibrated_fraction: float = 0.5  # share of starts with the person's true shape units
    #: per stage, how far apart its descriptor's cells are, in cells (``dilation`` of
    #: :func:`features.sample_descriptors`); stages past the tuple's end use 1
    stage_dilations: tuple[int, ...] = ()
    reframe: bool = False  # recompute the frame at every stage (slower, see BENCHMARKS)
    track_spread: float = 1.0  # the tracking starts' motion, times its default spread

    def __post_init__(self) -> None:
        if self.n_stages < 1 or self.n_perturb < 1:
            raise ValueError("SdmOptions: n_stages and n_perturb must be >= 1")
        if any(int(d) != d or d < 1 for d in self.stage_dilations):
            raise ValueError("SdmOptions: stage_dilations must be whole numbers >= 1")

    def dilation(self, stage: int) -> int:
        """The descriptor dilation of stage ``stage`` (0-based)."""
        return int(self.stage_dilations[stage]) if stage < len(self.stage_dilations) else 1


@dataclass(frozen=True)
class SdmStage:
    """One linear stage: ``delta = (phi - mu) @ weights + bias``.

    ``phi``: the descriptors at the landmarks, their cells ``dilation`` cells apart.
    """

    mu: NDArray[np.float32]  # (D,)
    weights: NDArray[np.float32]  # (D, 27)
    bias: NDArray[np.float32]  # (27,)
    alpha: float
    dilation: int = 1

    @cached_property
    def weights_t(self) -> NDArray[np.float32]:
        """``weights`` transposed and contiguous: a faster matrix-vector product per frame."""
        return np.ascontiguousarray(self.weights.T)

    @cached_property
    def offset(self) -> NDArray[np.float32]:
        """``bias - mu @ weights``: the stage as ``phi @ weights + offset`` (one product)."""
        return (self.bias.astype(np.float64) - self.mu.astype(np.float64)
                @ self.weights.astype(np.float64)).astype(np.float32)


def to_norm_delta(th_from: NDArray[np.float64], th_to: NDArray[np.float64]) -> NDArray[np.float64]:
    """Update from ``th_from`` to ``th_to`` in pose-normalised coordinates, ``(..., 27)``."""
    d = th_to - th_from
    out = d.copy()
    rz = th_from[..., 2]
    s = th_from[..., 5]
    c, sn = np.cos(rz), np.sin(rz)
    dx, dy = d[..., 3], d[..., 4]
    out[..., 3] = (c * dx - sn * dy) / s
    out[..., 4] = (sn * dx + c * dy) / s
    out[..., 5] = np.log(th_to[..., 5] / s)
    return out


def apply_norm_delta(th: NDArray[np.float64], n: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of :func:`to_norm_delta`: ``th`` moved by the normalised update ``n``."""
    if th.ndim == 1:  # the per-frame path: scalars, no broadcasting machinery
        out = th + n
        c, sn, s = np.cos(th[2]), np.sin(th[2]), th[5]
        out[3] = th[3] + s * (c * n[3] + sn * n[4])
        out[4] = th[4] + s * (-sn * n[3] + c * n[4])
        out[5] = s * np.exp(n[5])
        return out
    out = th + n
    rz = th[..., 2]
    s = th[..., 5]
    c, sn = np.cos(rz), np.sin(rz)
    out[..., 3] = th[..., 3] + s * (c * n[..., 3] + sn * n[..., 4])
    out[..., 4] = th[..., 4] + s * (-sn * n[..., 3] + c * n[..., 4])
    out[..., 5] = s * np.exp(n[..., 5])
    return out


def training_start(theta_gt: NDArray[np.float64], su_mean: NDArray[np.float64],
                   rng: np.random.Generator, options: SdmOptions) -> NDArray[np.float64]:
    """One of :func:`train_cascade`'s starts for a face (:func:`perturb_start`).

    A tracking start (a share ``options.track_fraction``) or a detection one, with the
    person's true shape units in a share ``options.calibrated_fraction``.
    """
    track = rng.random() < options.track_fraction
    calib = rng.random() < options.calibrated_fraction
    return perturb_start(theta_gt, su_mean, rng, track=track, calibrated=calib,
                         spread=options.track_spread)


def perturb_start(
    theta_gt: NDArray[np.float64],
    su_mean: NDArray[np.float64],
    rng: np.random.Generator,
    *,
    track: bool,
    calibrated: bool,
    spread: float = 1.0,
) -> NDArray[np.float64]:
    """A start for the search: the true pose moved as in tracking or after a detection.

    Shape units start at the population mean (or at the true ones when ``calibrated``),
    action units at zero. ``spread`` scales the frame-to-frame motion's spread.
    """
    th = theta_gt.copy()
    s = theta_gt[5]
    if track:  # frame-to-frame motion
        dt = rng.normal(0, 0.05 * spread, 2)
        ds = rng.normal(0, 0.04 * spread)
        drot = rng.normal(0, np.array([0.06, 0.08, 0.05]) * spread)
        th[0:3] = theta_gt[0:3] + drot
    else:  # detector start: frontal, loose position and size
        dt = rng.normal(0, 0.12, 2)
        ds = rng.normal(0, 0.12)
        th[0:2] = 0.0
        th[2] = theta_gt[2] + rng.normal(0, 0.12)
    th[3:5] = theta_gt[3:5] + dt * s
    th[5] = s * np.exp(ds)
    th[SU] = theta_gt[SU] if calibrated else su_mean
    th[AU] = 0.0
    return th


def extract(
    grey: NDArray[np.uint8],
    lgeom: FaceGeometry,
    spec: FrameSpec,
    theta: NDArray[np.float64],
    frame: tuple[NDArray[np.float32], NDArray[np.float64]] | None = None,
    dilation: int = 1,
) -> tuple[NDArray[np.float32], tuple[NDArray[np.float32], NDArray[np.float64]]]:
    """Feature vector of ``theta`` on ``grey`` and the (maps, affine) frame it used.

    Parameters
    ----------
    grey : ndarray of shape (H, W), uint8
    lgeom : FaceGeometry
        The geometry of the K landmark vertices at which descriptors are sampled
        (``FaceGeometry.subset``).
    spec : FrameSpec
    theta : ndarray of shape (27,), float64
    frame : (maps, affine), optional
        Orientation maps of an earlier frame to reuse.
    dilation : int
        The descriptors' cell spacing in cells (a stage's ``SdmStage.dilation``).

    Returns
    -------
    phi : ndarray of shape (K * desc_len,), float32
    frame : (maps, affine)
    """
    if frame is None:
        f, aff = face_frame(grey, spec, theta[:N_POSE])
        frame = (orientation_maps(f, spec), aff)
    maps, aff = frame
    p = lgeom.project(theta)
    pf = p @ aff[:, :2].T + aff[:, 2]
    return sample_descriptors(maps, spec, pf, dilation).ravel(), frame


class RidgeSolver:
    """Ridge regressions ``y ~ (x - mu) @ w + b`` for several strengths from one Gram matrix.

    ``lambda = alpha * mean(diag(gram))``; each strength costs one Cholesky solve.
    """

    def __init__(self, x: NDArray[np.float32], y: NDArray[np.float64]) -> None:
        self.mu = x.mean(0)
        xc = x - self.mu
        self.gram = (xc.T @ xc).astype(np.float64)
        self.scale = float(np.trace(self.gram)) / self.gram.shape[0]
        self.b = y.mean(0)
        self.rhs = (xc.T @ (y - self.b).astype(np.float32)).astype(np.float64)

    def solve(self, alpha: float) -> tuple[NDArray[np.float32], NDArray[np.float32],
                                           NDArray[np.float32]]:
        """``(mu, w, b)`` for one strength."""
        from scipy.linalg import cho_factor, cho_solve

        a = self.gram.copy()
        a[np.diag_indices_from(a)] += alpha * self.scale
        w = cho_solve(cho_factor(a, overwrite_a=True, check_finite=False), self.rhs,
                      check_finite=False)
        return self.mu.astype(np.float32), w.astype(np.float32), self.b.astype(np.float32)


def fit_ridge(
    x: NDArray[np.float32], y: NDArray[np.float64], alpha: float
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Ridge regression ``y ~ (x - mu) @ w + b`` with ``lambda = alpha * mean diag``."""
    return RidgeSolver(x, y).solve(alpha)


def cascade_step(stage: SdmStage, phi: NDArray[np.float32]) -> NDArray[np.float64]:
    """Normalised update predicted by one stage from a feature vector (or a batch)."""
    if phi.ndim == 1:
        return (stage.weights_t @ phi + stage.offset).astype(np.float64)
    return (phi @ stage.weights + stage.offset).astype(np.float64)


@dataclass
class _Sample:
    img: int
    theta: NDArray[np.float64]
    frame: tuple[NDArray[np.float32], NDArray[np.float64]] | None = None


def train_cascade(
    greys: Sequence[NDArray[np.uint8]],
    thetas: Sequence[NDArray[np.float64]],
    persons: Sequence[str],
    geom: FaceGeometry,
    spec: FrameSpec,
    landmarks: NDArray[np.int64],
    su_mean: NDArray[np.float64],
    options: SdmOptions,
    rng: np.random.Generator,
    *,
    eval_vertices: NDArray[np.int64],
    progress: Callable[[str], None] | None = None,
    samples_out: dict | None = None,
) -> tuple[list[SdmStage], list[dict[str, float]], tuple[NDArray[np.float32], NDArray]]:
    """Train the cascade; ridge strength per stage chosen on held-out persons.

    Returns
    -------
    stages : list of SdmStage
    report : list of dict
        Per stage: chosen alpha, validation point error before and after (fraction of the
        model's inter-ocular distance).
    final : (features (n, D) float32, errors (n,) float64)
        Each sample's last-stage input features and its true point error after the cascade.

    ``samples_out``, when given, receives each sample's image index (``"img"``), final
    parameters (``"theta"``), face frame (``"frames"``: float16 maps, affine) and whether it
    belongs to a validation person (``"is_val"``).
    """
    n_img = len(greys)
    samples: list[_Sample] = []
    for i in range(n_img):
        for _ in range(options.n_perturb):
            samples.append(_Sample(i, training_start(thetas[i], su_mean, rng, options)))
    uniq = sorted(set(persons))
    val_persons = set(rng.choice(uniq, size=max(1, len(uniq) // 10), replace=False).tolist())
    is_val = np.array([persons[s.img] in val_persons for s in samples])
    gt = np.stack([thetas[s.img] for s in samples])
    stages: list[SdmStage] = []
    report: list[dict[str, float]] = []
    lgeom = geom.subset(landmarks)
    d_len = len(landmarks) * spec.desc_len
    for k in range(options.n_stages):
        x = np.empty((len(samples), d_len), np.float32)
        dil = options.dilation(k)
        for j, s in enumerate(samples):
            frame = None if options.reframe else s.frame
            x[j], fr = extract(greys[s.img], lgeom, spec, s.theta, frame, dil)
            if not options.reframe and s.frame is None:
                # kept for the later stages as float16: a quarter of the memory (the
                # descriptors are normalised, so 1e-3 relative precision is plenty)
                s.frame = (fr[0].astype(np.float16), fr[1])
            if progress and j % 2000 == 0:
                progress(f"stage {k + 1}/{options.n_stages}: features {j}/{len(samples)}")
        cur = np.stack([s.theta for s in samples])
        y = to_norm_delta(cur, gt)
        tr = ~is_val
        best: tuple[float, float, SdmStage] | None = None
        err0 = _point_error(geom, cur[is_val], gt[is_val], eval_vertices)
        solver = RidgeSolver(x[tr], y[tr])
        for alpha in options.ridge_alphas:
            mu, w, b = solver.solve(alpha)
            st = SdmStage(mu, w, b, alpha, dil)
            pred = apply_norm_delta(cur[is_val], cascade_step(st, x[is_val]))
            e = _point_error(geom, pred, gt[is_val], eval_vertices)
            if best is None or e < best[0]:
                best = (e, alpha, st)
        assert best is not None
        # refit on everything with the chosen alpha
        mu, w, b = fit_ridge(x, y, best[1])
        st = SdmStage(mu, w, b, best[1], dil)
        for arr in (st.mu, st.weights, st.bias):
            arr.setflags(write=False)
        stages.append(st)
        new = apply_norm_delta(cur, cascade_step(st, x))
        for j, s in enumerate(samples):
            s.theta = new[j]
        report.append(
            {"stage": k + 1, "alpha": best[1], "val_error_before": err0, "val_error_after": best[0]}
        )
        if progress:
            progress(f"stage {k + 1}: alpha {best[1]}, val error {err0:.4f} -> {best[0]:.4f}")
    # the last stage's input features and the true errors after it (fit-quality regressor)
    x_final = x
    final = np.stack([s.theta for s in samples])
    errors = np.array(
        [_point_error(geom, final[j : j + 1], gt[j : j + 1], eval_vertices) for j in
         range(len(samples))]
    )
    if samples_out is not None:  # what the read-out refinement and quality training need
        samples_out["img"] = np.array([s.img for s in samples])
        samples_out["theta"] = final
        samples_out["frames"] = [s.frame for s in samples]
        samples_out["is_val"] = is_val
    return stages, report, (x_final, errors)


def _point_error(
    geom: FaceGeometry, th: NDArray[np.float64], gt: NDArray[np.float64], verts: NDArray[np.int64]
) -> float:
    """Mean landmark distance over the model inter-ocular distance (0.94 model units)."""
    errs = []
    for a, b in zip(th, gt, strict=True):
        pa = geom.project(a, verts)
        pb = geom.project(b, verts)
        errs.append(np.linalg.norm(pa - pb, axis=1).mean() / (0.94 * b[5]))
    return float(np.mean(errs))


def run_cascade(
    grey: NDArray[np.uint8],
    lgeom: FaceGeometry,
    spec: FrameSpec,
    stages: Sequence[SdmStage],
    theta0: NDArray[np.float64],
    *,
    reframe: bool = False,
    fixed_su: bool = False,
    return_frame: bool = False,
    image_scale: int = 1,
):
    """Apply the cascade from ``theta0``.

    The per-frame path: one face frame and one set of orientation maps, then every stage
    (projection, descriptors, update) in one compiled call. :func:`run_cascade_reference`
    is the same computation stage by stage through :func:`extract` and
    :func:`cascade_step`; a test holds them equal.

    Returns
    -------
    theta : ndarray of shape (27,), float64
        The final estimate.
    phi : ndarray of shape (D,), float32
        The last stage's input features, for the fit-quality estimate.
    frame : (maps, affine)
        Only with ``return_frame``: the face frame the last stage read.
    """
    if reframe:
        assert image_scale == 1, "the reference path reads full-resolution frames"
        return run_cascade_reference(grey, lgeom, spec, stages, theta0, reframe=True,
                                     fixed_su=fixed_su, return_frame=return_frame)
    f, aff = face_frame_scaled(grey, spec, theta0[:N_POSE], image_scale)
    maps = orientation_maps(f, spec)
    st = _stacked(stages)
    th, phi = _cascade(maps, aff, np.ascontiguousarray(theta0, dtype=np.float64),
                       lgeom._flat_mean, lgeom._flat_basis,  # type: ignore[attr-defined]
                       st.weights_q, st.weights_scale, st.offsets, st.dilations,
                       spec.cell_offsets_first, spec.cell, spec.grid,
                       np.float32(spec.clip), *((SU.start, SU.stop) if fixed_su else (0, 0)))
    if return_frame:
        return th, phi, (maps, aff)
    return th, phi


def run_cascade_reference(
    grey: NDArray[np.uint8],
    lgeom: FaceGeometry,
    spec: FrameSpec,
    stages: Sequence[SdmStage],
    theta0: NDArray[np.float64],
    *,
    reframe: bool = False,
    fixed_su: bool = False,
    return_frame: bool = False,
):
    """:func:`run_cascade` stage by stage in numpy (the reference of the compiled path)."""
    th = theta0.copy()
    frame = None
    phi = np.zeros(0, np.float32)
    for st in stages:
        phi, frame = extract(grey, lgeom, spec, th, None if reframe else frame, st.dilation)
        n = cascade_step(st, phi)
        if fixed_su:
            n[SU] = 0.0
        th = apply_norm_delta(th, n)
    if return_frame:
        return th, phi, frame
    return th, phi


@dataclass(frozen=True)
class _Stacked:
    offsets: NDArray[np.float32]  # (n_stages, P)
    weights_q: NDArray[np.int16]  # (n_stages, P, D): each stage's weights_t / weights_scale
    weights_scale: NDArray[np.float32]  # (n_stages, P): each row's largest |weight| / 32767
    dilations: NDArray[np.int64]  # (n_stages,): each stage's descriptor dilation


def quantise_rows(w: NDArray[np.float32]) -> tuple[NDArray[np.int16], NDArray[np.float32]]:
    """Rows of ``w`` as int16 times a float32 scale per row (largest magnitude -> 32767).

    A stage's weights are 27 x 5,120 float32 (553 kB, 2.2 MB for the cascade): more than a
    core's L2 cache, so every frame streams them from L3, and the product is bound by that.
    At int16 they take half the bytes; a row's rounding error is at most 1/65,534 of its
    largest weight (the updates move by ~1e-5 of their size; tested against the float
    reference).
    """
    scale = (np.abs(w).max(axis=-1) / 32767.0).astype(np.float32)
    safe = np.where(scale > 0, scale, np.float32(1.0))
    q = np.round(w / safe[..., None]).astype(np.int16)
    return q, scale


def _stacked(stages: Sequence[SdmStage]) -> _Stacked:
    """The stages' weights in one contiguous array, as int16 rows and their scales.

    Built once per cascade and kept on its first stage, like the stages' other cached arrays
    (one per sequence of stages: a tracker may iterate the last one, ``Tracker._stages``).
    """
    ids = tuple(id(s) for s in stages)
    kept = stages[0].__dict__.setdefault("_stacked", {})
    got = kept.get(ids)
    if got is None:
        q, scale = quantise_rows(np.stack([s.weights_t for s in stages]).astype(np.float32))
        got = _Stacked(np.ascontiguousarray(np.stack([s.offset for s in stages]),
                                            dtype=np.float32),
                       np.ascontiguousarray(q), np.ascontiguousarray(scale),
                       np.array([s.dilation for s in stages], np.int64))
        for a in (got.offsets, got.weights_q, got.weights_scale, got.dilations):
            a.setflags(write=False)
        kept[ids] = got
    return got


@njit(cache=True, nogil=True, error_model="numpy")
def _cascade(maps, aff, theta0, flat_mean, flat_basis, weights_q, weights_scale, offsets,
             dilations, first_offset, cell, grid, clip, frozen_lo, frozen_hi):
    """All stages from ``theta0`` on given maps; parameters ``frozen_lo:frozen_hi`` stay.

    ``first_offset``: the first cell's offset at dilation 1 (:func:`interpolate_point`
    scales it by stage ``k``'s ``dilations[k]``).
    """
    n_stages, n_par, d = weights_q.shape
    n_pts = flat_mean.shape[0] // 3
    desc_len = d // n_pts
    th = theta0.copy()
    desc = np.empty((n_pts, desc_len), np.float32)
    phi = desc.reshape(d)  # the same memory, one row per landmark
    for k in range(n_stages):
        # the K vertices: mean + basis @ (su, au), then weak perspective and the frame map
        tx, ty = th[3], th[4]
        a00, a10, a20, a01, a11, a21 = projection_rows(th[0], th[1], th[2], th[5])
        v = flat_mean + np.dot(flat_basis, th[N_POSE:])  # the K vertices, as lgeom.project
        dil = dilations[k]
        for p in range(n_pts):
            v0, v1, v2 = v[3 * p], v[3 * p + 1], v[3 * p + 2]
            ix = v0 * a00 + v1 * a10 + v2 * a20 + tx
            iy = v0 * a01 + v1 * a11 + v2 * a21 + ty
            fx = ix * aff[0, 0] + iy * aff[0, 1] + aff[0, 2]
            fy = ix * aff[1, 0] + iy * aff[1, 1] + aff[1, 2]
            interpolate_point(maps, fx, fy, first_offset, cell, grid, desc[p], dil)
        normalise_rows(desc, clip)
        # the update, as cascade_step: weights_t @ phi + offset, from the int16 weights
        n = np.empty(n_par)
        _qdot(weights_q[k], weights_scale[k], offsets[k], phi, n)
        for r in range(frozen_lo, frozen_hi):
            n[r] = 0.0
        # apply_norm_delta
        c, sn, s = math.cos(th[2]), math.sin(th[2]), th[5]
        new = th + n
        new[3] = th[3] + s * (c * n[3] + sn * n[4])
        new[4] = th[4] + s * (-sn * n[3] + c * n[4])
        new[5] = s * math.exp(n[5])
        th = new
    return th, phi


@njit(cache=True, nogil=True, fastmath=True)
def _qdot(q, scale, offset, phi, out):
    """``out = (q @ phi) * scale + offset`` for int16 rows ``q`` (four rows per pass over phi).

    ``fastmath``: the float32 sums are reassociated into vector lanes (as BLAS does).
    """
    n_rows, d = q.shape
    r = 0
    while r < n_rows:
        m = min(4, n_rows - r)
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        a3 = np.float32(0.0)
        q0 = q[r]
        q1 = q[r + 1 if m > 1 else r]
        q2 = q[r + 2 if m > 2 else r]
        q3 = q[r + 3 if m > 3 else r]
        for j in range(d):
            p = phi[j]
            a0 += np.float32(q0[j]) * p
            a1 += np.float32(q1[j]) * p
            a2 += np.float32(q2[j]) * p
            a3 += np.float32(q3[j]) * p
        acc = (a0, a1, a2, a3)
        for i in range(m):
            out[r + i] = np.float64(acc[i] * scale[r + i] + offset[r + i])
        r += 4


def to_grey(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Grey view of a BGR or grey uint8 image."""
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
