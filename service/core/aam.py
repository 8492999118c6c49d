"""The paper's active model (Ahlberg 2002), faithfully: the baseline tracking mode.

- The image under the mesh (without the upper head) is warped to a shape-free 40x42
  texture with a piecewise-affine warp whose pixel → triangle, barycentric table is
  precomputed once for the reference mesh.
- Textures are normalised (mean/DC and gain removed); PCA gives the eigentextures X.
- Residual ``r = j - x_bar - X X^T (j - x_bar)``.
- G is estimated by perturbing each parameter of each training adaptation over
  ±0.1 in 0.01 steps; ``U = -pinv(G)``.
- Search: ``dp = U r``; try steps 1, 0.5, 0.25 and keep the first that lowers the error;
  stop when none does.

The 13 parameters are the pose (in the pose-normalised update space of ``sdm``) and the
seven action units; the shape units stay at the population mean (the paper assumes the
person's shape is known).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from .face import AU, N_PARAMS, N_POSE, SU, FaceGeometry
from .sdm import apply_norm_delta

__all__ = [
    "WarpTable", "AamModel", "AamSearch", "train_aam", "make_warp_table", "warp_reference",
    "warp_fast", "pca", "search",
]

TEXTURE_W = 40
TEXTURE_H = 42
#: Vertices above this model y belong to the upper head (forehead, skull): not textured.
UPPER_HEAD_Y = 0.36
#: Parameters searched: 6 pose + 7 action units, as indices into theta.
SEARCH_PARAMS = np.r_[0:N_POSE, AU.start:AU.stop]


def _ro(a: NDArray) -> NDArray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class WarpTable:
    """Precomputed piecewise-affine warp of the reference mesh.

    Attributes
    ----------
    pixels : ndarray of shape (P, 2), int64
        ``(x, y)`` texture pixels inside the mesh.
    tri : ndarray of shape (P, 3), int64
        Vertex indices of the triangle covering each pixel.
    bary : ndarray of shape (P, 3), float64
        Barycentric coordinates of each pixel in its triangle.
    weights : ndarray of shape (P, N), float32
        Sparse-as-dense map from vertex positions to pixel source positions
        (``src = weights @ points``).
    faces : ndarray of shape (F, 3), int64
        The textured triangles (upper head removed).
    ref_points : ndarray of shape (N, 2), float64
        The reference mesh in texture pixels.
    """

    pixels: NDArray[np.int64]
    tri: NDArray[np.int64]
    bary: NDArray[np.float64]
    weights: NDArray[np.float32]
    faces: NDArray[np.int64]
    ref_points: NDArray[np.float64]


def make_warp_table(geom: FaceGeometry, su: NDArray[np.float64]) -> WarpTable:
    """Reference mesh (frontal neutral face) rasterised into the 40x42 texture."""
    v = geom.vertices(su, np.zeros(geom.au_basis.shape[2]))
    keep = [f for f in geom.faces if np.all(v[f, 1] < UPPER_HEAD_Y)]
    faces = np.array(keep, dtype=np.int64)
    used = np.unique(faces)
    xy = v[:, :2] * np.array([1.0, -1.0])
    lo = xy[used].min(0)
    hi = xy[used].max(0)
    k = min((TEXTURE_W - 1) / (hi[0] - lo[0]), (TEXTURE_H - 1) / (hi[1] - lo[1]))
    ref = (xy - lo) * k
    ref += (np.array([TEXTURE_W - 1, TEXTURE_H - 1]) - (hi - lo) * k) / 2
    ys, xs = np.mgrid[0:TEXTURE_H, 0:TEXTURE_W]
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    tri_of = np.full(len(pts), -1)
    bary = np.zeros((len(pts), 3))
    for fi, f in enumerate(faces):
        a, b, c = ref[f]
        m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        if abs(np.linalg.det(m)) < 1e-9:
            continue
        uv = np.linalg.solve(m, (pts - a).T).T
        lam = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
        inside = (lam >= -1e-9).all(1) & (tri_of < 0)
        tri_of[inside] = fi
        bary[inside] = lam[inside]
    sel = tri_of >= 0
    tri = faces[tri_of[sel]]
    w = np.zeros((sel.sum(), geom.n_vertices), np.float32)
    rows = np.arange(sel.sum())
    for j in range(3):
        np.add.at(w, (rows, tri[:, j]), bary[sel, j])
    return WarpTable(_ro(pts[sel].astype(np.int64)), _ro(tri), _ro(bary[sel]), _ro(w),
                     _ro(faces), _ro(ref))


def warp_fast(image: NDArray[np.uint8], table: WarpTable, points: NDArray[np.float64]) -> NDArray:
    """Shape-free texture of ``image`` under the mesh ``points`` (N, 2) (vectorised).

    Returns
    -------
    texture : ndarray of shape (P, C), float32
        Samples at the table's pixels (C = 1 for grey, 3 for BGR).
    """
    src = (table.weights @ points.astype(np.float32)).astype(np.float32)
    mx = src[:, 0].reshape(1, -1)
    my = src[:, 1].reshape(1, -1)
    out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(src.shape[0], -1).astype(np.float32)


def warp_reference(
    image: NDArray[np.uint8], table: WarpTable, points: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Slow per-pixel reference of :func:`warp_fast` (affine per triangle, bilinear)."""
    img = image.astype(np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    h, w = img.shape[:2]
    out = np.zeros((len(table.pixels), img.shape[2]))
    for i in range(len(table.pixels)):
        a, b, c = points[table.tri[i]]
        lam = table.bary[i]
        x, y = lam[0] * a + lam[1] * b + lam[2] * c
        x = min(max(x, 0.0), w - 1.0)
        y = min(max(y, 0.0), h - 1.0)
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
        fx, fy = x - x0, y - y0
        out[i] = ((img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy)
                  + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy)
    return out


def normalise(tex: NDArray) -> NDArray[np.float32]:
    """Remove the mean (DC) per channel and normalise the gain to unit RMS; flattens."""
    t = tex - tex.mean(0, keepdims=True)
    n = np.sqrt((t * t).mean()) + 1e-6
    return (t / n).ravel().astype(np.float32)


@dataclass(frozen=True)
class AamModel:
    """One colour variant of the paper's model (grey or RGB)."""

    colour: str
    table: WarpTable
    mean: NDArray[np.float32]  # (P*C,)
    basis: NDArray[np.float32]  # (P*C, n_modes), orthonormal columns
    update: NDArray[np.float32]  # U (13, P*C)
    su: NDArray[np.float64]
    info: dict = field(default_factory=dict)

    def prepare(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """The image in this model's colour (grey or BGR); convert once per frame."""
        if self.colour == "grey":
            return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image

    def texture(self, image: NDArray[np.uint8], geom: FaceGeometry,
                theta: NDArray[np.float64], *, prepared: bool = False) -> NDArray[np.float32]:
        """Normalised shape-free texture ``j`` of the image under ``theta``.

        ``prepared`` says the image already went through :meth:`prepare`.
        """
        img = image if prepared else self.prepare(image)
        return normalise(warp_fast(img, self.table, geom.project(theta)))

    def residual(self, j: NDArray[np.float32]) -> NDArray[np.float32]:
        """``r = j - x_bar - X X^T (j - x_bar)``."""
        d = j - self.mean
        return d - self.basis @ (self.basis.T @ d)


@dataclass(frozen=True)
class AamSearch:
    """Result of :func:`search`."""

    theta: NDArray[np.float64]
    error: float
    n_iters: int
    converged: bool
    ms_update: float = 0.0


def _delta(theta: NDArray[np.float64], dp: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.zeros(N_PARAMS)
    n[SEARCH_PARAMS] = dp
    return apply_norm_delta(theta, n)


def search(
    aam: AamModel, image: NDArray[np.uint8], geom: FaceGeometry, theta0: NDArray[np.float64],
    *, max_iters: int = 20, au_lo: NDArray | None = None, au_hi: NDArray | None = None,
) -> AamSearch:
    """The paper's search: ``dp = U r``, steps 1, 0.5, 0.25, until no step helps."""
    import time

    th = theta0.copy()
    image = aam.prepare(image)
    r = aam.residual(aam.texture(image, geom, th, prepared=True))
    e = float(r @ r)
    n_it = 0
    t_upd = 0.0
    converged = False
    for n_it in range(1, max_iters + 1):  # noqa: B007
        t0 = time.perf_counter()
        dp = (aam.update @ r).astype(np.float64)
        t_upd += time.perf_counter() - t0
        for k in (1.0, 0.5, 0.25):
            cand = _delta(th, k * dp)
            if au_lo is not None and au_hi is not None:
                cand[AU] = np.clip(cand[AU], au_lo, au_hi)
            r2 = aam.residual(aam.texture(image, geom, cand, prepared=True))
            e2 = float(r2 @ r2)
            if e2 < e:
                th, r, e = cand, r2, e2
                break
        else:
            converged = True
            break
    return AamSearch(th, e / len(r), n_it, converged, t_upd * 1e3)


def pca(samples: NDArray, n_modes: int) -> tuple[NDArray[np.float32], NDArray[np.float32], float]:
    """PCA of ``samples`` (n, d) through the n x n Gram matrix (n < d).

    Returns
    -------
    mean : ndarray of shape (d,), float32
    basis : ndarray of shape (d, n_modes), float32
        Orthonormal eigentextures, largest variance first.
    explained : float
        Fraction of the total variance the modes explain.
    """
    x = samples.astype(np.float64)
    mean = x.mean(0)
    xc = x - mean
    evals, evecs = np.linalg.eigh(xc @ xc.T)
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0, None)
    evecs = evecs[:, order[:n_modes]]
    basis = xc.T @ evecs / np.sqrt(np.maximum(evals[:n_modes], 1e-12))
    explained = float(evals[:n_modes].sum() / max(evals.sum(), 1e-12))
    return mean.astype(np.float32), basis.astype(np.float32), explained


def train_aam(
    crops: Sequence,
    geom: FaceGeometry,
    su_mean: NDArray[np.float64],
    rng: np.random.Generator,
    *,
    n_modes: int = 20,
    n_adaptations: int = 300,
    progress: Callable[[str], None] | None = None,
) -> dict[str, AamModel]:
    """Train the grey and RGB variants on (at most) ``n_adaptations`` training crops."""
    say = progress or (lambda m: None)
    table = make_warp_table(geom, su_mean)
    idx = rng.choice(len(crops), size=min(n_adaptations, len(crops)), replace=False)
    out: dict[str, AamModel] = {}
    steps = np.r_[-0.1:-0.0099:0.01, 0.01:0.1001:0.01]
    for colour in ("grey", "rgb"):
        probe = AamModel(colour, table, np.zeros(1, np.float32), np.zeros((1, 1), np.float32),
                         np.zeros((1, 1), np.float32), _ro(su_mean))

        def theta_of(c) -> NDArray[np.float64]:
            th = c.theta.copy()
            th[SU] = su_mean  # the paper's model assumes the (mean) shape
            return th

        texs = np.stack([probe.texture(crops[i].image, geom, theta_of(crops[i])) for i in idx])
        mean, basis, expl = pca(texs, n_modes)
        model = AamModel(colour, table, _ro(mean.astype(np.float32)), _ro(basis),
                         np.zeros((1, 1), np.float32), _ro(su_mean))
        g = np.zeros((len(mean), len(SEARCH_PARAMS)))
        for k, i in enumerate(idx):
            th = theta_of(crops[i])
            img = model.prepare(crops[i].image)
            r0 = model.residual(model.texture(img, geom, th, prepared=True))
            for pj in range(len(SEARCH_PARAMS)):
                for d in steps:
                    dp = np.zeros(len(SEARCH_PARAMS))
                    dp[pj] = d
                    r = model.residual(
                        model.texture(img, geom, _delta(th, dp), prepared=True))
                    g[:, pj] += (r - r0) / d
            if (k + 1) % 100 == 0:
                say(f"paper model ({colour}): G from {k + 1}/{len(idx)} adaptations")
        g /= len(idx) * len(steps)
        update = -np.linalg.pinv(g)
        out[colour] = AamModel(colour, table, model.mean, model.basis,
                               _ro(update.astype(np.float32)), _ro(su_mean),
                               {"variance_explained": expl, "n_modes": n_modes,
                                "n_adaptations": len(idx),
                                "g_column_norms": np.linalg.norm(g, axis=0).round(2).tolist()})
        say(f"paper model ({colour}): {n_modes} eigentextures explain {expl:.1%}")
    return out


def aam_to_arrays(paper: dict[str, AamModel]) -> tuple[dict[str, NDArray], dict]:
    """Flatten for ``save_model``."""
    arrays: dict[str, NDArray] = {}
    header: dict = {}
    first = next(iter(paper.values()))
    arrays["su"] = first.su
    for colour, m in paper.items():
        arrays[f"{colour}_mean"] = m.mean
        arrays[f"{colour}_basis"] = m.basis
        arrays[f"{colour}_update"] = m.update
        header[colour] = m.info
    return arrays, header


def aam_from_arrays(arrays: dict[str, NDArray], header: dict,
                    geom: FaceGeometry) -> dict[str, AamModel]:
    """Inverse of :func:`aam_to_arrays`."""
    table = make_warp_table(geom, arrays["su"])
    return {
        c: AamModel(c, table, arrays[f"{c}_mean"], arrays[f"{c}_basis"], arrays[f"{c}_update"],
                    arrays["su"], info)
        for c, info in header.items()
    }



