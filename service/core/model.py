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
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .. import settings
from .adaptations import (
    Adaptation,
    _geometry,
    fit_dataset,
    make_crops,
    mean_shape,
    mirror_permutation,
)
from .annotations import IBUG68, IMM58
from .face import AU, N_AU, SU, FaceGeometry
from .features import FrameSpec, warm_up
from .refine import JOINT_GROUPS, JointMaps, LandmarkRefiner
from .sdm import (
    SdmOptions,
    SdmStage,
    fit_ridge,
    perturb_start,
    to_grey,
    train_cascade,
    training_start,
)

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

MODEL_FORMAT = 6
DEFAULT_MODEL_NAME = settings.DEFAULT_MODEL_NAME


class ModelFormatError(ValueError):
    """The model file was written by another version of the trainer."""


def _ro(a: NDArray) -> NDArray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def last_repeated(stages, extra: int) -> tuple[SdmStage, ...]:
    """``stages`` with the last one applied ``extra`` more times (the same object)."""
    stages = tuple(stages)
    return stages + (stages[-1],) * extra


@dataclass(frozen=True)
class QualityModel:
    """Linear estimate of the landmark error (fraction of IOD) from the final features.

    With ``log_target`` the regression predicts the logarithm of the 68-point markup error
    and :meth:`predict` returns its exponential. ``n_extra`` trailing inputs are the lengths
    of the landmark refinement's corrections (frame pixels), one per markup point.
    """

    mu: NDArray[np.float32]
    weights: NDArray[np.float32]
    bias: float
    log_target: bool = False
    n_extra: int = 0

    @cached_property
    def _split(self) -> tuple[NDArray[np.float32], NDArray[np.float32], float]:
        d = len(self.weights) - self.n_extra
        off = float(self.bias - self.mu.astype(np.float64) @ self.weights.astype(np.float64))
        return (np.ascontiguousarray(self.weights[:d]), np.ascontiguousarray(self.weights[d:]),
                off)

    def predict(self, phi: NDArray[np.float32], extra: NDArray | None = None) -> float:
        """Predicted landmark error of the features ``phi`` (D,) (and ``extra``), >= 0."""
        w_phi, w_extra, off = self._split
        v = float(phi @ w_phi) + off
        if self.n_extra:
            v += float(np.asarray(extra, np.float32) @ w_extra)
        if self.log_target:
            return float(np.exp(min(v, 5.0)))
        return max(0.0, v)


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
        The descent cascade, trained from tracking starts (the previous frame's pose).
    detect_stages : tuple of SdmStage, or None
        A second cascade, trained from detection starts only (a frontal face at a box's loose
        position and size): the first pass of a fit from a detection, which the main
        cascade then finishes (``Tracker._fit_from``). None in older models, whose one
        cascade was trained on both kinds of start.
    quality : QualityModel
        Fit-error estimate.
    su_mean, su_sd : ndarray of shape (14,), float64
        Population statistics of the shape units over the training fits.
    au_lo, au_hi : ndarray of shape (7,), float64
        Range of the action units over the training fits (1st/99th percentiles).
    au_min, au_max : ndarray of shape (7,), float64, or None
        Their whole range over the training fits: what the tracker clips a fit's units to
        (the 99th percentile of the jaw drop, 0.94, is half a wide-open mouth's 1.6). None in
        older models: the tracker clips to ``au_lo``, ``au_hi`` then.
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
    refiner : LandmarkRefiner or None
        Local correction of the iBUG-68 read-out (``refine.py``).
    fine, fine_spec, fine_points : LandmarkRefiner, FrameSpec, ndarray of int64; or None
        A second correction of the refined points ``fine_points`` (iBUG-68 indices) on a face
        frame of its own, at a higher resolution than the cascade's
        (:func:`refine.fine_pass`).
    pitch_au : ndarray of shape (7,), float64, or None
        The pitch (radians) the fit reads per unit of each action unit while the head does not
        move, measured on renders (:func:`learn_pitch_coupling`); the tracker reports the pitch
        less this share of the units' change from the person's neutral face.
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
    refiner: LandmarkRefiner | None = None
    fine: LandmarkRefiner | None = None
    fine_spec: FrameSpec | None = None
    fine_points: NDArray[np.int64] | None = None
    pitch_au: NDArray[np.float64] | None = None
    au_min: NDArray[np.float64] | None = None
    au_max: NDArray[np.float64] | None = None
    detect_stages: tuple[SdmStage, ...] | None = None

    def iterated_stages(self, extra: int, detect: bool = False) -> tuple[SdmStage, ...]:
        """The stages with the last one ``extra`` more times (one tuple per call's arguments).

        ``detect``: the detection cascade's stages (:attr:`detect_stages`).
        """
        cache = self.__dict__.setdefault("_iterated", {})
        got = cache.get((extra, detect))
        if got is None:
            st = self.detect_stages if detect else self.stages
            if st is None:
                raise ValueError("this model has no detection cascade")
            got = cache[(extra, detect)] = last_repeated(st, extra)
        return got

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


#: The fine refinement's face frame: 1.5x the cascade frame's resolution over the region of
#: the 68 points (x -0.64..0.64, y -0.39..0.86 model units, plus a descriptor's half-width),
#: SURF's gradient sums in 4x4 cells of 4 px (BENCHMARKS.md, issue 10 session 7: 100 px per
#: unit and orientation bins were 0.0004 better on held-out faces, for twice the time).
FINE_POINTS: tuple[int, ...] = tuple(range(68))
FINE_SPEC = FrameSpec(size=120, ref_scale=75.0, centre_y=-0.235, n_bins=4, clip=1.0,
                      kind="gradient")


@dataclass(frozen=True)
class BuildOptions:
    """Options of :func:`build_model`."""

    seed: int = 0
    n_workers: int = 2
    #: the main cascade; its starts are all "tracking" ones since session 12 (format 5): a
    #: cascade trained on the previous frame's pose alone tracks the real clips 6-9 % closer
    #: to the peers than one trained on both kinds of start (BENCHMARKS.md, issue 10). Three
    #: stages since session 13: from such starts a fourth learnt nothing (its ridge strength
    #: the grid's largest, its validation error unchanged), and a frame costs a stage less
    sdm: SdmOptions = SdmOptions(track_fraction=1.0, n_stages=3)
    #: the detection cascade (``ActiveModel.detect_stages``; None: none, the main cascade is
    #: then trained as ``sdm`` says and fits detections alone): detection starts only, its
    #: first two stages' descriptor cells two cells apart (they reach twice as far)
    detect_sdm: SdmOptions | None = SdmOptions(track_fraction=0.0, stage_dilations=(2, 2))
    #: the fit-quality estimate also learns from this many fits of the detection path (a
    #: detection start through the detection cascade, then the main one): the main cascade's
    #: own samples all start near the truth, so alone they teach it too narrow a range
    quality_detect_fits: int = 3000
    spec: FrameSpec = FrameSpec()
    paper: bool = True
    person_filter: Callable[[str], bool] | None = None  # keep only these persons (CV folds)
    fits: tuple | None = None  # precomputed (accepted, rejected) from fit_dataset
    degrade_fraction: float = 0.5  # crops given video-phone degradations (adaptations.degrade)
    expression_fraction: float = 0.3  # crops re-rendered with other action units, same pose
    #: the re-rendered crops' markup moves with the warp (``synth.warp_points``), so the
    #: landmark refinements train on them too
    expression_points: bool = True
    refine: bool = True  # train the local landmark refinement (refine.py)
    #: the second, finer refinement's own face frame (None: no second refinement)
    fine_spec: FrameSpec | None = FINE_SPEC
    fine_points: tuple[int, ...] = FINE_POINTS  # the iBUG-68 points the fine stage corrects
    #: both refinements also get maps per range of the fitted yaw (radians), blended
    refine_yaw_edges: tuple[float, ...] = (-0.2, 0.2)
    #: the refinements' joint maps (``refine.JointMaps``) over these groups of points, trained
    #: on what the per-point maps leave (empty: none); the fine one's only when it corrects
    #: all 68 points. After the first refinement's joint maps, the fine one's learn nothing
    #: (validation 1.800 -> 1.800 px, BENCHMARKS.md issue 10 session 14), so it has none.
    refine_joint: tuple[tuple[int, ...], ...] = JOINT_GROUPS
    fine_joint: tuple[tuple[int, ...], ...] = ()
    #: training crops' pixels per model unit (the data's faces go up to ~100: the fine frame's
    #: 75 needs crops that have it; the cascade frame's 50 is cut from them by pyrDown)
    crop_scale: tuple[float, float] = (28.0, 110.0)
    #: faces whose inner lips part by more than ``open_mouth_gap`` (:func:`open_mouth_gap`)
    #: are cut ``open_mouth_copies`` times (each a crop of its own: scale, degradation,
    #: re-render, cascade starts). They are 3 % of the training markups and 8 % of the held-out
    #: ones, where they make half of the failed fits. Measured at 6 (BENCHMARKS.md, issue 10
    #: session 9): a third fewer failed held-out stills, the open mouths 0.091 -> 0.074, but
    #: the closed ones and the synthetic video 2-4 % worse; off (1) by default
    open_mouth_gap: float = 0.2
    open_mouth_copies: int = 1
    #: faces whose fit is rejected for its residual alone (over ``MAX_FIT_RESIDUAL``, up to
    #: this; 0: none) train the two landmark refinements, never the cascades: their markup
    #: is the refinements' target, their poor fit only where the cascade's starts are drawn
    #: (:func:`_rare_samples`). Most are wide-open mouths and strong yaws, which the
    #: cascades' labels cannot hold (accepting them into the cascades' training cost the
    #: typical face: session 9). 163 faces at 0.15. Each is cut ``rare_copies`` times (with
    #: its mirror image); 3 copies cost the closed mouths more than the open ones gained
    #: (BENCHMARKS.md, issue 10, session 15)
    rare_residual: float = 0.15
    rare_copies: int = 1
    #: the refinements also train on this many fits of the detection path (one per crop
    #: drawn, :func:`_detect_samples`), beside the main cascade's tracking samples, which
    #: all start near the truth: a detection's fit (every still, every re-acquisition) is
    #: further off
    refine_detect_fits: int = 4000
    max_images: int | None = None  # a seeded subsample of the faces (quick experiments)
    #: CANDIDE-3's depths (the mean shape's and every unit's z) are multiplied by this before
    #: the fits and everything after them (``FaceGeometry.depth_scaled``). CANDIDE-3's nose
    #: tip stands 0.42 of the outer eye corners' distance in front of them, MediaPipe
    #: FaceMesh's mean face's 0.48; a flatter face reads a turn or a nod as a larger angle.
    depth_scale: float = 1.0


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


def _cached_fits(data: Path, wfm: Path, anns, n_workers: int, progress,
                 depth_scale: float = 1.0, max_residual: float | None = None):
    """``fit_dataset`` with an on-disk cache keyed by the markups, fitting code and limits."""
    import pickle

    from . import adaptations, fitting
    from . import annotations as ann_mod

    h = hashlib.sha256()
    for src in (fitting.__file__, ann_mod.__file__, wfm):
        h.update(Path(src).read_bytes())
    h.update(repr((adaptations.MAX_FIT_RESIDUAL, adaptations.MIN_IOD)).encode())
    if max_residual is not None:
        h.update(repr(("max_residual", float(max_residual))).encode())
    if depth_scale != 1.0:
        h.update(repr(("depth_scale", float(depth_scale))).encode())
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
    res = fit_dataset(data, wfm, n_workers=n_workers, progress=progress, anns=anns,
                      depth_scale=depth_scale, max_residual=max_residual)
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
    geom = _geometry(str(wfm), options.depth_scale)  # the fits' own
    rng = np.random.default_rng(options.seed)

    from .annotations import iter_dataset

    anns = list(iter_dataset(data)) if options.fits is None else (
        [ad.ann for ad in options.fits[0]] + [a for a, _ in options.fits[1]])
    if options.person_filter is not None:
        anns = [a for a in anns if options.person_filter(a.person)]
    if options.max_images is not None and len(anns) > options.max_images:
        keep_idx = np.sort(np.random.default_rng(options.seed + 1).choice(
            len(anns), options.max_images, replace=False))
        anns = [anns[i] for i in keep_idx]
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
        accepted, rejected = _cached_fits(data, wfm, anns, options.n_workers, fit_progress,
                                          options.depth_scale)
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
    opened = [ad for ad in accepted if open_mouth_gap(ad.ann) > options.open_mouth_gap]
    crops = make_crops(accepted + opened * max(0, options.open_mouth_copies - 1), rng=rng,
                       mirror_perm=perm, scale_range=options.crop_scale)
    n_expr = 0
    if options.expression_fraction > 0:
        crops, n_expr = _expression_crops(crops, geom, au, options.expression_fraction, rng,
                                          options.expression_points)
    crops, n_deg = _degraded(crops, options.degrade_fraction, rng)
    greys = [to_grey(c.image) for c in crops]
    say(f"training crops: {len(crops)} (with mirrored faces; {n_expr} re-rendered with other "
        f"action units, {n_deg} degraded; {len(opened)} open-mouth faces cut "
        f"{options.open_mouth_copies} times)")
    from .markup import train_markup_head

    heads = {}
    for mk in ("ibug68", "imm58"):
        ads = [a for a in accepted if a.ann.markup.name == mk]
        if ads:
            heads[mk] = train_markup_head(mk, geom, [a.theta for a in ads],
                                          [a.ann.points for a in ads])
    t1 = time.perf_counter()
    landmarks = _landmark_vertices()
    samples: dict = {}
    thetas, persons = [c.theta for c in crops], [c.person for c in crops]  # both cascades'
    detect_stages, detect_report = None, None
    if options.detect_sdm is not None:
        # first, and with its own generator: the main cascade and the refinements are the
        # same with or without it, and its training memory is freed before theirs
        detect_stages, detect_report, _ = train_cascade(
            greys, thetas, persons, geom, options.spec, landmarks, su_mean, options.detect_sdm,
            np.random.default_rng([options.seed, 1]), eval_vertices=IBUG68.vertices,
            progress=say)
    stages, report, (x_final, err_final) = train_cascade(
        greys, thetas, persons, geom, options.spec, landmarks, su_mean, options.sdm, rng,
        eval_vertices=IBUG68.vertices, progress=say, samples_out=samples,
    )
    t_sdm = time.perf_counter() - t1  # both cascades
    refiner, refine_report = None, None
    fine, fine_report = None, None
    head = heads.get("ibug68")
    extra: list[dict] = []
    if options.refine and head is not None:
        lgeom = geom.subset(landmarks)
        extra = [ex for ex in (
            _rare_samples(data, wfm, rejected, options, geom, perm, su_mean, lgeom, stages,
                          samples, crops, say),
            _detect_samples(greys, crops, options, lgeom, stages, detect_stages, su_mean,
                            samples, options.refine_detect_fits, say)) if ex is not None]
        refiner, refine_report, pos = _train_refiner(greys, crops, geom, options.spec, head,
                                                     samples, rng, options.refine_yaw_edges,
                                                     options.refine_joint, extra)
        say(f"landmark refinement: alpha {refine_report['alpha']}, val "
            f"{refine_report['val_px_before']:.2f} -> {refine_report['val_px_after']:.2f} px"
            f"{_banks_note(refine_report)}")
        if options.fine_spec is not None:
            fine, fine_report = _train_fine(greys, crops, geom, options.spec, options.fine_spec,
                                            head, refiner, samples, pos,
                                            np.asarray(options.fine_points, np.int64),
                                            options.refine_yaw_edges, options.fine_joint, extra)
            say(f"fine refinement: alpha {fine_report['alpha']}, val "
                f"{fine_report['val_px_before']:.2f} -> {fine_report['val_px_after']:.2f} px"
                f"{_banks_note(fine_report)} (its frame's pixels)")
        quality, threshold, q_report = _train_quality_markup(
            greys, crops, geom, options.spec, landmarks, stages, x_final, samples, pos, su_mean,
            rng, head, refiner, detect_stages, np.random.default_rng([options.seed, 2]),
            options.quality_detect_fits)
    else:
        quality, threshold = _train_quality(greys, crops, geom, options.spec, landmarks,
                                            stages, x_final, err_final, su_mean, rng)
        q_report = None
    del samples
    say(f"fit-quality threshold: {threshold:.3f}" + ("" if q_report is None else ", val Spearman "
        + ", ".join(f"{k} {v:.2f}" for k, v in quality_spearmans(q_report).items())))
    paper = None
    t_paper = 0.0
    if options.paper:
        from .aam import train_aam

        t2 = time.perf_counter()
        paper = train_aam(crops, geom, su_mean, rng, progress=say)
        t_paper = time.perf_counter() - t2
    info = {
        "format": MODEL_FORMAT,
        "n_images": len(anns),
        "n_used": len(accepted),
        "n_rejected": len(rejected),
        "rejected_reasons": reasons,
        "n_crops": len(crops),
        "fit_residual_median": float(np.median([a.residual for a in accepted])),
        "sdm_report": report,
        "detect_sdm_report": detect_report,
        "refine_report": refine_report,
        "fine_report": fine_report,
        "quality_report": q_report,
        "n_degraded": n_deg,
        "n_open_mouth": len(opened),
        "n_expression_rendered": n_expr,
        "sources": _count_sources(accepted),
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
        detect_stages=None if detect_stages is None else tuple(detect_stages),
        quality=quality,
        su_mean=_ro(su_mean),
        su_sd=_ro(su.std(0)),
        au_lo=_ro(np.percentile(au, 1, axis=0)),
        au_hi=_ro(np.percentile(au, 99, axis=0)),
        au_min=_ro(au.min(0)),
        au_max=_ro(au.max(0)),
        box_to_pose=_ro(_box_to_pose(accepted)),
        error_threshold=threshold,
        info=info,
        paper=paper,
        heads=heads,
        refiner=refiner,
        fine=fine,
        fine_spec=options.fine_spec if fine is not None else None,
        fine_points=_ro(np.asarray(options.fine_points, np.int64)) if fine is not None else None,
    )


def _banks_note(report: dict) -> str:
    joint = ("" if "val_px_after_joint" not in report else
             f", with the joint maps: {report['val_px_after_joint']:.2f} px")
    return _yaw_note(report) + joint


def _yaw_note(report: dict) -> str:
    if "val_px_after_banks" not in report:
        return ""
    return f" (per yaw range: {report['val_px_after_banks']:.2f} px)"


def _expression_crops(crops, geom, au_fits, fraction, rng, move_points=False):
    """Re-render a share of the crops with changed action units and the same pose.

    The mesh's texture is warped from the fitted action units to new ones
    (``synth.render_expression``); the label is the same pose and shape with the new units.
    So the cascade sees expressions change while the head does not move: pitch is not what
    explains a smile. The changes are drawn per unit (each moved with probability 0.6, by
    a normal step of 0.35) and kept within the 2nd-98th percentiles of the fits. With
    ``move_points`` a crop's markup points move with the warp (``synth.warp_points``);
    without, re-rendered crops carry none.
    """
    from .synth import render_expression, warp_points

    lo, hi = np.percentile(au_fits, 2, axis=0), np.percentile(au_fits, 98, axis=0)
    n = 0
    out = list(crops)
    for i, c in enumerate(crops):
        if rng.random() >= fraction:
            continue
        th = c.theta.copy()
        step = rng.normal(0.0, 0.35, len(lo)) * (rng.random(len(lo)) < 0.6)
        th[AU] = np.clip(c.theta[AU] + step, np.minimum(lo, c.theta[AU]),
                         np.maximum(hi, c.theta[AU]))
        src, dst = geom.project(c.theta), geom.project(th)
        img = render_expression(c.image, geom.faces, src, dst)
        pts = (warp_points(c.points, geom.faces, src, dst)
               if move_points and c.points is not None else None)
        out[i] = replace(c, image=img, theta=th, points=pts)
        n += 1
    return out, n


def open_mouth_gap(ann) -> float:
    """How far the inner lips part, over the IOD; 0 for other markups.

    The distance between the means of the upper (iBUG 61-63) and the lower inner lip (65-67).
    """
    if ann.markup.name != "ibug68":
        return 0.0
    p = ann.points
    return float(np.linalg.norm(p[65:68].mean(0) - p[61:64].mean(0)) / ann.iod)


def _count_sources(adaptations: list[Adaptation]) -> dict[str, int]:
    out: dict[str, int] = {}
    for a in adaptations:
        out[a.ann.source] = out.get(a.ann.source, 0) + 1
    return out


#: Training samples (cascade starts of iBUG-68 crops) the refinement and quality models use.
_REFINE_SAMPLES = 14000
#: ridge strengths the fit-quality estimate chooses from (by its validation rank correlation)
_QUALITY_ALPHAS = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)


def _readout(head, geom, theta, frame, spec, refiner=None):
    """iBUG-68 read-out (crop pixels) of ``theta``; refined, with a refiner.

    Returns the points and, with a refiner, the lengths of its corrections (frame pixels;
    None without one).
    """
    p = head.points(geom, theta)
    if refiner is None:
        return p, None
    maps, aff = frame
    return refiner.refine(maps, spec, aff, p, float(theta[1]))


def _point_samples(maps, spec, aff, points, truth):
    """One training row of a refinement: descriptors at ``points`` and their targets.

    The descriptors are read at ``points`` (image pixels) on a frame's ``maps``; the targets
    are ``truth - points`` in that frame's pixels (``aff``: image -> frame).
    """
    from .features import sample_descriptors

    lin, t = aff[:, :2], aff[:, 2]
    pf = points @ lin.T + t
    return sample_descriptors(maps, spec, pf), (truth @ lin.T + t) - pf


def _train_refiner(greys, crops, geom, spec, head, samples, rng, yaw_edges=(), joint=(),
                   extra=()):
    """Train the landmark refinement on the cascade's final training samples (iBUG crops).

    ``extra`` adds more sets of samples after the cascade's (:func:`_rare_samples`,
    :func:`_detect_samples`).
    """
    from .refine import train_refiner

    idx = np.array([j for j, i in enumerate(samples["img"]) if crops[i].points is not None])
    if len(idx) > _REFINE_SAMPLES:
        idx = np.sort(rng.choice(idx, _REFINE_SAMPLES, replace=False))
    rows, is_val, yaw = _refine_rows(greys, crops, samples, idx, extra)
    desc = np.empty((len(rows), 68, spec.desc_len), np.float32)
    target = np.empty((len(rows), 68, 2))
    for r, (_, (maps, aff), th, pts) in enumerate(rows):
        desc[r], target[r] = _point_samples(maps, spec, aff, head.points(geom, th), pts)
    refiner, report = train_refiner(desc, target, is_val, yaw=yaw, yaw_edges=yaw_edges,
                                    joint_groups=joint)
    for ex in extra:
        report[f"n_{ex['kind']}"] = len(ex["img"])
    return refiner, report, idx


def _refine_rows(greys, crops, samples, idx, extra):
    """The refinements' training rows and their validation flags and fitted yaws.

    A row is ``(grey crop, (maps, affine), final theta, markup)``: the cascade's samples
    ``idx`` first, then every sample of each ``extra`` set.
    """
    rows = [(greys[samples["img"][j]], samples["frames"][j], samples["theta"][j],
             crops[samples["img"][j]].points) for j in idx]
    is_val, yaw = samples["is_val"][idx], samples["theta"][idx][:, 1]
    for ex in extra:
        rows += [(ex["greys"][i], fr, th, ex["points"][i])
                 for i, th, fr in zip(ex["img"], ex["theta"], ex["frames"], strict=True)]
        is_val = np.concatenate([is_val, ex["is_val"]])
        yaw = np.concatenate([yaw, ex["theta"][:, 1]])
    return rows, is_val, yaw


def _detection_fit(grey, theta_gt, su_mean, rng, lgeom, spec, detect_stages, stages):
    """One fit of the detection path, as ``Tracker._fit_from`` makes it.

    A detector start (``perturb_start``; the person's shape units, fixed, in half the
    fits) through ``detect_stages``, then ``stages`` from its pose with the units reset
    (``Tracker._start``). Returns ``run_cascade``'s theta, last features and frame.
    """
    from .sdm import run_cascade

    fixed = bool(rng.random() < 0.5)
    th = perturb_start(theta_gt, su_mean, rng, track=False, calibrated=fixed)
    su0 = th[SU].copy()
    th = run_cascade(grey, lgeom, spec, detect_stages, th, fixed_su=fixed)[0]
    th[SU], th[AU] = su0, 0.0
    return run_cascade(grey, lgeom, spec, stages, th, fixed_su=fixed, return_frame=True)


def _rare_samples(data, wfm, rejected, options, geom, perm, su_mean, lgeom, stages, samples,
                  crops, say) -> dict | None:
    """The refinements' own samples of the faces rejected for their fit's residual alone.

    Refitted with the limit ``options.rare_residual`` (cached as the other fits), cut into
    crops (mirrored, degraded as the others), and run from the main cascade's tracking starts
    (``options.sdm``'s count per crop, the person's shape units in half) through its stages,
    as its own training samples are. The generator is its own: the rest of the build is the
    same with or without them. A face is a validation one when its person is one of the
    cascade's validation people.
    """
    from .adaptations import MAX_FIT_RESIDUAL
    from .sdm import run_cascade

    cands = [a for a, why in rejected if why.startswith("residual")]
    if options.rare_residual <= MAX_FIT_RESIDUAL or not cands:
        return None
    fitted, _ = _cached_fits(data, wfm, cands, options.n_workers, None, options.depth_scale,
                             max_residual=options.rare_residual)
    fitted = [ad for ad in fitted if ad.ann.markup.name == "ibug68"]
    if not fitted:
        return None
    rng = np.random.default_rng([options.seed, 3])
    rcrops = make_crops(fitted * max(1, options.rare_copies), rng=rng, mirror_perm=perm,
                        scale_range=options.crop_scale)
    rcrops = _degraded(rcrops, options.degrade_fraction, rng)[0]
    val_persons = _val_persons(crops, samples)
    img, thetas, frames, is_val = [], [], [], []
    rgreys = [to_grey(c.image) for c in rcrops]
    for i, (c, grey) in enumerate(zip(rcrops, rgreys, strict=True)):
        for _ in range(options.sdm.n_perturb):
            th0 = training_start(c.theta, su_mean, rng, options.sdm)
            th, _, frame = run_cascade(grey, lgeom, options.spec, stages, th0,
                                       return_frame=True)
            img.append(i)
            thetas.append(th)
            frames.append(_half(frame))
            is_val.append(c.person in val_persons)
    say(f"rare faces for the refinements: {len(fitted)} refitted (residual <= "
        f"{options.rare_residual}), {len(rcrops)} crops, {len(img)} samples")
    return {"kind": "rare", "greys": rgreys, "points": [c.points for c in rcrops],
            "img": np.array(img), "theta": np.stack(thetas), "frames": frames,
            "is_val": np.array(is_val, bool)}


def _degraded(crops, fraction, rng):
    """``crops`` with a share ``fraction`` degraded, and how many were.

    The degradations are video-phone ones (``adaptations.degrade``), drawn crop by crop.
    """
    if fraction <= 0:
        return list(crops), 0
    from .adaptations import degrade

    out, n = [], 0
    for c in crops:
        if rng.random() < fraction:
            c = replace(c, image=degrade(c.image, rng))
            n += 1
        out.append(c)
    return out, n


def _half(frame):
    """A frame's maps as float16, as ``train_cascade`` keeps its samples' maps.

    A quarter of the memory; the descriptors are normalised.
    """
    return frame[0].astype(np.float16), frame[1]


def _val_persons(crops, samples) -> set:
    return {crops[i].person for i, v in zip(samples["img"], samples["is_val"], strict=True)
            if v}


def _detect_samples(greys, crops, options, lgeom, stages, detect_stages, su_mean, samples,
                    n, say) -> dict | None:
    """Refinement samples from the detection path, ``n`` of them, one per crop drawn.

    As ``Tracker._fit_from`` fits a detection: a detector start (``perturb_start``, the
    person's shape units in half) through the detection cascade, then the main cascade from
    its pose with the units reset (both with their last stage twice more, as
    ``TrackerOptions.extra_iterations``). The main cascade's own samples all start near the
    truth, so alone they show the refinements only a tracked frame's errors, never a still's.
    """
    from .tracker import TrackerOptions

    if n <= 0 or detect_stages is None:
        return None
    rng = np.random.default_rng([options.seed, 4])
    extra = TrackerOptions().extra_iterations
    dst, mst = last_repeated(detect_stages, extra), last_repeated(stages, extra)
    ib = [i for i, c in enumerate(crops) if c.points is not None]
    val_persons = _val_persons(crops, samples)
    img, thetas, frames, is_val = [], [], [], []
    for i in rng.choice(ib, size=min(len(ib), n), replace=False):
        th, _, frame = _detection_fit(greys[i], crops[i].theta, su_mean, rng, lgeom,
                                      options.spec, dst, mst)
        img.append(int(i))
        thetas.append(th)
        frames.append(_half(frame))
        is_val.append(crops[i].person in val_persons)
    say(f"detection-path samples for the refinements: {len(img)}")
    return {"kind": "detect", "greys": greys, "points": [c.points for c in crops],
            "img": np.array(img), "theta": np.stack(thetas), "frames": frames,
            "is_val": np.array(is_val, bool)}


def _train_fine(greys, crops, geom, spec, fine_spec, head, refiner, samples, idx, points,
                yaw_edges=(), joint=(), extra=()):
    """Train the fine refinement on the first refinement's output, same samples.

    Each sample's own face frame at ``fine_spec`` is cut from its crop at the sample's final
    cascade pose; descriptors at the first refinement's points, targets the annotated points
    minus those (fine-frame pixels); validation people as the cascade's.
    """
    from .refine import fine_maps, train_refiner

    rows, is_val, yaw = _refine_rows(greys, crops, samples, idx, extra)
    desc = np.empty((len(rows), len(points), fine_spec.desc_len), np.float32)
    target = np.empty((len(rows), len(points), 2))
    for r, (grey, (maps, aff), th, pts) in enumerate(rows):
        p1 = refiner.refine(maps, spec, aff, head.points(geom, th), float(th[1]))[0][points]
        fmaps, faff = fine_maps(grey, fine_spec, th)
        desc[r], target[r] = _point_samples(fmaps, fine_spec, faff, p1, pts[points])
    return train_refiner(desc, target, is_val, alphas=(0.03, 0.1, 0.3, 1.0, 3.0),
                         yaw=yaw, yaw_edges=yaw_edges,
                         joint_groups=joint if len(points) == 68 else ())


def _markup_error(points, crop) -> float:
    return float(np.linalg.norm(points - crop.points, axis=1).mean() / crop.iod)


def quality_spearmans(report: dict | None) -> dict[str, float]:
    """The fit-quality report's validation rank correlations by kind of fit: all, track, detect."""
    pre = "val_spearman_converged"
    return {k.removeprefix(pre).strip("_") or "all": v for k, v in (report or {}).items()
            if k.startswith(pre)}


def _train_quality_markup(greys, crops, geom, spec, landmarks, stages, x_final, samples, pos,
                          su_mean, rng, head, refiner, detect_stages=None, det_rng=None,
                          n_detect=0):
    """Regress log(68-point markup error) from the last stage's features and corrections.

    Inputs: the last stage's features and the refinement's correction lengths. The rows:
    the main cascade's own training fits (tracking starts), ``n_detect`` fits of the
    detection path (a detection start through ``detect_stages``, then the main cascade from
    its pose with the units at zero, as ``Tracker._fit_from`` does), and far-off starts run
    through the cascade as the negatives. The ridge strength maximises the rank correlation
    with the true error on the converged fits (< 0.1) of the validation people, tracking and
    detection ones alike.
    """
    from .sdm import run_cascade

    n_pts = refiner.weights.shape[0]
    rows, ys, val = [], [], []
    for j in pos:
        c = crops[samples["img"][j]]
        p, lengths = _readout(head, geom, samples["theta"][j], samples["frames"][j], spec,
                              refiner)
        rows.append(np.concatenate([x_final[j], lengths]))
        ys.append(_markup_error(p, c))
        val.append(bool(samples["is_val"][j]))
    lgeom = geom.subset(landmarks)
    ib = [i for i, c in enumerate(crops) if c.points is not None]
    val_persons = {crops[samples["img"][j]].person for j in pos if samples["is_val"][j]}
    n_track = len(rows)
    if detect_stages is not None and n_detect > 0:
        assert det_rng is not None
        for i in det_rng.choice(ib, size=min(len(ib), n_detect), replace=False):
            th_end, phi, frame = _detection_fit(greys[i], crops[i].theta, su_mean, det_rng,
                                                lgeom, spec, detect_stages, stages)
            p, lengths = _readout(head, geom, th_end, frame, spec, refiner)
            rows.append(np.concatenate([phi, lengths]))
            ys.append(_markup_error(p, crops[i]))
            val.append(crops[i].person in val_persons)
    n_pos = len(rows)
    for i in rng.choice(ib, size=min(len(ib), 1500), replace=False):
        th = perturb_start(crops[i].theta, su_mean, rng, track=False, calibrated=False)
        ang = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(0.45, 1.0) * th[5]
        th[3] += np.cos(ang) * dist
        th[4] += np.sin(ang) * dist
        th[5] *= float(np.exp(rng.choice([-1, 1]) * rng.uniform(0.35, 0.7)))
        th_end, phi, frame = run_cascade(greys[i], lgeom, spec, stages, th, return_frame=True)
        p, lengths = _readout(head, geom, th_end, frame, spec, refiner)
        rows.append(np.concatenate([phi, lengths]))
        ys.append(_markup_error(p, crops[i]))
        val.append(crops[i].person in val_persons)
    x = np.stack(rows).astype(np.float32)
    err = np.array(ys)
    y = np.log(np.clip(err, 0.005, 1.0))[:, None]
    val = np.array(val)
    from scipy.stats import spearmanr

    from .sdm import RidgeSolver

    solver = RidgeSolver(x[~val], y[~val])
    conv_val = val & (err < 0.1)
    conv_val[n_pos:] = False
    best = None
    for alpha in _QUALITY_ALPHAS:
        mu, w, b = solver.solve(alpha)
        pred = (x[conv_val] - mu) @ w[:, 0] + b[0]
        rho = float(spearmanr(pred, err[conv_val]).statistic)
        if best is None or rho > best[0]:
            best = (rho, alpha)
    assert best is not None
    # kept as trained without the validation people (a refit on all would cost a second
    # Gram matrix of 5,188 features: minutes, for a tenth more samples)
    mu, w, b = solver.solve(best[1])
    q = QualityModel(_ro(mu), _ro(w[:, 0]), float(b[0]), log_target=True, n_extra=n_pts)
    pred = np.exp((x[:n_pos] - mu) @ w[:, 0] + b[0])
    good = err[:n_pos] < 0.08
    thr = float(np.percentile(pred[good], 99)) if good.any() else 0.15
    report = {"alpha": best[1], "val_spearman_converged": best[0], "n_pos": n_pos,
              "n_detect": n_pos - n_track,
              "n_neg": len(rows) - n_pos, "train_error_median": float(np.median(err[:n_pos]))}
    for name, part in (("track", slice(0, n_track)), ("detect", slice(n_track, n_pos))):
        sel = np.zeros_like(conv_val)
        sel[part] = conv_val[part]
        if sel.sum() > 2:  # each kind of fit's own validation rank correlation
            report[f"val_spearman_converged_{name}"] = float(spearmanr(
                (x[sel] - mu) @ w[:, 0], err[sel]).statistic)
    return q, thr, report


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
    if model.refiner is not None:
        arrays.update(_refiner_arrays("refine", model.refiner))
    if model.fine is not None:
        if model.fine_spec is None or model.fine_points is None:
            raise ValueError("a fine refinement needs its frame spec and points")
        arrays.update(_refiner_arrays("fine", model.fine))
        arrays["fine_points"] = model.fine_points
    if model.pitch_au is not None:
        arrays["pitch_au"] = model.pitch_au
    if model.au_min is not None and model.au_max is not None:
        arrays["au_min"], arrays["au_max"] = model.au_min, model.au_max
    for name, head in model.heads.items():
        arrays[f"head_{name}_anchors"] = head.anchors
        arrays[f"head_{name}_offsets"] = head.offsets
    for prefix, stages in (("stage", model.stages), ("dstage", model.detect_stages or ())):
        for k, st in enumerate(stages):
            arrays[f"{prefix}{k}_mu"] = st.mu
            arrays[f"{prefix}{k}_w"] = st.weights
            arrays[f"{prefix}{k}_b"] = st.bias
    header = {
        "format": MODEL_FORMAT,
        "spec": model.spec.__dict__,
        "n_stages": len(model.stages),
        "alphas": [st.alpha for st in model.stages],
        "dilations": [st.dilation for st in model.stages],
        "detect_alphas": [st.alpha for st in model.detect_stages or ()],
        "detect_dilations": [st.dilation for st in model.detect_stages or ()],
        "q_bias": model.quality.bias,
        "q_log": model.quality.log_target,
        "q_extra": model.quality.n_extra,
        "refine_alpha": None if model.refiner is None else model.refiner.alpha,
        "fine_alpha": None if model.fine is None else model.fine.alpha,
        "refine_banks": _bank_header(model.refiner),
        "refine_joint_alpha": _joint_alpha(model.refiner),
        "fine_joint_alpha": _joint_alpha(model.fine),
        "fine_banks": _bank_header(model.fine),
        "fine_spec": None if model.fine_spec is None else model.fine_spec.__dict__,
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


def _refiner_arrays(name: str, r: LandmarkRefiner) -> dict[str, NDArray]:
    out = {f"{name}_mu": r.mu, f"{name}_w": r.weights, f"{name}_b": r.bias}
    if r.joint is not None:
        j = r.joint
        out.update({f"{name}_joint_order": j.order, f"{name}_joint_starts": j.starts,
                    f"{name}_joint_wstarts": j.wstarts, f"{name}_joint_w": j.weights,
                    f"{name}_joint_mu": j.mu, f"{name}_joint_b": j.bias})
    for k, bank in enumerate(r.banks):
        out.update({f"{name}_bank{k}_mu": bank.mu, f"{name}_bank{k}_w": bank.weights,
                    f"{name}_bank{k}_b": bank.bias})
    return out


def _joint_alpha(r: LandmarkRefiner | None) -> float | None:
    return None if r is None or r.joint is None else r.joint.alpha


def _bank_header(r: LandmarkRefiner | None) -> dict | None:
    if r is None or not r.banks:
        return None
    return {"centres": list(r.centres), "alphas": [b.alpha for b in r.banks]}


def _load_refiner(name: str, a: dict, header: dict) -> LandmarkRefiner:
    banks = header.get(f"{name}_banks")
    kept = () if not banks else tuple(
        LandmarkRefiner(a[f"{name}_bank{k}_mu"], a[f"{name}_bank{k}_w"], a[f"{name}_bank{k}_b"],
                        alpha) for k, alpha in enumerate(banks["alphas"]))
    joint = None
    if f"{name}_joint_w" in a:
        joint = JointMaps(*(a[f"{name}_joint_{k}"] for k in ("order", "starts", "wstarts", "w",
                                                              "mu", "b")),
                          alpha=float(header[f"{name}_joint_alpha"]))
    return LandmarkRefiner(a[f"{name}_mu"], a[f"{name}_w"], a[f"{name}_b"],
                           header[f"{name}_alpha"], kept,
                           tuple(banks["centres"]) if banks else (), joint)


#: Older formats :func:`load_model` can still read with ``accept_older`` (benchmarks that
#: compare a new model with the previous one in one run).
_READABLE_FORMATS = (2, 3, 4, 5)


def load_model(path: Path, *, with_skin: bool = True, accept_older: bool = False
               ) -> ActiveModel:
    """Load a model written by :func:`save_model`.

    With ``with_skin`` the skin-colour model of the face finder is attached too (built into
    the model directory on first use). ``accept_older`` reads the previous format too
    (format 2: no landmark refinement, a linear fit-quality estimate; format 3: no fine
    refinement, trained on crops of up to 60 px per model unit; format 4: no detection
    cascade, its one cascade trained on tracking and detection starts alike; format 5: no
    joint refinement maps).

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
        if header.get("format") != MODEL_FORMAT and not (
                accept_older and header.get("format") in _READABLE_FORMATS):
            raise ModelFormatError(
                f"{path}: model format {header.get('format')}, need {MODEL_FORMAT}"
                " (rebuild with `facetrack model build`)")
        a = {k: _ro(z[k]) for k in z.files if k != "header"}
    geom = FaceGeometry(a["geom_mean"], a["geom_shape"], a["geom_au"], a["geom_faces"])
    stages = tuple(
        SdmStage(a[f"stage{k}_mu"], a[f"stage{k}_w"], a[f"stage{k}_b"], header["alphas"][k],
                 int(header.get("dilations", [1] * header["n_stages"])[k]))
        for k in range(header["n_stages"])
    )
    d_alphas = header.get("detect_alphas", [])
    detect_stages = tuple(
        SdmStage(a[f"dstage{k}_mu"], a[f"dstage{k}_w"], a[f"dstage{k}_b"], d_alphas[k],
                 int(header["detect_dilations"][k]))
        for k in range(len(d_alphas))
    ) or None
    paper = None
    if header.get("paper"):
        from .aam import aam_from_arrays

        paper = aam_from_arrays({k[6:]: v for k, v in a.items() if k.startswith("paper_")},
                                header["paper_header"], geom)
    from .markup import MarkupHead

    heads = {n: MarkupHead(n, a[f"head_{n}_anchors"], a[f"head_{n}_offsets"])
             for n in header.get("heads", [])}
    refiner = None
    if "refine_w" in a:
        refiner = _load_refiner("refine", a, header)
    fine = fine_spec = fine_points = None
    if "fine_w" in a:
        fine = _load_refiner("fine", a, header)
        fine_spec = FrameSpec(**header["fine_spec"])
        fine_points = a["fine_points"]
    warm_up()  # compile (or load the cached) feature kernels now, not on the first frame
    return ActiveModel(
        geom=geom,
        spec=FrameSpec(**header["spec"]),
        landmarks=a["landmarks"],
        stages=stages,
        detect_stages=detect_stages,
        quality=QualityModel(a["q_mu"], a["q_w"], header["q_bias"],
                             bool(header.get("q_log", False)), int(header.get("q_extra", 0))),
        su_mean=a["su_mean"],
        su_sd=a["su_sd"],
        au_lo=a["au_lo"],
        au_hi=a["au_hi"],
        box_to_pose=a["box_to_pose"],
        error_threshold=header["error_threshold"],
        info=header["info"],
        paper=paper,
        heads=heads,
        refiner=refiner,
        fine=fine,
        fine_spec=fine_spec,
        fine_points=fine_points,
        pitch_au=a.get("pitch_au"),
        au_min=a.get("au_min"),
        au_max=a.get("au_max"),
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
