"""Skin-colour statistics: Gaussian mixtures fitted by EM and a per-pixel likelihood-ratio LUT.

Ahlberg (2002), Section 4, starts the tracker from a skin-colour blob. This module holds the
colour model only; blob extraction and the face box live in :mod:`service.core.detect`.

The model is a pair of Gaussian mixtures in a chosen colour space (:class:`ColourSpace`), one
for skin and one for non-skin, each fitted by EM (:func:`fit_gmm`). Per frame, nothing is
evaluated: the log-likelihood ratio ``log p(c | skin) - log p(c | non-skin)`` is precomputed
once for every colour of a 6-bit-per-channel BGR cube (``64**3`` bins, 1 MiB of float32) and
looked up by integer indexing. Because the table is indexed by quantised BGR, the per-frame cost
is the same whatever the colour space, and no colour conversion runs per frame.

Training pixels (:func:`skin_training_pixels`) are the UCI Skin Segmentation pixels plus skin
sampled inside the cheek and nose polygons of annotated iBUG-68 faces (HELEN train crops), and
non-skin from the same crops away from the face. Fitted models are derived artefacts: they live
under :func:`service.settings.model_dir` and are built on demand
(:func:`service.core.detect.load_skin_model`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .. import settings
from .annotations import load_pts

__all__ = [
    "ColourSpace",
    "Gmm",
    "SkinModel",
    "fit_gmm",
    "to_colour_space",
    "lut_index",
    "skin_training_pixels",
    "default_model_path",
    "face_skin_pixels",
    "uci_pixels",
    "LUT_BITS",
]

#: Bits kept per BGR channel in the lookup table.
LUT_BITS = 6
_LUT_SHIFT = 8 - LUT_BITS
_LUT_SIDE = 1 << LUT_BITS
#: Format version of the saved ``.npz`` (bump when the fields change).
_FORMAT_VERSION = 1
_LOG_2PI = float(np.log(2.0 * np.pi))


class ColourSpace(StrEnum):
    """Colour spaces the mixtures can live in (features computed from BGR in 0..255)."""

    CBCR = "cbcr"  # (Cb, Cr) of ITU-R BT.601 YCbCr as OpenCV computes it, 0..255
    RG = "rg"  # normalised chromaticity (R, G) / (R + G + B), scaled to 0..255
    YCBCR = "ycbcr"  # (Y, Cb, Cr), 3-D: keeps brightness


def to_colour_space(bgr: NDArray, space: ColourSpace | str) -> NDArray[np.float64]:
    """Map BGR colours to the features of ``space``.

    Parameters
    ----------
    bgr : ndarray of shape (N, 3), any real dtype
        Colours in OpenCV channel order, values 0..255.
    space : ColourSpace or str

    Returns
    -------
    ndarray of shape (N, D), float64
        ``D = 2`` for ``cbcr`` and ``rg``, ``3`` for ``ycbcr``.
    """
    c = np.asarray(bgr, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"colours must have shape (N, 3) in BGR order, got {c.shape}")
    b, g, r = c[:, 0], c[:, 1], c[:, 2]
    space = ColourSpace(space)
    if space is ColourSpace.RG:
        s = b + g + r + 1e-6
        return np.stack([255.0 * r / s, 255.0 * g / s], axis=1)
    y = 0.299 * r + 0.587 * g + 0.114 * b
    cr = (r - y) * 0.713 + 128.0
    cb = (b - y) * 0.564 + 128.0
    if space is ColourSpace.CBCR:
        return np.stack([cb, cr], axis=1)
    return np.stack([y, cb, cr], axis=1)


@dataclass(frozen=True)
class Gmm:
    """A Gaussian mixture with full covariances.

    Attributes
    ----------
    weights : ndarray of shape (K,), float64
        Mixing weights, summing to 1.
    means : ndarray of shape (K, D), float64
    covariances : ndarray of shape (K, D, D), float64
        Symmetric positive definite.
    """

    weights: NDArray[np.float64]
    means: NDArray[np.float64]
    covariances: NDArray[np.float64]

    def __post_init__(self) -> None:
        w = np.array(self.weights, dtype=np.float64)
        m = np.array(self.means, dtype=np.float64)
        c = np.array(self.covariances, dtype=np.float64)
        if w.ndim != 1 or m.ndim != 2 or c.ndim != 3:
            raise ValueError("Gmm needs weights (K,), means (K, D), covariances (K, D, D)")
        k, d = m.shape
        if w.shape != (k,) or c.shape != (k, d, d):
            raise ValueError(
                f"inconsistent Gmm shapes: weights {w.shape}, means {m.shape}, "
                f"covariances {c.shape}"
            )
        for a in (w, m, c):
            a.flags.writeable = False
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "means", m)
        object.__setattr__(self, "covariances", c)

    @property
    def n_components(self) -> int:
        """Number of components ``K``."""
        return int(self.weights.shape[0])

    @property
    def n_dims(self) -> int:
        """Feature dimension ``D``."""
        return int(self.means.shape[1])

    def component_log_pdf(self, x: NDArray) -> NDArray[np.float64]:
        """``log w_k + log N(x; mu_k, C_k)`` for every sample and component.

        Parameters
        ----------
        x : ndarray of shape (N, D)

        Returns
        -------
        ndarray of shape (N, K), float64
        """
        return _component_log_pdf(
            np.asarray(x, np.float64), self.weights, self.means, self.covariances
        )

    def log_pdf(self, x: NDArray) -> NDArray[np.float64]:
        """Mixture log density ``log p(x)``.

        Parameters
        ----------
        x : ndarray of shape (N, D)

        Returns
        -------
        ndarray of shape (N,), float64
        """
        return _logsumexp(self.component_log_pdf(x))


def _logsumexp(a: NDArray[np.float64]) -> NDArray[np.float64]:
    m = a.max(axis=1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return (m + np.log(np.exp(a - m).sum(axis=1, keepdims=True)))[:, 0]


def _component_log_pdf(
    x: NDArray[np.float64], w: NDArray, mu: NDArray, cov: NDArray
) -> NDArray[np.float64]:
    n, d = x.shape
    out = np.empty((n, w.shape[0]))
    chol = np.linalg.cholesky(cov)  # (K, D, D)
    for k in range(w.shape[0]):
        diff = x - mu[k]
        # Solve L z = diff^T; squared Mahalanobis distance is |z|^2.
        z = np.linalg.solve(chol[k], diff.T)
        maha = np.einsum("ij,ij->j", z, z)
        logdet = 2.0 * np.log(np.diag(chol[k])).sum()
        with np.errstate(divide="ignore"):
            out[:, k] = np.log(w[k]) - 0.5 * (d * _LOG_2PI + logdet + maha)
    return out


def fit_gmm(
    x: NDArray,
    n_components: int,
    rng: np.random.Generator,
    *,
    max_iter: int = 200,
    tol: float = 1e-5,
    reg: float = 1e-3,
) -> Gmm:
    """Fit a full-covariance Gaussian mixture by expectation-maximisation.

    Initialised by k-means++ seeding (drawn from ``rng``) and one hard assignment; a component
    that loses its support is re-seeded at a random sample.

    Parameters
    ----------
    x : ndarray of shape (N, D)
        Samples, ``N >= n_components``.
    n_components : int
    rng : numpy.random.Generator
    max_iter : int
        Most EM iterations.
    tol : float
        Stop when the mean log-likelihood per sample improves by less than this.
    reg : float
        Added to the covariance diagonals, as a fraction of the mean data variance
        (keeps the covariances positive definite on quantised data).

    Returns
    -------
    Gmm
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < n_components or n_components < 1:
        raise ValueError(
            f"fit_gmm needs samples of shape (N, D) with N >= n_components >= 1, "
            f"got {x.shape} and n_components={n_components}"
        )
    if not np.all(np.isfinite(x)):
        raise ValueError("fit_gmm: samples contain NaN or inf")
    n, d = x.shape
    eye = np.eye(d) * (reg * float(x.var(axis=0).mean()) + 1e-12)

    # k-means++ seeding.
    centres = [x[rng.integers(n)]]
    d2 = ((x - centres[0]) ** 2).sum(axis=1)
    for _ in range(1, n_components):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1.0 / n)
        centres.append(x[rng.choice(n, p=p)])
        d2 = np.minimum(d2, ((x - centres[-1]) ** 2).sum(axis=1))
    c = np.array(centres)
    labels = ((x[:, None, :] - c[None, :, :]) ** 2).sum(axis=2).argmin(axis=1)
    resp = np.zeros((n, n_components))
    resp[np.arange(n), labels] = 1.0

    prev = -np.inf
    w = mu = cov = None
    for _ in range(max_iter):
        # M step.
        nk = resp.sum(axis=0)
        dead = nk < max(2.0, 1e-6 * n)
        if np.any(dead):
            for j in np.flatnonzero(dead):
                resp[:, j] = 0.0
                resp[rng.integers(n, size=max(d + 1, 10)), j] = 1.0
            nk = resp.sum(axis=0)
        w = nk / nk.sum()
        mu = (resp.T @ x) / nk[:, None]
        cov = np.empty((n_components, d, d))
        for k in range(n_components):
            diff = x - mu[k]
            cov[k] = (resp[:, k, None] * diff).T @ diff / nk[k] + eye
        # E step.
        lp = _component_log_pdf(x, w, mu, cov)
        ll = _logsumexp(lp)
        resp = np.exp(lp - ll[:, None])
        mean_ll = float(ll.mean())
        if mean_ll - prev < tol:
            break
        prev = mean_ll
    assert w is not None and mu is not None and cov is not None
    return Gmm(w, mu, cov)


def lut_index(image_bgr: NDArray[np.uint8]) -> NDArray[np.intp]:
    """Flat LUT index of every pixel: ``(b >> 2) << 12 | (g >> 2) << 6 | (r >> 2)``.

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3), uint8

    Returns
    -------
    ndarray of shape (H, W), intp
    """
    q = (image_bgr >> _LUT_SHIFT).astype(np.intp)
    return (q[..., 0] << (2 * LUT_BITS)) | (q[..., 1] << LUT_BITS) | q[..., 2]


def _bin_centres() -> NDArray[np.float64]:
    """BGR colour at the centre of every LUT bin, in LUT order, shape ``(64**3, 3)``."""
    v = (np.arange(_LUT_SIDE) << _LUT_SHIFT) + ((1 << _LUT_SHIFT) - 1) / 2.0
    b, g, r = np.meshgrid(v, v, v, indexing="ij")
    return np.stack([b.ravel(), g.ravel(), r.ravel()], axis=1)


@dataclass(frozen=True)
class SkinModel:
    """Skin / non-skin colour mixtures and their precomputed log-likelihood-ratio table.

    Immutable and shared read-only by all sessions (every array has ``writeable = False``).
    Build with :meth:`fit`, or :meth:`load` a saved one.

    Attributes
    ----------
    space : ColourSpace
    skin, nonskin : Gmm
        Class-conditional colour densities.
    lut : ndarray of shape (64**3,), float32
        ``log p(c | skin) - log p(c | non-skin)`` at the centre of each 6-bit BGR bin,
        indexed by :func:`lut_index`.
    box_gain : ndarray of shape (3,), float64
        Blob-ellipse → face-box calibration used by :func:`service.core.detect.detect_skin`:
        ``(width gain, height gain, centre shift)``: box width = gain * 4 * minor-axis
        standard deviation, height likewise on the major axis, and the centre moves by
        ``shift * major sd`` along the face's down direction. ``(1, 1, 0)`` when uncalibrated.
    """

    space: ColourSpace
    skin: Gmm
    nonskin: Gmm
    lut: NDArray[np.float32]
    box_gain: NDArray[np.float64] = dataclasses.field(
        default_factory=lambda: np.array([1.0, 1.0, 0.0])
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "space", ColourSpace(self.space))
        lut = np.array(self.lut, dtype=np.float32).ravel()
        if lut.shape != (_LUT_SIDE**3,):
            raise ValueError(f"lut must have {_LUT_SIDE**3} entries, got {lut.shape}")
        gain = np.array(self.box_gain, dtype=np.float64).ravel()
        if gain.shape != (3,) or not np.all(np.isfinite(gain)) or np.any(gain[:2] <= 0):
            raise ValueError(f"box_gain must be 3 finite values with positive gains, got {gain}")
        if self.skin.n_dims != self.nonskin.n_dims:
            raise ValueError("skin and non-skin mixtures must share the feature dimension")
        lut.flags.writeable = False
        gain.flags.writeable = False
        object.__setattr__(self, "lut", lut)
        object.__setattr__(self, "box_gain", gain)

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_mixtures(
        cls, space: ColourSpace | str, skin: Gmm, nonskin: Gmm, box_gain: NDArray | None = None
    ) -> SkinModel:
        """Build the lookup table for two given mixtures.

        Parameters
        ----------
        space : ColourSpace or str
        skin, nonskin : Gmm
        box_gain : ndarray of shape (3,), optional

        Returns
        -------
        SkinModel
        """
        feats = to_colour_space(_bin_centres(), space)
        lut = (skin.log_pdf(feats) - nonskin.log_pdf(feats)).astype(np.float32)
        gain = np.array([1.0, 1.0, 0.0]) if box_gain is None else box_gain
        return cls(ColourSpace(space), skin, nonskin, lut, gain)

    @classmethod
    def fit(
        cls,
        skin_bgr: NDArray,
        nonskin_bgr: NDArray,
        rng: np.random.Generator,
        *,
        space: ColourSpace | str = ColourSpace.CBCR,
        n_skin: int = 4,
        n_nonskin: int = 8,
        max_samples: int = 30_000,
    ) -> SkinModel:
        """Fit both mixtures by EM and precompute the table.

        Parameters
        ----------
        skin_bgr, nonskin_bgr : ndarray of shape (N, 3), uint8 or float
            Training colours (BGR, 0..255).
        rng : numpy.random.Generator
            Used for subsampling and EM seeding.
        space : ColourSpace or str
        n_skin, n_nonskin : int
            Mixture components per class.
        max_samples : int
            Each class is subsampled to at most this many pixels.

        Returns
        -------
        SkinModel
        """
        fits = []
        for pix, k in ((skin_bgr, n_skin), (nonskin_bgr, n_nonskin)):
            pix = np.asarray(pix)
            if pix.ndim != 2 or pix.shape[1] != 3:
                raise ValueError(f"training pixels must have shape (N, 3) BGR, got {pix.shape}")
            if pix.shape[0] > max_samples:
                pix = pix[rng.choice(pix.shape[0], max_samples, replace=False)]
            fits.append(fit_gmm(to_colour_space(pix, space), k, rng))
        return cls.from_mixtures(space, fits[0], fits[1])

    # -- evaluation ---------------------------------------------------------------------------
    def log_ratio(self, bgr: NDArray) -> NDArray[np.float64]:
        """Direct (slow) log-likelihood ratio of colours, the oracle for the table.

        Parameters
        ----------
        bgr : ndarray of shape (N, 3)

        Returns
        -------
        ndarray of shape (N,), float64
        """
        f = to_colour_space(bgr, self.space)
        return self.skin.log_pdf(f) - self.nonskin.log_pdf(f)

    def log_ratio_image(self, image_bgr: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Per-pixel log-likelihood ratio by table lookup.

        Parameters
        ----------
        image_bgr : ndarray of shape (H, W, 3), uint8

        Returns
        -------
        ndarray of shape (H, W), float32
        """
        if (
            not isinstance(image_bgr, np.ndarray)
            or image_bgr.dtype != np.uint8
            or image_bgr.ndim != 3
            or image_bgr.shape[2] != 3
        ):
            raise ValueError(
                "image must be a BGR uint8 array of shape (H, W, 3), got "
                f"{getattr(image_bgr, 'dtype', type(image_bgr))} {getattr(image_bgr, 'shape', '')}"
            )
        return self.lut[lut_index(image_bgr)]

    def with_box_gain(self, box_gain: NDArray) -> SkinModel:
        """Return a copy with another blob → box calibration (the table is shared)."""
        return SkinModel(self.space, self.skin, self.nonskin, self.lut, np.asarray(box_gain))

    # -- persistence --------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write the model as ``.npz`` (mixtures, table and calibration)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {
            "version": np.array(_FORMAT_VERSION),
            "space": np.array(str(self.space)),
            "lut": self.lut,
            "box_gain": self.box_gain,
        }
        for name, g in (("skin", self.skin), ("nonskin", self.nonskin)):
            arrays[f"{name}_weights"] = g.weights
            arrays[f"{name}_means"] = g.means
            arrays[f"{name}_covariances"] = g.covariances
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> SkinModel:
        """Read a model written by :meth:`save`.

        Raises
        ------
        ValueError
            If the file is not a skin model of this format version.
        """
        with np.load(Path(path), allow_pickle=False) as z:
            if "version" not in z or int(z["version"]) != _FORMAT_VERSION:
                raise ValueError(f"{path} is not a skin model of format {_FORMAT_VERSION}")
            g = {
                name: Gmm(z[f"{name}_weights"], z[f"{name}_means"], z[f"{name}_covariances"])
                for name in ("skin", "nonskin")
            }
            return cls(
                ColourSpace(str(z["space"])), g["skin"], g["nonskin"], z["lut"], z["box_gain"]
            )


# -- training data ----------------------------------------------------------------------------

#: Cheek and nose polygons in iBUG-68 indices (0-based): below the eyes, beside the nose,
#: above the mouth corners; the nose from the bridge to the tip. Shrunk towards their centroid
#: before sampling so no eye, brow, lip or background pixel gets in.
_SKIN_POLYGONS_IBUG68: tuple[tuple[int, ...], ...] = (
    (1, 2, 3, 4, 48, 31, 40, 41, 36),  # subject's right cheek (image left)
    (15, 14, 13, 12, 54, 35, 47, 46, 45),  # subject's left cheek
    (27, 42, 35, 31, 39),  # nose
)


def _shrink(poly: NDArray[np.float64], factor: float) -> NDArray[np.float64]:
    c = poly.mean(axis=0)
    return c + factor * (poly - c)


def face_skin_pixels(
    image_bgr: NDArray, points68: NDArray, rng: np.random.Generator, n_max: int = 200
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """Skin pixels inside the cheek/nose polygons, and non-skin pixels away from the face.

    Non-skin pixels come from outside the landmark box grown by 30% to the sides and above,
    and not from the band below it (neck, shoulders).

    Parameters
    ----------
    image_bgr : ndarray of shape (H, W, 3), uint8
    points68 : ndarray of shape (68, 2)
        iBUG-68 points, 0-based pixels.
    rng : numpy.random.Generator
    n_max : int
        Most pixels returned per class.

    Returns
    -------
    skin, nonskin : ndarray of shape (n, 3), uint8
    """
    h, w = image_bgr.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    for idx in _SKIN_POLYGONS_IBUG68:
        poly = _shrink(points68[list(idx)], 0.7)
        cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 1)
    ys, xs = np.nonzero(mask)
    skin = image_bgr[ys, xs]
    x0, y0 = points68.min(axis=0)
    x1, y1 = points68.max(axis=0)
    bw, bh = x1 - x0, y1 - y0
    gx0, gx1, gy0 = x0 - 0.3 * bw, x1 + 0.3 * bw, y0 - 0.3 * bh
    yy, xx = np.mgrid[0:h, 0:w]
    inside = (xx >= gx0) & (xx <= gx1) & (yy >= gy0)  # grown box and everything below it
    ys, xs = np.nonzero(~inside)
    nonskin = image_bgr[ys, xs]
    out = []
    for pix in (skin, nonskin):
        if pix.shape[0] > n_max:
            pix = pix[rng.choice(pix.shape[0], n_max, replace=False)]
        out.append(pix)
    return out[0], out[1]


def _is_grey(image_bgr: NDArray, tol: float = 3.0) -> bool:
    """Tell whether the image has (almost) no chroma: mean ``|Cb-128| + |Cr-128| < tol``."""
    ycc = cv2.cvtColor(image_bgr[::4, ::4], cv2.COLOR_BGR2YCrCb).astype(np.float32)
    return float(np.abs(ycc[..., 1:] - 128.0).sum(axis=-1).mean()) < tol


def uci_pixels(data_dir: Path | None = None) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """Read the UCI Skin Segmentation pixels (``B G R label``, 1 = skin).

    Returns
    -------
    skin, nonskin : ndarray of shape (N, 3), uint8
        BGR colours.
    """
    root = settings.data_dir() if data_dir is None else data_dir
    path = root / "faces" / "skin_uci_segmentation" / "Skin_NonSkin.txt"
    a = np.loadtxt(path, dtype=np.int64)
    if a.ndim != 2 or a.shape[1] != 4:
        raise ValueError(f"{path}: expected 4 columns B G R label")
    bgr = a[:, :3].astype(np.uint8)
    return bgr[a[:, 3] == 1], bgr[a[:, 3] == 2]


def face_crop_files(data_dir: Path | None = None, subset: str = "helen_train") -> list[Path]:
    """Sorted ``.jpg`` files of one ``ibug68_crops`` subset (each has a ``.pts`` beside it)."""
    root = settings.data_dir() if data_dir is None else data_dir
    return sorted((root / "faces" / "ibug68_crops" / subset).glob("*.jpg"))


def skin_training_pixels(
    rng: np.random.Generator,
    *,
    data_dir: Path | None = None,
    n_faces: int = 400,
    n_per_face: int = 150,
    use_faces: bool = True,
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """A-priori skin and non-skin colours: UCI pixels plus annotated HELEN-train faces.

    Parameters
    ----------
    rng : numpy.random.Generator
    data_dir : Path, optional
        Defaults to :func:`service.settings.data_dir`.
    n_faces : int
        HELEN-train crops sampled (``ibug68_crops/helen_train``); 0 or ``use_faces=False`` for
        UCI only.
    n_per_face : int
        Pixels per class and face.
    use_faces : bool

    Returns
    -------
    skin, nonskin : ndarray of shape (N, 3), uint8
    """
    skin, nonskin = uci_pixels(data_dir)
    skins, nonskins = [skin], [nonskin]
    if use_faces and n_faces > 0:
        files = face_crop_files(data_dir, "helen_train")
        pick = rng.choice(len(files), min(n_faces, len(files)), replace=False)
        for i in sorted(pick):
            img = cv2.imread(str(files[i]), cv2.IMREAD_COLOR)
            if img is None or _is_grey(img):
                continue  # a grey photo's skin has no chroma and would teach "grey is skin"
            s, ns = face_skin_pixels(
                img, load_pts(files[i].with_suffix(".pts"), one_based=False), rng, n_per_face
            )
            skins.append(s)
            nonskins.append(ns)
        # Balance the classes' sources: as many UCI non-skin pixels as face-background ones,
        # so the backgrounds of real photos are not outvoted by UCI's random pixels.
        n_bg = sum(a.shape[0] for a in nonskins[1:])
        if 0 < n_bg < nonskin.shape[0]:
            nonskins[0] = nonskin[rng.choice(nonskin.shape[0], n_bg, replace=False)]
    return np.concatenate(skins), np.concatenate(nonskins)


def default_model_path(space: ColourSpace | str = ColourSpace.CBCR) -> Path:
    """Where :func:`service.core.detect.load_skin_model` keeps the model for ``space``."""
    return settings.model_dir() / f"skin_{ColourSpace(space)}_v{_FORMAT_VERSION}.npz"
