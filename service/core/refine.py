"""Local landmark refinement: each read-out markup point moved by its own small regression.

The markup head (``markup.py``) reads the iBUG-68 points off the fitted CANDIDE-3 mesh: an
anchor vertex plus a constant offset. Where the mesh cannot follow the annotators' points
(the jaw silhouette, the brows' shape, the lips), a per-point linear map from the gradient-
orientation descriptor *at that point* (the same face frame and orientation maps the cascade
used) to a 2D correction in frame pixels corrects it: ``delta_k = d_k @ W_k + b_k``. The
frame is roll- and scale-normalised, so one map serves every pose; the correction is turned
back into image pixels with the frame's inverse linear part.

On top of the per-point maps, a refiner can hold a joint map per group of points
(:class:`JointMaps`; :data:`JOINT_GROUPS`: the jaw, each brow, the nostrils, the lips):
one ridge map from all the group's descriptors to all its corrections, trained on what the
per-point maps leave. A jaw point then sees the whole contour, a lip the whole mouth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .face import _ro, read_out
from .features import FrameSpec, _sample, face_frame_scaled, frame_maps
from .sdm import RidgeSolver

__all__ = ["JOINT_GROUPS", "JointMaps", "LandmarkRefiner", "fine_maps", "fine_pass",
           "refine_tail", "train_joint", "train_refiner"]

#: iBUG-68 point groups of the joint maps: the jaw, each brow, the nostrils, the outer and the
#: inner lips. The eye corners and the nose bridge (the rigid pitch's points,
#: ``face.RIGID_LANDMARKS``) are in none: a joint map moves them with what the expression does
#: to their neighbours (the nostrils, the lids), and the reported pitch with them (measured:
#: BENCHMARKS.md, issue 10, session 14). The lids gain nothing from one.
JOINT_GROUPS: tuple[tuple[int, ...], ...] = (
    tuple(range(0, 17)), tuple(range(17, 22)), tuple(range(22, 27)), tuple(range(31, 36)),
    tuple(range(48, 60)), tuple(range(60, 68)),
)


@dataclass(frozen=True)
class JointMaps:
    """One ridge map per group of points: all its descriptors to all its corrections.

    ``order`` lists the points group by group (``starts`` bounds each group in it); group
    ``g``'s map is ``weights[wstarts[g]:wstarts[g + 1]]``, stored transposed: a
    ``(2 * n_g, n_g * D)`` matrix whose rows ``2 * k``, ``2 * k + 1`` are the ``k``-th
    point's x and y and whose column ``i * D + j`` is descriptor value ``j`` of the group's
    ``i``-th point (:meth:`group_matrix` turns it back). ``mu`` ``(P, D)`` and ``bias``
    ``(P, 2)`` are the training means of the descriptors and of the corrections the maps
    learnt (what the per-point maps left).
    """

    order: NDArray[np.int64]
    starts: NDArray[np.int64]
    wstarts: NDArray[np.int64]
    weights: NDArray[np.float32]
    mu: NDArray[np.float32]
    bias: NDArray[np.float32]
    alpha: float

    def group_matrix(self, g: int) -> NDArray[np.float32]:
        """Group ``g``'s map as its ``(n_g * D, 2 * n_g)`` matrix (a view)."""
        n_g = int(self.starts[g + 1] - self.starts[g])
        return self.weights[self.wstarts[g]:self.wstarts[g + 1]].reshape(2 * n_g, -1).T

    @cached_property
    def offset(self) -> NDArray[np.float32]:
        """Per point, ``bias - mu @ W`` of its group: the maps as ``d @ W + offset``."""
        off = self.bias.astype(np.float64).copy()
        for g in range(len(self.starts) - 1):
            pts = self.order[self.starts[g]:self.starts[g + 1]]
            off[pts] -= (self.mu[pts].reshape(-1) @ self.group_matrix(g)).reshape(-1, 2)
        return _ro(off.astype(np.float32))

    def frame_delta(self, desc: NDArray[np.float32]) -> NDArray[np.float32]:
        """The joint corrections ``(P, 2)`` for descriptors ``(P, D)`` (numpy; training)."""
        out = np.empty((desc.shape[0], 2), np.float32)
        for g in range(len(self.starts) - 1):
            pts = self.order[self.starts[g]:self.starts[g + 1]]
            out[pts] = (desc[pts].reshape(-1) @ self.group_matrix(g)).reshape(-1, 2)
        return out + self.offset


#: What the compiled refinement gets for "no joint maps" (the same types as a model's).
_NO_JOINT = (_ro(np.zeros(0, np.int64)), _ro(np.zeros(1, np.int64)), _ro(np.zeros(1, np.int64)),
             _ro(np.zeros(0, np.float32)), _ro(np.zeros((0, 2), np.float32)))


def _joint_args(joint: JointMaps | None) -> tuple:
    if joint is None:
        return _NO_JOINT
    return joint.order, joint.starts, joint.wstarts, joint.weights, joint.offset


@dataclass(frozen=True)
class LandmarkRefiner:
    """Per-point ridge maps ``(P, D, 2)`` from a point's descriptor to its frame correction.

    With ``banks``, maps of their own for head yaw ranges (trained on the samples of each
    range, ``centres`` their median yaws, radians, increasing): a refinement at yaw ``y``
    blends the corrections of the two banks whose centres bracket ``y``, linearly (the
    nearest one alone outside them), so the points move continuously as the head turns. The
    refiner's own maps (all yaws) serve where no yaw is given.
    """

    mu: NDArray[np.float32]  # (P, D)
    weights: NDArray[np.float32]  # (P, D, 2)
    bias: NDArray[np.float32]  # (P, 2)
    alpha: float
    banks: tuple[LandmarkRefiner, ...] = ()
    centres: tuple[float, ...] = ()
    joint: JointMaps | None = None

    def _maps_at(self, yaw: float | None
                 ) -> tuple[LandmarkRefiner, LandmarkRefiner, float]:
        """The two refiners to blend at ``yaw`` and the second one's share."""
        if not self.banks or yaw is None or not math.isfinite(yaw):
            return self, self, 0.0
        c = self.centres
        if yaw <= c[0]:
            return self.banks[0], self.banks[0], 0.0
        for k in range(1, len(c)):
            if yaw <= c[k]:
                return self.banks[k - 1], self.banks[k], (yaw - c[k - 1]) / (c[k] - c[k - 1])
        return self.banks[-1], self.banks[-1], 0.0

    @cached_property
    def weights_t(self) -> NDArray[np.float32]:
        """The maps as ``(P, 2, D)``, contiguous and read-only: what the products read."""
        return _ro(self.weights.transpose(0, 2, 1).astype(np.float32))

    @cached_property
    def offset(self) -> NDArray[np.float32]:
        """``bias - mu @ W`` per point: the map as ``d @ W + offset``."""
        return (self.bias - np.einsum("pd,pdc->pc", self.mu, self.weights)).astype(np.float32)

    def frame_delta(self, desc: NDArray[np.float32], yaw: float | None = None
                    ) -> NDArray[np.float32]:
        """Corrections ``(P, 2)`` (frame pixels) for descriptors ``(P, D)`` (at ``yaw``)."""
        a, b, t = self._maps_at(yaw)
        d = np.ascontiguousarray(desc, dtype=np.float32)
        out = _products(d, a.weights_t, a.offset)
        if t > 0.0:
            out = (1.0 - np.float32(t)) * out + np.float32(t) * _products(d, b.weights_t, b.offset)
        if self.joint is not None:
            out = out + self.joint.frame_delta(d)
        return out

    def refine(self, maps: NDArray, spec: FrameSpec, affine: NDArray[np.float64],
               points: NDArray[np.float64], yaw: float | None = None
               ) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
        """The image points ``(P, 2)`` refined on ``maps``; also the corrections' lengths.

        ``maps`` and ``affine`` are the face frame's (image -> frame); the lengths ``(P,)``
        are those of the per-point maps' frame-pixel corrections, before any joint maps
        (the fit-quality estimate's extra inputs: how far each point's own appearance would
        move it);
        ``yaw`` (radians, the fit's) picks the banks. One compiled call
        (:func:`_refine_kernel`), in training and per frame alike.
        """
        a, b, t = self._maps_at(yaw)
        m = maps if maps.dtype == np.float32 else maps.astype(np.float32)
        return _refine_kernel(np.ascontiguousarray(m), affine,
                              np.ascontiguousarray(points, dtype=np.float64),
                              spec.cell_offsets_first, spec.cell, spec.grid,
                              np.float32(spec.clip), a.weights_t, a.offset, b.weights_t, b.offset,
                              np.float32(t), *_joint_args(self.joint))


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})
def _products(desc, weights_t, offset):
    """The per-point ``(1, D) @ (D, 2)`` products plus offsets, float32.

    ``weights_t`` is the maps transposed, ``(P, 2, D)`` (:attr:`LandmarkRefiner.weights_t`):
    each output a dot product over contiguous rows, reassociated (vectorised; 4-5 times
    faster than reading ``(P, D, 2)`` with its stride). The order of the sums differs from
    numpy's matmul in the last bits only (corrections of a few hundredths of a pixel are
    equal to ~1e-6 px).
    """
    n_pts, n_d = desc.shape
    df = np.empty((n_pts, 2), np.float32)
    for p in range(n_pts):
        d = desc[p]
        w0 = weights_t[p, 0]
        w1 = weights_t[p, 1]
        s0 = np.float32(0.0)
        s1 = np.float32(0.0)
        for j in range(n_d):
            s0 += d[j] * w0[j]
            s1 += d[j] * w1[j]
        df[p, 0] = s0 + offset[p, 0]
        df[p, 1] = s1 + offset[p, 1]
    return df


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})
def _joint_add(desc, order, starts, wstarts, weights, offset, df):
    """Add the joint maps' corrections (:class:`JointMaps`) to ``df`` ``(P, 2)``, float32.

    Per group, its descriptors gathered into one vector, then one reassociated (vectorised)
    dot product per output with that output's row of the stored, transposed map.
    """
    n_d = desc.shape[1]
    for g in range(starts.shape[0] - 1):
        a0 = starts[g]
        n_g = starts[g + 1] - a0
        n_in = n_g * n_d
        vec = np.empty(n_in, np.float32)
        for i in range(n_g):
            p = order[a0 + i]
            for j in range(n_d):
                vec[i * n_d + j] = desc[p, j]
        for o in range(2 * n_g):
            row = weights[wstarts[g] + o * n_in:wstarts[g] + (o + 1) * n_in]  # a view
            s = np.float32(0.0)
            for j in range(n_in):
                s += vec[j] * row[j]
            p = order[a0 + o // 2]
            df[p, o % 2] += s + offset[p, o % 2]


@njit(cache=True, nogil=True, error_model="numpy")
def _refine_kernel(maps, affine, points, first_offset, cell, grid, clip, weights, offset,
                   weights_b, offset_b, t, j_order, j_starts, j_wstarts, j_weights, j_offset):
    """:meth:`LandmarkRefiner.refine` in one call: refined points and frame corrections.

    The corrections are ``weights``' blended with a share ``t`` of ``weights_b``'s (both
    transposed, :attr:`LandmarkRefiner.weights_t`), plus the joint maps' (``j_*``,
    :func:`_joint_args`; none when ``j_starts`` has one entry).
    """
    n_pts = points.shape[0]
    a, b, c, d = affine[0, 0], affine[0, 1], affine[1, 0], affine[1, 1]
    pf = np.empty((n_pts, 2))
    for p in range(n_pts):
        x, y = points[p, 0], points[p, 1]
        pf[p, 0] = a * x + b * y + affine[0, 2]
        pf[p, 1] = c * x + d * y + affine[1, 2]
    desc = _sample(maps, pf, first_offset, cell, grid, clip, 1)
    df = _products(desc, weights, offset)
    if t > 0.0:
        df_b = _products(desc, weights_b, offset_b)
        one = np.float32(1.0)
        for p in range(n_pts):
            df[p, 0] = (one - t) * df[p, 0] + t * df_b[p, 0]
            df[p, 1] = (one - t) * df[p, 1] + t * df_b[p, 1]
    lengths = np.empty(n_pts, np.float32)  # the per-point maps' (a local misfit measure)
    for p in range(n_pts):
        lengths[p] = np.float32(math.sqrt(np.float64(df[p, 0] * df[p, 0] + df[p, 1] * df[p, 1])))
    if j_starts.shape[0] > 1:
        _joint_add(desc, j_order, j_starts, j_wstarts, j_weights, j_offset, df)
    det = a * d - b * c
    out = np.empty((n_pts, 2))
    for p in range(n_pts):  # back to image pixels: points + df @ (lin^-1)^T
        dx, dy = np.float64(df[p, 0]), np.float64(df[p, 1])
        out[p, 0] = points[p, 0] + (dx * d - dy * b) / det
        out[p, 1] = points[p, 1] + (-dx * c + dy * a) / det
    return out, lengths


def refine_tail(refiner: LandmarkRefiner, maps: NDArray, spec: FrameSpec,
                affine: NDArray[np.float64], theta: NDArray[np.float64], geom: object,
                head: object) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """After a fit: the mesh read-out and its refinement, in two compiled calls.

    Returns the vertices ``(N, 3)``, their projection ``(N, 2)``, the markup head's read-out
    ``(P, 2)`` (as :func:`read_out`), the refined points ``(P, 2)`` and the corrections'
    lengths ``(P,)`` in frame pixels (:meth:`LandmarkRefiner.refine`).
    """
    verts, pts, lms0 = read_out(theta, geom._flat_mean, geom._flat_basis,  # type: ignore
                                head.anchors, head.offsets)  # type: ignore[attr-defined]
    lms, lengths = refiner.refine(maps, spec, affine, lms0, float(theta[1]))
    return verts, pts, lms0, lms, lengths


def fine_maps(image: NDArray, spec: FrameSpec, theta: NDArray[np.float64], image_scale: int = 1
              ) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """The fine refinement's maps and image -> frame map at the pose of ``theta``.

    Its own face frame (``spec``) cut from ``image`` (decoded at ``1 / image_scale``) and
    read as ``spec.kind`` names; what the refinement reads in training and per frame alike.
    """
    frame, affine = face_frame_scaled(image, spec, theta[:6], image_scale)
    return frame_maps(frame, spec), affine


def fine_pass(fine: LandmarkRefiner, spec: FrameSpec, which: NDArray[np.int64], image: NDArray,
              image_scale: int, theta: NDArray[np.float64], points: NDArray[np.float64]
              ) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
    """The fine refinement: ``points[which]`` corrected on a face frame of ``spec``'s own.

    The frame is cut from ``image`` (decoded at ``1 / image_scale``, as the cascade's) at the
    fitted pose ``theta``; returns all the points (the others unchanged) and the
    corrections' lengths (its pixels).
    """
    maps, affine = fine_maps(image, spec, theta, image_scale)
    yaw = float(theta[1])
    if len(which) == len(points):  # all of them (the default): no copies
        return fine.refine(maps, spec, affine, points, yaw)
    out = points.copy()
    out[which], lengths = fine.refine(maps, spec, affine, points[which], yaw)
    return out, lengths


def train_refiner(
    desc: NDArray[np.float32],
    target: NDArray[np.float64],
    is_val: NDArray[np.bool_],
    alphas: Sequence[float] = (0.1, 0.3, 1.0, 3.0, 10.0),
    yaw: NDArray[np.float64] | None = None,
    yaw_edges: Sequence[float] = (),
    joint_groups: Sequence[Sequence[int]] = (),
    joint_alphas: Sequence[float] = (0.3, 1.0, 3.0, 10.0),
) -> tuple[LandmarkRefiner, dict]:
    """Per-point ridge regressions, then the joint maps of ``joint_groups`` on what they leave.

    The per-point maps are :func:`_train_point_maps`'s. With ``joint_groups``, the
    :class:`JointMaps` of :func:`train_joint` are trained on the residuals of the refiner so
    far (its banks included) and attached; the report gains ``joint`` and its
    ``val_px_after_joint``. Those residuals are the kept refiner's, refitted on all people,
    so the joint maps' validation figures start from its (slightly lower) in-sample error.
    """
    refiner, report = _train_point_maps(desc, target, is_val, alphas, yaw, yaw_edges)
    if not joint_groups:
        return refiner, report
    pred = np.stack([refiner.frame_delta(desc[i], None if yaw is None else float(yaw[i]))
                     for i in range(len(desc))])
    joint, jrep = train_joint(desc, target - pred, is_val, joint_groups, joint_alphas)
    report["joint"] = jrep
    report["val_px_after_joint"] = jrep["val_px_after"]
    return replace(refiner, joint=joint), report


def train_joint(
    desc: NDArray[np.float32],
    target: NDArray[np.float64],
    is_val: NDArray[np.bool_],
    groups: Sequence[Sequence[int]] = JOINT_GROUPS,
    alphas: Sequence[float] = (0.3, 1.0, 3.0, 10.0),
) -> tuple[JointMaps, dict]:
    """One ridge map per group of points; one strength for all, chosen on held-out people.

    ``target`` ``(n, P, 2)`` is what the maps should learn (the per-point maps' residuals);
    the validation errors in the report are over all ``P`` points (those in no group keep
    their residual). The strength is ``alpha`` times the mean diagonal of each group's
    centred Gram matrix, as the per-point maps'. Scored on the validation people with maps
    fitted on the others, then refitted on all samples.
    """
    n, n_pts = desc.shape[:2]
    tr = ~is_val
    order = np.concatenate([np.asarray(g, np.int64) for g in groups])
    if len(set(order.tolist())) != len(order) or order.min() < 0 or order.max() >= n_pts:
        raise ValueError("train_joint: the groups must be disjoint points of the refiner")
    mu = desc.mean(0, dtype=np.float64)
    bias = target.mean(0)

    def rows_of(g: Sequence[int], rows: NDArray[np.bool_]) -> tuple[NDArray, NDArray]:
        m = int(rows.sum())
        return desc[:, list(g)][rows].reshape(m, -1), target[:, list(g)][rows].reshape(m, -1)

    # per validation sample and point: the error left, the ungrouped points' as they are
    base = np.linalg.norm(target[is_val], axis=2)
    err = {a: base.copy() for a in alphas}
    for g in groups:
        solver = RidgeSolver(*rows_of(g, tr))
        xv, yv = rows_of(g, is_val)
        for a in alphas:
            m, w, b = solver.solve(a)
            pred = (xv - m) @ w + b
            err[a][:, list(g)] = np.linalg.norm((yv - pred).reshape(len(xv), -1, 2), axis=2)
    scores = {a: float(e.mean()) for a, e in err.items()}
    best = min(scores, key=lambda a: scores[a])
    blocks = []
    for g in groups:
        _, w, _ = RidgeSolver(*rows_of(g, np.ones(n, bool))).solve(best)
        blocks.append(np.ascontiguousarray(w.T).reshape(-1))
    sizes = np.array([0] + [len(b) for b in blocks])
    joint = JointMaps(
        order=_ro(order),
        starts=_ro(np.cumsum([0] + [len(g) for g in groups]).astype(np.int64)),
        wstarts=_ro(np.cumsum(sizes).astype(np.int64)),
        weights=_ro(np.concatenate(blocks)),
        mu=_ro(mu.astype(np.float32)),
        bias=_ro(bias.astype(np.float32)),
        alpha=float(best),
    )
    report = {"alpha": float(best), "val_px_before": float(base.mean()),
              "val_px_after": scores[best],
              "val_px_by_alpha": {str(k): v for k, v in scores.items()}}
    return joint, report


def _train_point_maps(
    desc: NDArray[np.float32],
    target: NDArray[np.float64],
    is_val: NDArray[np.bool_],
    alphas: Sequence[float] = (0.1, 0.3, 1.0, 3.0, 10.0),
    yaw: NDArray[np.float64] | None = None,
    yaw_edges: Sequence[float] = (),
) -> tuple[LandmarkRefiner, dict]:
    """Per-point ridge regressions; one strength for all points, chosen on held-out people.

    With ``yaw`` (each sample's fitted yaw) and ``yaw_edges``, also a bank per yaw range
    (:class:`LandmarkRefiner`), each trained the same way on its range's samples; the report
    then holds the validation error of the banks, blended as per frame
    (``val_px_after_banks``) next to that of the one map for all (``val_px_after``).

    Parameters
    ----------
    desc : ndarray of shape (n, P, D), float32
        Descriptors at the read-out points of n training samples.
    target : ndarray of shape (n, P, 2)
        True point minus read-out point, frame pixels.
    is_val : ndarray of shape (n,), bool
        Samples of the validation people (strength selection).
    """
    n, n_pts, d = desc.shape
    tr = ~is_val
    x_all = np.ascontiguousarray(desc.transpose(1, 0, 2))  # (P, n, D)

    def moments(rows: NDArray[np.bool_]):
        x = x_all[:, rows, :]
        y = target[rows].transpose(1, 0, 2)  # (P, m, 2)
        m = x.mean(1, keepdims=True, dtype=np.float64)
        ym = y.mean(1, keepdims=True)
        xc = (x - m.astype(np.float32))
        g = np.matmul(xc.transpose(0, 2, 1), xc).astype(np.float64)  # (P, D, D), batched BLAS
        r = np.matmul(xc.transpose(0, 2, 1), (y - ym).astype(np.float32)).astype(np.float64)
        return m[:, 0, :], ym[:, 0, :], g, r

    def fit(mom, alpha: float) -> LandmarkRefiner:
        m, ym, g, r = mom
        lam = alpha * np.trace(g, axis1=1, axis2=2) / d  # (P,)
        w = np.linalg.solve(g + lam[:, None, None] * np.eye(d), r)  # (P, D, 2)
        return LandmarkRefiner(m.astype(np.float32), w.astype(np.float32),
                               ym.astype(np.float32), alpha)

    def fit_rows(rows: NDArray[np.bool_]
                 ) -> tuple[LandmarkRefiner, LandmarkRefiner, NDArray[np.float64], dict]:
        """One map for ``rows``, its strength chosen on their validation people.

        Returns the map fitted on the training people (scored), the one refitted on all of
        ``rows`` (kept), the scored map's mean error per point on the validation people, and
        the report.
        """
        val = rows & is_val
        best = None
        scores = {}
        mom_tr = moments(rows & tr)
        for a in alphas:
            r = fit(mom_tr, a)
            pred = np.einsum("npd,pdc->npc", desc[val], r.weights) + r.offset
            per_point = np.linalg.norm(target[val] - pred, axis=2).mean(0)
            scores[a] = e = float(per_point.mean())
            if best is None or e < best[0]:
                best = (e, a, r, per_point)
        assert best is not None
        final = fit(moments(rows), best[1])
        for arr in (final.mu, final.weights, final.bias):
            arr.setflags(write=False)
        return best[2], final, best[3], {"alpha": best[1], "val_px_after": best[0],
                                         "val_px_by_alpha": {str(k): v for k, v in scores.items()}}

    base = float(np.linalg.norm(target[is_val], axis=2).mean())
    _, final, e_one, rep = fit_rows(np.ones(n, bool))
    report = {"alpha": rep["alpha"], "val_px_before": base, "val_px_after": rep["val_px_after"],
              "val_px_by_alpha": rep["val_px_by_alpha"]}
    if yaw is None or not len(yaw_edges):
        return final, report
    bins = np.digitize(yaw, yaw_edges)
    scored, kept, centres = [], [], []
    for k in range(len(yaw_edges) + 1):
        rows = bins == k
        if (rows & tr).sum() < 10 * d or (rows & is_val).sum() < 10:
            raise ValueError(f"train_refiner: too few samples for yaw bank {k}")
        a, b, _, r = fit_rows(rows)
        scored.append(a)
        kept.append(b)
        centres.append(float(np.median(yaw[rows])))
        report[f"bank{k}"] = {"n": int(rows.sum()), "centre": centres[-1], **r}
    # per point, the banks or the one map, whichever does better on the validation people
    probe = replace(final, banks=tuple(scored), centres=tuple(centres))
    e_banks = np.stack([np.linalg.norm(target[i] - probe.frame_delta(desc[i], float(yaw[i])),
                                       axis=1) for i in np.flatnonzero(is_val)]).mean(0)
    use = e_banks < e_one  # (P,)
    report["val_px_after_banks"] = float(np.where(use, e_banks, e_one).mean())
    report["banked_points"] = [int(k) for k in np.flatnonzero(use)]
    report["yaw_edges"] = [float(v) for v in yaw_edges]
    if not use.any():
        return final, report

    def keep(bank: LandmarkRefiner) -> LandmarkRefiner:
        arrs = [np.where(use[:, None], b, f) for b, f in ((bank.mu, final.mu),
                                                          (bank.bias, final.bias))]
        w = np.where(use[:, None, None], bank.weights, final.weights)
        for arr in (*arrs, w):
            arr.setflags(write=False)
        return LandmarkRefiner(arrs[0], w, arrs[1], bank.alpha)

    return replace(final, banks=tuple(keep(b) for b in kept), centres=tuple(centres)), report
