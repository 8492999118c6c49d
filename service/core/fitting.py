"""Robust least-squares fits of CANDIDE-3 (pose, shape units, action units) to 2D landmarks.

These fits are the training adaptations: the "ground-truth" parameters of every annotated
image, from which the trackers learn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from .face import AU, N_PARAMS, N_POSE, N_SU, SU, FaceGeometry, project_points

__all__ = ["Fit", "FitOptions", "fit_landmarks", "similarity_init"]


@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit_landmarks`.

    Attributes
    ----------
    su_sd, au_sd : float
        Prior standard deviations of shape and action units (zero-mean Gaussian priors,
        relative to ``su_prior_mean``).
    robust_scale : float
        Soft-L1 scale of the point residuals, as a fraction of the inter-ocular distance.
    max_rot : float
        Bound on pitch and yaw, radians.
    """

    su_sd: float = 0.35
    au_sd: float = 0.6
    robust_scale: float = 0.03
    max_rot: float = 1.2
    au_lo: float = -0.6
    au_hi: float = 1.6
    su_lim: float = 2.0

    def __post_init__(self) -> None:
        if min(self.su_sd, self.au_sd, self.robust_scale) <= 0:
            raise ValueError("FitOptions: standard deviations and robust_scale must be > 0")


@dataclass(frozen=True)
class Fit:
    """Result of a landmark fit.

    Attributes
    ----------
    theta : ndarray of shape (27,), float64
    residual : float
        RMS point distance after the fit over the inter-ocular distance (weighted points).
    max_residual : float
        Largest point distance over the inter-ocular distance.
    success : bool
    """

    theta: NDArray[np.float64]
    residual: float
    max_residual: float
    success: bool


def similarity_init(
    geom: FaceGeometry, targets: NDArray[np.float64], vertices: NDArray[np.int64],
    weights: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Pose-only ``theta`` (27,) from a weighted 2D similarity (Procrustes) fit.

    Parameters
    ----------
    geom : FaceGeometry
    targets : ndarray of shape (K, 2), float64
        Image positions of the listed vertices.
    vertices : ndarray of shape (K,), int64
    weights : ndarray of shape (K,), float64, optional
    """
    w = np.ones(len(vertices)) if weights is None else weights
    src = geom.mean[vertices, :2] * np.array([1.0, -1.0])  # model x, image-down y
    wsum = w.sum()
    mu_s = (w[:, None] * src).sum(0) / wsum
    mu_t = (w[:, None] * targets).sum(0) / wsum
    a = src - mu_s
    b = targets - mu_t
    # complex-number similarity: b ~ c * a
    za = a[:, 0] + 1j * a[:, 1]
    zb = b[:, 0] + 1j * b[:, 1]
    c = (w * np.conj(za) * zb).sum() / (w * np.abs(za) ** 2).sum()
    scale = float(np.abs(c))
    ang = float(np.angle(c))  # clockwise-looking in the image (y down)
    t = mu_t - np.array([(c * (mu_s[0] + 1j * mu_s[1])).real, (c * (mu_s[0] + 1j * mu_s[1])).imag])
    theta = np.zeros(N_PARAMS)
    # image rotation by +ang (y down) equals model roll rz = -ang
    theta[:N_POSE] = [0.0, 0.0, -ang, t[0], t[1], scale]
    return theta


def fit_landmarks(
    geom: FaceGeometry,
    targets: NDArray[np.float64],
    vertices: NDArray[np.int64],
    weights: NDArray[np.float64],
    iod: float,
    options: FitOptions = FitOptions(),
    *,
    theta0: NDArray[np.float64] | None = None,
    su_prior_mean: NDArray[np.float64] | None = None,
    fix_su: bool = False,
) -> Fit:
    """Fit pose, shape units and action units to landmark targets.

    Parameters
    ----------
    geom : FaceGeometry
    targets : ndarray of shape (K, 2), float64
        Image positions of ``vertices``.
    vertices : ndarray of shape (K,), int64
    weights : ndarray of shape (K,), float64
    iod : float
        Inter-ocular distance in pixels (normalises the residuals).
    options : FitOptions
    theta0 : ndarray of shape (27,), optional
        Start; the similarity fit of the targets when omitted.
    su_prior_mean : ndarray of shape (14,), optional
        Centre of the shape prior (the population mean, once known).
    fix_su : bool
        Keep the shape units at ``theta0``'s values.
    """
    if targets.shape != (len(vertices), 2):
        raise ValueError(f"targets must be ({len(vertices)}, 2), got {targets.shape}")
    th0 = similarity_init(geom, targets, vertices, weights) if theta0 is None else theta0.copy()
    su_mu = np.zeros(N_SU) if su_prior_mean is None else su_prior_mean
    if theta0 is None:
        th0[SU] = su_mu
    sw = np.sqrt(weights)
    mean_v = geom.mean[vertices]
    sb = geom.shape_basis[vertices]
    ab = geom.au_basis[vertices]
    free = np.ones(N_PARAMS, bool)
    if fix_su:
        free[SU] = False

    def unpack(x: NDArray) -> NDArray:
        th = th0.copy()
        th[free] = x
        return th

    def resid(x: NDArray) -> NDArray:
        th = unpack(x)
        v = mean_v + sb @ th[SU] + ab @ th[AU]
        p = project_points(v, th[:N_POSE])
        r_pts = ((p - targets) * sw[:, None] / iod).ravel()
        r_su = (th[SU] - su_mu) / options.su_sd * 0.05
        r_au = th[AU] / options.au_sd * 0.03
        out = [r_pts, r_au]
        if not fix_su:
            out.append(r_su)
        return np.concatenate(out)

    lo = np.full(N_PARAMS, -np.inf)
    hi = np.full(N_PARAMS, np.inf)
    lo[:2], hi[:2] = -options.max_rot, options.max_rot
    lo[5], hi[5] = 1e-3, np.inf
    lo[SU], hi[SU] = -options.su_lim, options.su_lim
    lo[AU], hi[AU] = options.au_lo, options.au_hi
    x0 = np.clip(th0[free], lo[free] + 1e-9, hi[free] - 1e-9)
    # pose first (shape and AUs at the start), then everything
    pose_free = np.zeros(N_PARAMS, bool)
    pose_free[:N_POSE] = True

    def resid_pose(xp: NDArray) -> NDArray:
        x = x0.copy()
        x[pose_free[free]] = xp
        return resid(x)

    r1 = least_squares(resid_pose, x0[pose_free[free]], bounds=(lo[pose_free], hi[pose_free]),
                       loss="soft_l1", f_scale=options.robust_scale, x_scale="jac", max_nfev=200)
    x1 = x0.copy()
    x1[pose_free[free]] = r1.x
    r2 = least_squares(resid, x1, bounds=(lo[free], hi[free]), loss="soft_l1",
                       f_scale=options.robust_scale, x_scale="jac", max_nfev=400)
    th = unpack(r2.x)
    p = geom.project(th, vertices)
    d = np.linalg.norm(p - targets, axis=1) / iod
    rms = float(np.sqrt((weights * d**2).sum() / weights.sum()))
    return Fit(theta=th, residual=rms, max_residual=float(d.max()), success=bool(r2.success))



