"""Markup heads: the tracked CANDIDE-3 face read out as a landmark markup (iBUG-68, IMM-58).

CANDIDE-3's vertices are not where annotators put their points (brow points sit on the
brow's upper edge, jaw points on the silhouette, ...). A head maps each markup point to an
anchor vertex plus a constant 3D offset in the model frame, learnt by least squares over
the training adaptations, so the tracker can report the markup's own points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .candide import rotation_matrix
from .face import AU, N_POSE, SU, FaceGeometry, project_points

__all__ = ["MarkupHead", "train_markup_head"]


@dataclass(frozen=True)
class MarkupHead:
    """Anchor vertex and model-frame offset of each markup point."""

    name: str
    anchors: NDArray[np.int64]  # (P,)
    offsets: NDArray[np.float64]  # (P, 3)

    def points(self, geom: FaceGeometry, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """Markup points ``(P, 2)`` in image pixels for parameters ``theta`` (27,)."""
        v = geom.vertices(theta[SU], theta[AU], self.anchors) + self.offsets
        return project_points(v, theta[:N_POSE])


def train_markup_head(
    name: str,
    geom: FaceGeometry,
    thetas: Sequence[NDArray[np.float64]],
    points: Sequence[NDArray[np.float64]],
    *,
    ridge: float = 1e-3,
) -> MarkupHead:
    """Learn a head from fitted parameters and the annotated points of the same images.

    Parameters
    ----------
    name : str
    geom : FaceGeometry
    thetas : sequence of ndarray of shape (27,)
    points : sequence of ndarray of shape (P, 2)
        The markup of each image, 0-based pixels.
    ridge : float
        Ridge on the offsets (model units squared).
    """
    th = np.stack(thetas)
    q = np.stack(points)  # (n, P, 2)
    n, n_pts, _ = q.shape
    proj = np.stack([geom.project(t) for t in th])  # (n, N, 2)
    scale = th[:, 5][:, None, None]
    # anchor: the vertex with the smallest mean normalised distance to the point
    d = np.linalg.norm(proj[:, :, None, :] - q[:, None, :, :], axis=3) / scale  # (n, N, P)
    anchors = np.argmin(np.median(d, axis=0), axis=0).astype(np.int64)
    offsets = np.zeros((n_pts, 3))
    # image residual r = s * R[:2] o * (1, -1): solve for o per point over all images
    rows = []
    for t in th:
        r = rotation_matrix(*t[:3])[:2] * t[5]
        r[1] *= -1.0
        rows.append(r)
    a = np.stack(rows)  # (n, 2, 3)
    ata = np.einsum("nij,nik->jk", a, a) + ridge * np.eye(3) * np.mean(th[:, 5] ** 2) * n
    for k in range(n_pts):
        res = q[:, k, :] - proj[:, anchors[k], :]  # (n, 2)
        atb = np.einsum("nij,ni->j", a, res)
        offsets[k] = np.linalg.solve(ata, atb)
    anchors.setflags(write=False)
    offsets.setflags(write=False)
    return MarkupHead(name, anchors, offsets)
