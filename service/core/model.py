"""The trained model: a frozen, read-only object shared by every tracker.

``build_model`` trains it from the annotated faces in the data directory;
``save_model``/``load_model`` store it as one ``.npz`` (arrays plus a JSON header);
``ensure_model`` loads the default model, building it first when it is absent.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .. import settings
from .adaptations import Adaptation, fit_dataset, make_crops, mean_shape, mirror_permutation
from .annotations import IBUG68, IMM58
from .candide import load_wfm
from .face import AU, N_AU, SU, FaceGeometry
from .features import FrameSpec, warm_up
from .sdm import SdmOptions, SdmStage, fit_ridge, perturb_start, to_grey, train_cascade

__all__ = [
    "ActiveModel",
    "BuildOptions",
    "build_model",
    "ensure_model",
    "load_model",
    "save_model",
    "default_model_path",
    "MODEL_FORMAT",
]

log = logging.getLogger(__name__)

MODEL_FORMAT = 2
DEFAULT_MODEL_NAME = settings.DEFAULT_MODEL_NAME


class ModelFormatError(ValueError):
    """The model file was written by another version of the trainer."""


def _ro(a: NDArray) -> NDArray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class QualityModel:
    """Linear estimate of the landmark error (fraction of IOD) from the final features."""

    mu: NDArray[np.float32]
    weights: NDArray[np.float32]
    bias: float

    def predict(self, phi: NDArray[np.float32]) -> float:
        """Predicted landmark error of the features ``phi`` (D,), at least 0."""
        return max(0.0, float((phi - self.mu) @ self.weights + self.bias))


@dataclass(frozen=True)
class ActiveModel:
    """Everything the trackers need, frozen; arrays are read-only.

    Attributes
    ----------
    geom : FaceGeometry
        The CANDIDE-3 bases.
    spec : FrameSpec
        Face frame and descriptor geometry.
    landmarks : ndarray of shape (K,), int64
        Vertices where descriptors are sampled.
    stages : tuple of SdmStage
        The descent cascade.
    quality : QualityModel
        Fit-error estimate.
    su_mean, su_sd : ndarray of shape (14,), float64
        Population statistics of the shape units over the training fits.
    au_lo, au_hi : ndarray of shape (7,), float64
        Range of the action units over the training fits (1st/99th percentiles).
    box_to_pose : ndarray of shape (3,), float64
        ``(dx, dy, k)``: a landmark box (centre, width) maps to ``tx = x + dx * w``,
        ``ty = y + dy * w``, ``scale = k * w``.
    error_threshold : float
        Fit-quality value above which a frame counts as badly fitted.
    info : dict
        Build summary (images used/rejected, timings, validation errors, data hash).
    paper : dict of str to AamModel, or None
        The paper's active model (``"grey"`` and ``"rgb"``) when built.
    heads : dict of str to MarkupHead
        Read-outs of the face as a landmark markup (``"ibug68"``, ``"imm58"``).
    skin : SkinModel or None
        The skin-colour model of the face finder (``detect.load_skin_model``), attached by
        :func:`load_model`.
    """

    geom: FaceGeometry
    spec: FrameSpec
    landmarks: NDArray[np.int64]
    stages: tuple[SdmStage, ...]
    quality: QualityModel
    su_mean: NDArray[np.float64]
    su_sd: NDArray[np.float64]
    au_lo: NDArray[np.float64]
    au_hi: NDArray[np.float64]
    box_to_pose: NDArray[np.float64]
    error_threshold: float
    info: dict = field(default_factory=dict)
    paper: object | None = None
    heads: dict = field(default_factory=dict)
    skin: object | None = None

    @property
    def lgeom(self) -> FaceGeometry:
        """Geometry of the descriptor landmarks (cached)."""
        cached = self.__dict__.get("_lgeom")
        if cached is None:
            cached = self.geom.subset(self.landmarks)
            object.__setattr__(self, "_lgeom", cached)
        return cached

    def pose_from_box(self, x: float, y: float, width: float, angle: float = 0.0) -> NDArray:
        """Start parameters ``(27,)`` for a face box (landmark-box convention)."""
        dx, dy, k = self.box_to_pose
        c, s = np.cos(angle), np.sin(angle)
        off = np.array([c * dx - s * dy, s * dx + c * dy]) * width
        th = np.zeros(self.geom.shape_basis.shape[2] + 6 + N_AU)
        th[:6] = [0.0, 0.0, -angle, x + off[0], y + off[1], k * width]
        th[SU] = self.su_mean
        return th


@dataclass(frozen=True)
class BuildOptions:
    """Options of :func:`build_model`."""

    seed: int = 0
    n_workers: int = 2
    sdm: SdmOptions = SdmOptions()
    spec: FrameSpec = FrameSpec()
    paper: bool = True
    person_filter: Callable[[str], bool] | None = None  # keep only these persons (CV folds)
    fits: tuple | None = None  # precomputed (accepted, rejected) from fit_dataset


def _landmark_vertices() -> NDArray[np.int64]:
    return np.unique(np.concatenate([IBUG68.vertices, IMM58.vertices])).astype(np.int64)


def _box_to_pose(adaptations: list[Adaptation]) -> NDArray[np.float64]:
    """Least-squares ``(dx, dy, k)`` from landmark boxes to the fitted pose."""
    from .detect import landmark_box

    rows_x, rows_y, rows_s = [], [], []
    for ad in adaptations:
        b = landmark_box(ad.ann.points)
        rows_x.append((ad.theta[3] - b.x) / b.width)
        rows_y.append((ad.theta[4] - b.y) / b.width)
        rows_s.append(ad.theta[5] / b.width)
    return np.array([np.median(rows_x), np.median(rows_y), np.median(rows_s)])


def _cached_fits(data: Path, wfm: Path, anns, n_workers: int, progress):
    """``fit_dataset`` with an on-disk cache keyed by the markups and the fitting code."""
    import pickle

    from . import annotations as ann_mod
    from . import fitting

    h = hashlib.sha256()
    for src in (fitting.__file__, ann_mod.__file__, wfm):
        h.update(Path(src).read_bytes())
    for a in anns:
        h.update(str(a.image_path).encode())
        h.update(np.round(a.points, 3).tobytes())
    cache = settings.model_dir() / "cache" / f"fits-{h.hexdigest()[:16]}.pkl"
    if cache.exists():
        try:
            with cache.open("rb") as f:
                return pickle.load(f)
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError):
            log.warning("ignoring unreadable fit cache %s", cache)
    res = fit_dataset(data, wfm, n_workers=n_workers, progress=progress, anns=anns)
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp")
    with tmp.open("wb") as f:
        pickle.dump(res, f)
    tmp.replace(cache)
    return res


def _data_hash(adaptations: list[Adaptation]) -> str:
    h = hashlib.sha256()
    for ad in adaptations:
        h.update(str(ad.ann.image_path.name).encode())
        h.update(np.round(ad.ann.points, 2).tobytes())
    return h.hexdigest()[:16]


def build_model(
    data_dir: Path | None = None,
    options: BuildOptions = BuildOptions(),
    *,
    progress: Callable[[str], None] | None = None,
) -> ActiveModel:
    """Train the default model from the annotated faces of ``data_dir``.

    Parameters
    ----------
    data_dir : Path, optional
        Research data directory (``settings.data_dir()`` when omitted).
    options : BuildOptions
    progress : callable, optional
        Receives human-readable progress lines.
    """
    say = progress or (lambda msg: None)
    data = Path(data_dir) if data_dir else settings.data_dir()
    wfm = data / "candide3" / "candide3.wfm"
    t0 = time.perf_counter()
    geom = FaceGeometry.from_wireframe(load_wfm(wfm))
    rng = np.random.default_rng(options.seed)

    from .annotations import iter_dataset

    anns = list(iter_dataset(data)) if options.fits is None else (
        [ad.ann for ad in options.fits[0]] + [a for a, _ in options.fits[1]])
    if options.person_filter is not None:
        anns = [a for a in anns if options.person_filter(a.person)]
    if not anns:
        raise ValueError(f"no annotated faces under {data / 'faces'}")

    def fit_progress(k: int, n: int) -> None:
        if k % 100 == 0 or k == n:
            say(f"fitting CANDIDE-3 to annotations: {k}/{n}")

    if options.fits is not None:
        keep = {id(a) for a in anns}
        accepted = [ad for ad in options.fits[0] if id(ad.ann) in keep]
        rejected = [(a, w) for a, w in options.fits[1] if id(a) in keep]
    else:
        accepted, rejected = _cached_fits(data, wfm, anns, options.n_workers, fit_progress)
    t_fit = time.perf_counter() - t0
    say(f"fits: {len(accepted)} accepted, {len(rejected)} rejected ({t_fit:.0f} s)")
    reasons: dict[str, int] = {}
    for _, why in rejected:
        key = why.split(" ")[0]
        reasons[key] = reasons.get(key, 0) + 1
    su = np.stack([a.theta[SU] for a in accepted])
    au = np.stack([a.theta[AU] for a in accepted])
    su_mean = mean_shape(accepted)
    perm = mirror_permutation(geom)
    crops = make_crops(accepted, rng=rng, mirror_perm=perm)
    greys = [to_grey(c.image) for c in crops]
    say(f"training crops: {len(crops)} (with mirrored faces)")
    t1 = time.perf_counter()
    landmarks = _landmark_vertices()
    stages, report, (x_final, err_final) = train_cascade(
        greys, [c.theta for c in crops], [c.person for c in crops], geom, options.spec,
        landmarks, su_mean, options.sdm, rng, eval_vertices=IBUG68.vertices, progress=say,
    )
    t_sdm = time.perf_counter() - t1
    quality, threshold = _train_quality(greys, crops, geom, options.spec, landmarks, stages,
                                        x_final, err_final, su_mean, rng)
    say(f"fit-quality threshold: {threshold:.3f}")
    paper = None
    t_paper = 0.0
    if options.paper:
        from .aam import train_aam

        t2 = time.perf_counter()
        paper = train_aam(crops, geom, su_mean, rng, progress=say)
        t_paper = time.perf_counter() - t2
    from .markup import train_markup_head

    heads = {}
    for mk in ("ibug68", "imm58"):
        ads = [a for a in accepted if a.ann.markup.name == mk]
        if ads:
            heads[mk] = train_markup_head(mk, geom, [a.theta for a in ads],
                                          [a.ann.points for a in ads])
    info = {
        "format": MODEL_FORMAT,
        "n_images": len(anns),
        "n_used": len(accepted),
        "n_rejected": len(rejected),
        "rejected_reasons": reasons,
        "n_crops": len(crops),
        "fit_residual_median": float(np.median([a.residual for a in accepted])),
        "sdm_report": report,
        "seconds": {"fit": round(t_fit, 1), "sdm": round(t_sdm, 1), "paper": round(t_paper, 1),
                    "total": round(time.perf_counter() - t0, 1)},
        "data_hash": _data_hash(accepted),
        "built": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if paper is not None:
        info["paper_variance_explained"] = {
            c: m.info.get("variance_explained") for c, m in paper.items()
        }
    return ActiveModel(
        geom=geom,
        spec=options.spec,
        landmarks=_ro(landmarks),
        stages=tuple(stages),
        quality=quality,
        su_mean=_ro(su_mean),
        su_sd=_ro(su.std(0)),
        au_lo=_ro(np.percentile(au, 1, axis=0)),
        au_hi=_ro(np.percentile(au, 99, axis=0)),
        box_to_pose=_ro(_box_to_pose(accepted)),
        error_threshold=threshold,
        info=info,
        paper=paper,
        heads=heads,
    )


def _train_quality(
    greys, crops, geom, spec, landmarks, stages, x_final, err_final, su_mean, rng
) -> tuple[QualityModel, float]:
    """Regress the true landmark error from the last stage's features; add far-off starts.

    The far-off starts (half to one face width away, much too small or large) run through
    the cascade like any start, and are labelled with their true error after it.
    """
    from .sdm import _point_error, run_cascade

    lgeom = geom.subset(landmarks)
    neg_x = []
    neg_y = []
    for i in rng.choice(len(crops), size=min(len(crops), 1500), replace=False):
        th = perturb_start(crops[i].theta, su_mean, rng, track=False, calibrated=False)
        # shift by 0.5-1 face widths, or shrink/grow strongly: a wrong place
        ang = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(0.45, 1.0) * th[5]
        th[3] += np.cos(ang) * dist
        th[4] += np.sin(ang) * dist
        th[5] *= float(np.exp(rng.choice([-1, 1]) * rng.uniform(0.35, 0.7)))
        th_end, phi = run_cascade(greys[i], lgeom, spec, stages, th)
        neg_x.append(phi)
        neg_y.append(_point_error(geom, th_end[None], crops[i].theta[None], IBUG68.vertices))
    x = np.concatenate([x_final, np.stack(neg_x)])
    y = np.minimum(np.concatenate([err_final, np.array(neg_y)]), 0.5)[:, None]
    mu, w, b = fit_ridge(x.astype(np.float32), y, 1.0)
    q = QualityModel(_ro(mu), _ro(w[:, 0]), float(b[0]))
    pred_pos = (x_final - mu) @ w[:, 0] + b[0]
    # threshold: above 99% of converged training fits
    good = err_final < 0.08
    thr = float(np.percentile(pred_pos[good], 99)) if good.any() else 0.15
    return q, thr


# -- storage --------------------------------------------------------------------------------


def save_model(model: ActiveModel, path: Path) -> None:
    """Write ``model`` to ``path`` (``.npz``), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, NDArray] = {
        "geom_mean": model.geom.mean,
        "geom_shape": model.geom.shape_basis,
        "geom_au": model.geom.au_basis,
        "geom_faces": model.geom.faces,
        "landmarks": model.landmarks,
        "su_mean": model.su_mean,
        "su_sd": model.su_sd,
        "au_lo": model.au_lo,
        "au_hi": model.au_hi,
        "box_to_pose": model.box_to_pose,
        "q_mu": model.quality.mu,
        "q_w": model.quality.weights,
    }
    for name, head in model.heads.items():
        arrays[f"head_{name}_anchors"] = head.anchors
        arrays[f"head_{name}_offsets"] = head.offsets
    for k, st in enumerate(model.stages):
        arrays[f"stage{k}_mu"] = st.mu
        arrays[f"stage{k}_w"] = st.weights
        arrays[f"stage{k}_b"] = st.bias
    header = {
        "format": MODEL_FORMAT,
        "spec": model.spec.__dict__,
        "n_stages": len(model.stages),
        "alphas": [st.alpha for st in model.stages],
        "q_bias": model.quality.bias,
        "error_threshold": model.error_threshold,
        "info": model.info,
        "paper": model.paper is not None,
        "heads": sorted(model.heads),
    }
    if model.paper is not None:
        from .aam import aam_to_arrays

        pa, ph = aam_to_arrays(model.paper)
        arrays.update({f"paper_{k}": v for k, v in pa.items()})
        header["paper_header"] = ph
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def load_model(path: Path, *, with_skin: bool = True) -> ActiveModel:
    """Load a model written by :func:`save_model`.

    With ``with_skin`` the skin-colour model of the face finder is attached too (built into
    the model directory on first use).

    Raises
    ------
    ValueError
        When the file is not a facetrack model or has another format version.
    """
    path = Path(path)
    try:
        z = np.load(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read model {path}: {exc}") from exc
    with z:
        if "header" not in z:
            raise ValueError(f"{path} is not a facetrack model")
        header = json.loads(bytes(z["header"]).decode())
        if header.get("format") != MODEL_FORMAT:
            raise ModelFormatError(
                f"{path}: model format {header.get('format')}, need {MODEL_FORMAT}"
                " (rebuild with `facetrack model build`)")
        a = {k: _ro(z[k]) for k in z.files if k != "header"}
    geom = FaceGeometry(a["geom_mean"], a["geom_shape"], a["geom_au"], a["geom_faces"])
    stages = tuple(
        SdmStage(a[f"stage{k}_mu"], a[f"stage{k}_w"], a[f"stage{k}_b"], header["alphas"][k])
        for k in range(header["n_stages"])
    )
    paper = None
    if header.get("paper"):
        from .aam import aam_from_arrays

        paper = aam_from_arrays({k[6:]: v for k, v in a.items() if k.startswith("paper_")},
                                header["paper_header"], geom)
    from .markup import MarkupHead

    heads = {n: MarkupHead(n, a[f"head_{n}_anchors"], a[f"head_{n}_offsets"])
             for n in header.get("heads", [])}
    warm_up()  # compile (or load the cached) feature kernels now, not on the first frame
    return ActiveModel(
        geom=geom,
        spec=FrameSpec(**header["spec"]),
        landmarks=a["landmarks"],
        stages=stages,
        quality=QualityModel(a["q_mu"], a["q_w"], header["q_bias"]),
        su_mean=a["su_mean"],
        su_sd=a["su_sd"],
        au_lo=a["au_lo"],
        au_hi=a["au_hi"],
        box_to_pose=a["box_to_pose"],
        error_threshold=header["error_threshold"],
        info=header["info"],
        paper=paper,
        heads=heads,
        skin=_skin_model() if with_skin else None,
    )


def _skin_model():
    from .detect import load_skin_model

    return load_skin_model()


def default_model_path(model_dir: Path | None = None) -> Path:
    """Where the default model lives (``settings.model_dir() / default.npz``)."""
    return settings.default_model_path(model_dir)


def ensure_model(
    model_dir: Path | None = None,
    data_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> ActiveModel:
    """Load the default model, building it from ``data_dir`` first when absent."""
    path = default_model_path(model_dir)
    say = progress or (lambda m: print(m, file=sys.stderr, flush=True))
    if path.exists():
        try:
            return load_model(path)
        except ModelFormatError as exc:
            say(f"{exc}: rebuilding")
    else:
        say(f"model {path} not found: building it from {data_dir or settings.data_dir()}")
    model = build_model(data_dir, progress=say)
    save_model(model, path)
    say(f"model saved to {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return replace(model, skin=_skin_model())
