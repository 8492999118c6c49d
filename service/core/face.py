"""The tracked CANDIDE-3 face: parameter layout, geometry and projection.

Parameter vector ``theta`` of length 27 (``N_PARAMS``)::

    [rx, ry, rz, tx, ty, scale,  su_0 .. su_13,  au_0 .. au_6]

Pose is the weak-perspective head pose (radians, pixels, pixels per model unit); ``su`` are
the 14 shape units of the file (static per person), ``au`` the seven tracked action units
(``ActionUnit`` order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .candide import TRACKED_AU_ROWS, Wireframe, rotation_matrix

__all__ = ["FaceGeometry", "N_POSE", "N_SU", "N_AU", "N_PARAMS", "SU", "AU", "POSE", "read_out"]

N_POSE = 6
N_SU = 14
N_AU = len(TRACKED_AU_ROWS)
N_PARAMS = N_POSE + N_SU + N_AU
POSE = slice(0, N_POSE)
SU = slice(N_POSE, N_POSE + N_SU)
AU = slice(N_POSE + N_SU, N_PARAMS)


_XYZ = np.arange(3)


def _ro(a: NDArray) -> NDArray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class FaceGeometry:
    """Dense bases of the wireframe, frozen and read-only.

    Attributes
    ----------
    mean : ndarray of shape (N, 3), float64
        Neutral vertices ``s_bar``.
    shape_basis : ndarray of shape (N, 3, 14), float64
    au_basis : ndarray of shape (N, 3, 7), float64
    faces : ndarray of shape (F, 3), int64
    """

    mean: NDArray[np.float64]
    shape_basis: NDArray[np.float64]
    au_basis: NDArray[np.float64]
    faces: NDArray[np.int64]

    def __post_init__(self) -> None:
        # one (3N, 21) basis: a single matrix-vector product per call (the per-frame path)
        n = self.mean.shape[0]
        both = np.concatenate([self.shape_basis, self.au_basis], axis=2).reshape(3 * n, -1)
        object.__setattr__(self, "_flat_mean", _ro(self.mean.reshape(-1)))
        object.__setattr__(self, "_flat_basis", _ro(both))
        object.__setattr__(self, "_n_su", self.shape_basis.shape[2])

    @classmethod
    def from_wireframe(cls, wf: Wireframe) -> FaceGeometry:
        """Build the dense bases from a parsed ``.wfm``."""
        return cls(
            mean=_ro(wf.vertices.astype(np.float64)),
            shape_basis=_ro(wf.shape_basis()),
            au_basis=_ro(wf.animation_basis()),
            faces=_ro(wf.faces),
        )

    def depth_scaled(self, k: float) -> FaceGeometry:
        """The geometry with every depth (``z``: the mean shape's and the units') times ``k``.

        CANDIDE-3's nose is about 0.87 as deep as MediaPipe FaceMesh's mean face, against
        the eye corners' distance (``BuildOptions.depth_scale``).
        """
        s = np.array([1.0, 1.0, float(k)])
        return FaceGeometry(
            mean=_ro(self.mean * s),
            shape_basis=_ro(self.shape_basis * s[None, :, None]),
            au_basis=_ro(self.au_basis * s[None, :, None]),
            faces=self.faces,
        )

    def subset(self, idx: NDArray[np.int64]) -> FaceGeometry:
        """The geometry restricted to the vertices ``idx`` (faces dropped)."""
        return FaceGeometry(
            mean=_ro(self.mean[idx]),
            shape_basis=_ro(self.shape_basis[idx]),
            au_basis=_ro(self.au_basis[idx]),
            faces=_ro(np.zeros((0, 3), np.int64)),
        )

    @property
    def n_vertices(self) -> int:
        """Number of vertices ``N``."""
        return int(self.mean.shape[0])

    def vertices(
        self, su: NDArray[np.float64], au: NDArray[np.float64], idx: NDArray[np.int64] | None = None
    ) -> NDArray[np.float64]:
        """Model-frame vertices ``s_bar + S su + A au``, shape ``(N, 3)`` (or ``(len(idx), 3)``)."""
        x = np.concatenate([su, au])
        if idx is None:
            return (self._flat_mean + self._flat_basis @ x).reshape(-1, 3)  # type: ignore[attr-defined]
        rows = (3 * np.asarray(idx)[:, None] + _XYZ).ravel()
        return (self._flat_mean[rows] + self._flat_basis[rows] @ x).reshape(-1, 3)  # type: ignore[attr-defined]

    def project(
        self, theta: NDArray[np.float64], idx: NDArray[np.int64] | None = None
    ) -> NDArray[np.float64]:
        """Project the face of ``theta`` (27,) to image pixels, shape ``(N, 2)``."""
        v = self.vertices(theta[SU], theta[AU], idx)
        return project_points(v, theta[:N_POSE])


def project_points(v: NDArray[np.float64], pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """Weak-perspective projection of model points ``(K, 3)`` with pose ``(6,)``."""
    rx, ry, rz, tx, ty, s = (float(p) for p in pose)
    rot = rotation_matrix(rx, ry, rz)
    # image x = s (R v)_x + tx, image y = -s (R v)_y + ty (y down), in one product
    a = rot[:2].T * np.array([s, -s])
    return v @ a + np.array([tx, ty])


@njit(cache=True, nogil=True, error_model="numpy")
def projection_rows(rx, ry, rz, s):  # noqa: D417
    """Rows 0 and 1 of ``Rz Ry Rx``, scaled by ``s`` and row 1 negated (image y points down).

    The weak-perspective projection of the compiled paths: image point ``(x, y)`` of model
    point ``v`` is ``(a00 v0 + a01 v1 + a02 v2 + tx, a10 v0 + a11 v1 + a12 v2 + ty)``.
    Returns ``(a00, a01, a02, a10, a11, a12)``.
    """
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    a00, a01, a02 = cz * cy * s, (cz * sy * sx - sz * cx) * s, (cz * sy * cx + sz * sx) * s
    a10, a11, a12 = sz * cy * -s, (sz * sy * sx + cz * cx) * -s, (sz * sy * cx - cz * sx) * -s
    return a00, a01, a02, a10, a11, a12


@njit(cache=True, nogil=True, error_model="numpy")
def read_out(th, flat_mean, flat_basis, anchors, offsets):  # noqa: D417
    """Vertices ``(N, 3)``, their projection ``(N, 2)`` and the markup head's points ``(P, 2)``.

    As ``FaceGeometry.vertices`` (the same BLAS product), ``project_points`` and
    ``MarkupHead.points`` (anchor vertex plus offset), in one call.
    """
    verts = (flat_mean + np.dot(flat_basis, th[N_POSE:])).reshape(-1, 3)
    tx, ty = th[3], th[4]
    a00, a01, a02, a10, a11, a12 = projection_rows(th[0], th[1], th[2], th[5])
    n = verts.shape[0]
    pts = np.empty((n, 2))
    for i in range(n):
        v0, v1, v2 = verts[i, 0], verts[i, 1], verts[i, 2]
        pts[i, 0] = v0 * a00 + v1 * a01 + v2 * a02 + tx
        pts[i, 1] = v0 * a10 + v1 * a11 + v2 * a12 + ty
    lms = np.empty((anchors.shape[0], 2))
    for j in range(anchors.shape[0]):
        i = anchors[j]
        v0 = verts[i, 0] + offsets[j, 0]
        v1 = verts[i, 1] + offsets[j, 1]
        v2 = verts[i, 2] + offsets[j, 2]
        lms[j, 0] = v0 * a00 + v1 * a01 + v2 * a02 + tx
        lms[j, 1] = v0 * a10 + v1 * a11 + v2 * a12 + ty
    return verts, pts, lms


#: iBUG-68 points that expression does not move: the eye corners, the nose bridge and tip.
#: (The nostrils and subnasale move with the upper lip raiser; the eyes' lids do not move
#: their corners.)
RIGID_LANDMARKS = np.array([36, 39, 42, 45, 27, 28, 29, 30], dtype=np.int64)
#: Rows of ``RIGID_LANDMARKS`` that are outer eye corners: a closing lid moves them in the
#: refined markup (BENCHMARKS.md, issue 10 session 10), so the rigid fit fades them out.
RIGID_OUTER_EYE_ROWS = np.array([0, 3], dtype=np.int64)
#: CANDIDE-3's nose tip stands 0.42 of the outer eye corners' distance in front of them,
#: MediaPipe FaceMesh's mean face's 0.48 (``out/mediapipe_canonical.json``, the mean mesh of
#: 600 training stills): the tracker's rigid pitch poses a neutral face this much deeper, so
#: that a nod reads as large as it is (BENCHMARKS.md, issue 10 session 11).
RIGID_DEPTH_SCALE = 1.15
#: Shape units a 2-D fit of the rigid points cannot tell from a pitch: the eyes' and the
#: nose's vertical positions (``candide3.wfm`` shape units 2 and 8). The tracker's rigid pitch
#: holds them at the population's mean (BENCHMARKS.md, issue 10 session 11).
PITCH_AMBIGUOUS_SU = np.array([2, 8], dtype=np.int64)


@njit(cache=True, nogil=True, error_model="numpy")
def _project_pose(p, model_pts, out):
    a00, a01, a02, a10, a11, a12 = projection_rows(p[0], p[1], p[2], p[5])
    for i in range(model_pts.shape[0]):
        v0, v1, v2 = model_pts[i, 0], model_pts[i, 1], model_pts[i, 2]
        out[2 * i] = v0 * a00 + v1 * a01 + v2 * a02 + p[3]
        out[2 * i + 1] = v0 * a10 + v1 * a11 + v2 * a12 + p[4]


@njit(cache=True, nogil=True, error_model="numpy")
def rigid_pose(model_pts, targets, p0, n_iter=8, weights=None):  # noqa: D417
    """Weak-perspective pose ``(6,)`` projecting ``model_pts`` ``(K, 3)`` onto ``targets``.

    Least squares over the ``(K, 2)`` targets, each point's two residuals weighted by
    ``weights[i]`` (``(K,)``, >= 0; None: all 1): Gauss-Newton with a small damping, from
    ``p0``.
    """
    k = model_pts.shape[0]
    w = np.ones(k) if weights is None else weights
    p = p0.copy()
    r = np.empty(2 * k)
    rh = np.empty(2 * k)
    jac = np.empty((2 * k, 6))
    for _ in range(n_iter):
        _project_pose(p, model_pts, r)
        for i in range(k):
            r[2 * i] -= targets[i, 0]
            r[2 * i + 1] -= targets[i, 1]
        for j in range(6):
            h = 1e-6 * max(1.0, abs(p[j]))
            q = p.copy()
            q[j] += h
            _project_pose(q, model_pts, rh)
            for i in range(k):
                jac[2 * i, j] = (rh[2 * i] - targets[i, 0] - r[2 * i]) / h
                jac[2 * i + 1, j] = (rh[2 * i + 1] - targets[i, 1] - r[2 * i + 1]) / h
        wj = jac.copy()
        for i in range(k):
            for j in range(6):
                wj[2 * i, j] *= w[i]
                wj[2 * i + 1, j] *= w[i]
        a = wj.T @ jac
        for j in range(6):
            a[j, j] *= 1.0 + 1e-3
        step = np.linalg.solve(a, wj.T @ r)
        p -= step
        if abs(step[0]) + abs(step[1]) + abs(step[2]) < 1e-7:
            break
    return p


def frontal_pitch_of(model_pts, person_pts):
    """The pitch ``model_pts`` ``(K, 3)`` read for ``person_pts`` ``(K, 3)`` seen frontally.

    ``person_pts`` are projected at pose zero and ``model_pts`` fitted to them
    (:func:`rigid_pose`): where two faces differ in shape, the same image reads as
    different pitches, and this is the difference.
    """
    k = person_pts.shape[0]
    front = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    flat = np.empty(2 * k)
    _project_pose(front, np.ascontiguousarray(person_pts, dtype=np.float64), flat)
    p = rigid_pose(np.ascontiguousarray(model_pts, dtype=np.float64), flat.reshape(k, 2),
                   front, 12)
    return float(p[0])


def rigid_model_points(th, flat_mean, flat_basis, anchors, offsets, au0, rows=RIGID_LANDMARKS):
    """Model-frame positions of markup points ``rows`` on the person's neutral face.

    The markup head's anchor vertex plus offset of each point, on the mesh with the shape
    units of ``th`` and the action units ``au0`` (the person's resting expression).
    """
    coeffs = np.array(th[N_POSE:], dtype=np.float64)
    coeffs[AU.start - N_POSE:AU.stop - N_POSE] = au0
    verts = (flat_mean + flat_basis @ coeffs).reshape(-1, 3)
    return verts[anchors[rows]] + offsets[rows]
