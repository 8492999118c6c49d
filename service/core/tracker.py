"""Per-session face tracker (VIDEO mode) over a shared, frozen ``ActiveModel``.

``Tracker.track(image, timestamp_ms)`` is temporal: the previous frame's pose starts the
next search and timestamps must increase. ``Tracker.detect(image)`` is stateless.

Only the pose is carried from frame to frame; shape units restart from the person's
calibrated shape (or the population mean until calibrated) and action units from zero on
every frame, so small biases cannot pile up (see docs/tracker.md).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from .candide import ActionUnit
from .face import (
    AU,
    N_POSE,
    PITCH_AMBIGUOUS_SU,
    RIGID_DEPTH_SCALE,
    RIGID_LANDMARKS,
    RIGID_OUTER_EYE_ROWS,
    SU,
    frontal_pitch_of,
    project_points,
    read_out,
    rigid_model_points,
    rigid_pose,
)
from .model import ActiveModel
from .refine import fine_pass, refine_tail
from .sdm import run_cascade
from .types import Box, Pose, TrackResult, TrackStatus

__all__ = ["Tracker", "TrackerOptions", "Calibration", "Candidate"]

Finder = Callable[[NDArray[np.uint8], int], list[Box]]


#: Tracked frames over which the reported pitch fades from the cascade's to the rigid one
#: once the rigid pitch's zero is known (``TrackerOptions.rigid_zero="cascade"``): 1 s at 25
#: fps.
RIGID_FADE_FRAMES = 25


@dataclass(frozen=True)
class TrackerOptions:
    """Options of a tracker.

    Attributes
    ----------
    mode : str
        ``"default"`` (learnt descent on gradient features) or ``"paper"`` (Ahlberg 2002).
    colour : str
        Texture of the paper mode: ``"rgb"`` or ``"grey"``.
    calibration_frames : int
        Good frames whose shape-unit estimates are averaged into the person's shape.
    max_bad_frames : int
        Consecutive badly fitted frames before re-detection (``recovering``).
    lost_after_frames : int
        Frames in ``recovering`` without an accepted candidate before ``lost``.
    max_candidates : int
        Detector candidates tried per re-detection.
    refine_passes : int
        Extra cascade passes after a detection start. With the model's detection cascade
        (``detect_cascade``) that cascade makes the first pass and the main one this many
        (at least one) from its result.
    extra_iterations : int
        In a detection's fits (both cascades), the last stage applied this many more times to
        its own output, on the same face frame. Trained stages after the fourth learn nothing
        (their training residuals are those of faces the cascade was trained on), while
        iterating the last map keeps descending on people it never saw. Two more (the
        default, session 9, BENCHMARKS.md issue 10): synthetic video of held-out people
        0.0413 -> 0.0403 mean error, 0.0062 -> 0.0052 offset-free; held-out stills 0.0488 ->
        0.0484 (with the action units' wider clip). Each costs one stage's descriptors and
        update on the frame already made. Without them (session 13's three-stage model) the
        held-out stills are 0.0478 against 0.0475, 3.9 % failed against 3.2 %.
    track_iterations : int
        The same for a tracked frame's fit (the main cascade from the predicted pose). 0 by
        default since session 13: the main cascade trained from tracking starts alone has
        three stages, the third learning little, and iterating it changes nothing measurable
        (the five real clips' error against the peers 0.0136 with 0, 1 or 2; synthetic video
        0.0407 / 0.0406 / 0.0406, offset-free 0.0038 for all), while each costs a stage of
        the frame's work (tracking 0.52 of the JPEG decode against 0.59 with two; session 9's
        model needed them).
    detector : str
        ``"combined"`` (skin colour + Haar cascade + motion, ``detect.FaceFinder``) or
        ``"cascade"`` (Haar cascade only).
    start_scales : tuple of float
        Box sizes (relative) tried as starts for each detector candidate.
    refit_scales : tuple of float
        After a detector candidate's starts, the best of them (by the fit-quality estimate)
        gives a box of its own, the fitted face's (landmark-box convention, as the model's
        starts are placed), and these sizes of that box are fitted again, each kept if it
        agrees with that box (``min_box_agreement``); their best stands for the candidate
        (the first round's only when none is kept). A detector's box can sit well off the
        face it found (a head-and-shoulders box, a box on half a face) and every start from
        it lands wrong; the first fit's own box is nearer the face whatever the detector
        did. Empty: one round. Only detections pay for it (BENCHMARKS.md, issue 10 session
        16).
    min_box_agreement : float
        A detection's fitted mesh must overlap its box by this IoU to be considered.
    rotated_search_every : int
        When the finder has nothing, every this many searches the cascade also looks at
        the frame at full resolution (up to ``max_detect_side``), upright, upright with
        local contrast normalisation (a face backlit by a window) and rotated by ±25°
        (small or tilted faces); 0 disables it.
    max_detect_side : int
        That search runs on a copy reduced so its longer side is at most this many
        pixels, so its cost is bounded by this size however large the frame (a 3840x2160
        frame costs what a 640x480 one does; faces from about 24 / ``max_detect_side`` of
        the frame's longer side up are found).
    refine_landmarks : bool
        Report the model's locally refined iBUG-68 points (``refine.py``) when it has a
        refinement; False reports the markup head's read-out of the mesh (the fit-quality
        estimate is the same either way).
    fine_landmarks : bool
        With ``refine_landmarks``, also run the model's fine refinement (a second face frame
        at 1.5x the resolution, :func:`refine.fine_pass`) when it has one: 3.5-4.5 % lower
        landmark error on held-out people for about 0.15 of a JPEG decode per frame
        (BENCHMARKS.md, issue 10 session 7). The fit, the mesh and the pose do not use it.
    rigid_pitch : bool
        Report the head pitch of a rigid fit: the person's neutral face (its shape units,
        its resting action units) posed so that its eye corners and nose bridge and tip
        match the refined landmarks (:func:`face.rigid_pose`), instead of the cascade's own
        pitch, which trades off against the mouth's action units. The fit itself, its mesh
        and units are unchanged. On by default since session 8 (BENCHMARKS.md, issue 10).
        Without a refinement it is the cascade's pitch.
    rigid_zero : str
        Where the rigid pitch's zero comes from. ``"shape"`` (the default since session 11):
        the person's rigid fit plus the pitch that the population's eyes and nose would read
        for the person's face seen frontally (:func:`face.frontal_pitch_of`, with the two
        shape units a 2-D fit cannot tell from a pitch, :data:`face.PITCH_AMBIGUOUS_SU`, the
        eyes' and the nose's vertical positions, at the population's mean), reported from
        the first tracked frame. The calibration's shape units trade those two off against
        the pitch; with it, the real clips' people facing the camera read within 1.9 degrees
        of MediaPipe's 3-D pose instead of 2.5-8.3 below it (BENCHMARKS.md, issue 10 session
        11). ``"cascade"`` (session 8): the person's rigid fit plus the median of the
        cascade's pitch minus the rigid one over the first ``calibration_frames`` well-fitted
        frames (the cascade's pitch is reported until then, and the two are cross-faded over
        the next ``RIGID_FADE_FRAMES``).
    rigid_depth : float
        The rigid fit's neutral face has its depths times this (:data:`face.RIGID_DEPTH_SCALE`,
        1.15: CANDIDE-3's nose is 0.87 as deep as FaceMesh's mean face's). On the real clips
        against MediaPipe's 3-D pose, 1.15 brings the pitch's slope from 0.97-1.22 to
        0.89-1.11, its sd down on all five and the mean gap down on all five (BENCHMARKS.md,
        issue 10 session 11); 1.0 is CANDIDE-3's own.
    rigid_blink_fade : (float, float) or None
        The outer eye corners' weight in the rigid fit falls from 1 to 0 as the "eyes closed"
        unit (off the person's resting value) goes from the first value to the second: a
        closing lid moves those corners in the markup, so a blink nods the head without it.
        None: every point weighs 1.
    predict_motion : float
        A tracked frame's fit starts from the last pose moved on by the motion between the
        last two tracked frames (in-plane rotation, position and scale, in proportion to the
        timestamps' gaps, at most twice the last gap's), times this; 0 starts from the last
        pose. Only a frame right after two accepted frames is predicted. On synthetic video
        of held-out people moving smoothly the landmarks' error after removing each point's
        constant offset falls by half (the fit no longer lags the motion; BENCHMARKS.md,
        issue 10 session 12).
    detect_cascade : bool
        Fit detection starts with the model's detection cascade first (``ActiveModel.
        detect_stages``, trained from detection starts alone) when it has one. Its main
        cascade is trained from tracking starts alone since session 12 (BENCHMARKS.md, issue
        10): the real clips track 6-9 % closer to the peers, the held-out stills 1.4-1.9 %
        better.
    decouple_pitch : bool
        Report the pitch less what the model's expression renders say the fit reads into it
        from the action units' change off the person's neutral face (``model.pitch_au``,
        :func:`coupling.learn_pitch_coupling`; nothing when the model has none). The mesh,
        units and landmarks are unchanged. Off by default: measured (BENCHMARKS.md, issue 10
        session 7) it takes the units out of the renders' pitch (|r| 0.23 -> 0.09) but not
        out of the real clips' (better on one of five, worse on another).
    """

    mode: str = "default"
    colour: str = "rgb"
    calibration_frames: int = 30
    max_bad_frames: int = 2
    lost_after_frames: int = 10
    max_candidates: int = 3
    refine_passes: int = 1
    extra_iterations: int = 2
    track_iterations: int = 0
    min_scale_px: float = 8.0
    detector: str = "combined"
    start_scales: tuple[float, ...] = (0.85, 1.0, 1.18)
    refit_scales: tuple[float, ...] = (0.85, 1.0, 1.18)
    min_box_agreement: float = 0.3
    rotated_search_every: int = 3
    max_detect_side: int = 640
    refine_landmarks: bool = True
    fine_landmarks: bool = True
    rigid_pitch: bool = True
    rigid_zero: str = "shape"
    rigid_depth: float = RIGID_DEPTH_SCALE
    rigid_blink_fade: tuple[float, float] | None = (0.2, 0.5)
    predict_motion: float = 1.0
    detect_cascade: bool = True
    decouple_pitch: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("default", "paper"):
            raise ValueError(f"mode must be 'default' or 'paper', got {self.mode!r}")
        if self.detector not in ("combined", "cascade"):
            raise ValueError(f"detector must be 'combined' or 'cascade', got {self.detector!r}")
        if self.colour not in ("rgb", "grey"):
            raise ValueError(f"colour must be 'rgb' or 'grey', got {self.colour!r}")
        if self.calibration_frames < 0 or self.max_bad_frames < 1 or self.lost_after_frames < 1:
            raise ValueError("calibration_frames >= 0, max_bad_frames and lost_after_frames >= 1")
        if self.max_detect_side < 48:
            raise ValueError(f"max_detect_side must be >= 48, got {self.max_detect_side}")
        if self.extra_iterations < 0:
            raise ValueError(f"extra_iterations must be >= 0, got {self.extra_iterations}")
        if self.track_iterations < 0:
            raise ValueError(f"track_iterations must be >= 0, got {self.track_iterations}")
        if not self.predict_motion >= 0:
            raise ValueError(f"predict_motion must be >= 0, got {self.predict_motion}")
        if self.rigid_zero not in ("shape", "cascade"):
            raise ValueError(f"rigid_zero must be 'shape' or 'cascade', got {self.rigid_zero!r}")
        if not 0.5 <= self.rigid_depth <= 2.0:
            raise ValueError(f"rigid_depth must be in [0.5, 2], got {self.rigid_depth}")
        for name in ("start_scales", "refit_scales"):
            scales = getattr(self, name)
            if not all(0.1 <= float(k) <= 10.0 for k in scales) or (
                    name == "start_scales" and not scales):
                raise ValueError(f"{name} must be sizes in [0.1, 10] (start_scales at least "
                                 f"one), got {scales!r}")
        f = self.rigid_blink_fade
        if f is not None and not (len(f) == 2 and float(f[0]) < float(f[1])):
            raise ValueError(f"rigid_blink_fade must be None or (lo, hi) with lo < hi, got {f!r}")


@dataclass(frozen=True)
class Calibration:
    """A person's fitted static shape, reusable for the next session."""

    shape_units: tuple[float, ...]
    n_frames: int
    model_hash: str = ""
    neutral_action_units: tuple[float, ...] = (0.0,) * 7

    def to_json(self) -> dict[str, object]:
        """JSON-ready dict."""
        return {"shape_units": list(self.shape_units), "n_frames": self.n_frames,
                "model_hash": self.model_hash,
                "neutral_action_units": list(self.neutral_action_units)}

    @classmethod
    def from_json(cls, d: dict) -> Calibration:
        """Parse :meth:`to_json` output; raises ValueError on bad content."""
        try:
            su = tuple(float(v) for v in d["shape_units"])
            n = int(d.get("n_frames", 0))
            au = tuple(float(v) for v in d.get("neutral_action_units", (0.0,) * 7))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"invalid calibration: {exc}") from None
        if len(su) != 14 or not all(np.isfinite(su)):
            raise ValueError("invalid calibration: shape_units must be 14 finite numbers")
        if len(au) != 7 or not all(np.isfinite(au)):
            raise ValueError("invalid calibration: neutral_action_units must be 7 numbers")
        return cls(su, n, str(d.get("model_hash", "")), au)


@dataclass(frozen=True)
class Candidate:
    """A fitted start: where it came from, the parameters and their fit quality."""

    theta: NDArray[np.float64]
    error: float
    source: str
    landmarks: NDArray[np.float64] | None = None  # the refined iBUG-68 read-out, when any


def _check_image(image: object) -> NDArray[np.uint8]:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValueError("image must be a uint8 numpy array (H, W) or (H, W, 3)")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"image must be (H, W) grey or (H, W, 3) BGR, got shape {image.shape}")
    if min(image.shape[:2]) < 16:
        raise ValueError(f"image too small: {image.shape[1]}x{image.shape[0]}")
    return image


#: A detection's second round (``TrackerOptions.refit_scales``) starts at the first fit's
#: in-plane rotation only when that fit turned the face by more than this (radians, 20
#: degrees) from the detector's angle; else at the detector's. A skin blob's angle can be
#: far off the face's (44 degrees on d9 after a jump, where the first fit found the face
#: upright), while a small turn from an upright Haar box is mostly a poor first fit's: with
#: the fit's rotation always, the held-out stills lose most of the second round's gain
#: (0.0459 against 0.0451; BENCHMARKS.md, issue 10 session 16).
REFIT_TURN = 0.35


def _mesh_box(model: ActiveModel, theta: NDArray[np.float64]) -> Box:
    """Landmark-box convention box of the fitted face (its iBUG-68 read-out, or vertices)."""
    from .detect import landmark_box

    head = model.heads.get("ibug68")
    pts = head.points(model.geom, theta) if head is not None else model.geom.project(theta)
    return landmark_box(pts, source="mesh")


def cascade_finder(image: NDArray[np.uint8], timestamp_ms: int) -> list[Box]:
    """Stateless face finder: OpenCV's frontal Haar cascade."""
    from .detect import detect_cascade

    return detect_cascade(image)


@dataclass
class Tracker:
    """One session's tracker. Mutable and not thread-safe; the model is shared.

    Parameters
    ----------
    model : ActiveModel
    options : TrackerOptions
    calibration : Calibration or dict, optional
        A saved calibration: its shape units are used from the first frame.
    finder : callable, optional
        ``finder(image, timestamp_ms) -> list[Box]`` best first; the Haar cascade when
        omitted.
    """

    model: ActiveModel
    options: TrackerOptions = field(default_factory=TrackerOptions)
    calibration_in: Calibration | dict | None = None
    finder: Finder | None = None
    _theta: NDArray[np.float64] | None = field(default=None, init=False, repr=False)
    _last_ts: int | None = field(default=None, init=False, repr=False)
    _bad: int = field(default=0, init=False, repr=False)
    _motion: list = field(default_factory=list, init=False, repr=False)
    _recovering: int = field(default=0, init=False, repr=False)
    _su_samples: list = field(default_factory=list, init=False, repr=False)
    _su: NDArray[np.float64] | None = field(default=None, init=False, repr=False)
    _au0: NDArray[np.float64] = field(default_factory=lambda: np.zeros(7), init=False,
                                      repr=False)
    _calibration: Calibration | None = field(default=None, init=False, repr=False)
    #: ``rigid_pitch``: the cascade's pitch minus the rigid fit's on well-fitted frames, and
    #: their median once there are ``calibration_frames`` of them (the rigid pitch's zero)
    _pitch_gaps: list = field(default_factory=list, init=False, repr=False)
    _pitch_offset: float | None = field(default=None, init=False, repr=False)
    _rigid_pts: tuple | None = field(default=None, init=False, repr=False)
    _rigid_last: float | None = field(default=None, init=False, repr=False)
    _rigid_faded: int = field(default=0, init=False, repr=False)
    _status: TrackStatus = field(default=TrackStatus.DETECTING, init=False, repr=False)
    _n_searches: int = field(default=0, init=False, repr=False)
    #: Accepted detections per candidate source (``"combined"``, ``"cascade"``, ...).
    detection_sources: dict = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        if self.options.mode == "paper" and not self.model.paper:
            raise ValueError("this model has no paper-mode active model (rebuild with paper=True)")
        cal = self.calibration_in
        if isinstance(cal, dict):
            cal = Calibration.from_json(cal)
        if cal is not None:
            self._calibration = cal
            self._su = np.array(cal.shape_units)
            self._au0 = np.array(cal.neutral_action_units)
        if self.finder is None:
            if self.options.detector == "combined" and self.model.skin is not None:
                from .detect import FaceFinder

                self.finder = FaceFinder(self.model.skin).candidates  # type: ignore[arg-type]
            else:
                self.finder = cascade_finder

    @property
    def _stages(self) -> tuple:
        """A detection's main cascade: its last stage ``extra_iterations`` more times."""
        return self.model.iterated_stages(self.options.extra_iterations)

    @property
    def _track_stages(self) -> tuple:
        """A tracked frame's cascade: its last stage ``track_iterations`` more times."""
        return self.model.iterated_stages(self.options.track_iterations)

    # -- public API ------------------------------------------------------------------------

    @property
    def error_threshold(self) -> float:
        """Fit error above which a frame counts as badly fitted, in this mode's units.

        Default mode: the model's learnt threshold on the predicted landmark error. Paper
        mode: 1.5 x the texture variance the eigentextures leave unexplained (the mean
        residual per pixel of a converged fit is about that unexplained share; measured on
        a real clip: 0.16-0.21 tracked, 0.30-0.57 a face width off).
        """
        if self.options.mode == "paper":
            ve = self.model.paper[self.options.colour].info.get("variance_explained", 0.8)
            return 1.5 * (1.0 - float(ve))
        return self.model.error_threshold

    @property
    def status(self) -> TrackStatus:
        """The state reported with the last frame."""
        return self._status

    @property
    def shape_units(self) -> NDArray[np.float64]:
        """The person's shape units: calibrated, or the population mean."""
        return self.model.su_mean.copy() if self._su is None else self._su.copy()

    @property
    def neutral_vertices(self) -> NDArray[np.float64] | None:
        """The person's neutral face ``s_bar + S sigma + A alpha_0`` (113, 3).

        ``alpha_0`` is the person's resting expression in CANDIDE's units (the median over
        the calibration frames); None before calibration.
        """
        if self._su is None:
            return None
        return self.model.geom.vertices(self._su, self._au0)

    @property
    def wants_colour(self) -> bool:
        """Whether the next frame should be given in colour (BGR) rather than grey.

        Following a face needs only grey; finding one (the skin-colour detector) and the
        paper mode's RGB texture need colour. A caller that decodes frames itself (the
        service decodes JPEG straight to grey, about half the cost) asks this before each
        frame. A grey frame is always accepted: if the face is lost on it, the search that
        frame uses the cascade alone.
        """
        if self.options.mode == "paper" and self.options.colour == "rgb":
            return True
        return self._theta is None or self._bad + 1 >= self.options.max_bad_frames

    @property
    def calibration_key(self) -> object:
        """Changes exactly when :attr:`neutral_vertices` does (for callers that cache it)."""
        return self._calibration

    def calibration(self) -> dict | None:
        """The person's calibration as JSON, once fitted (None before)."""
        return None if self._calibration is None else self._calibration.to_json()

    def recalibrate(self) -> None:
        """Fit the shape units again from the next good frames."""
        self._su = None
        self._au0 = np.zeros(self.model.geom.au_basis.shape[2])
        self._calibration = None
        self._su_samples.clear()
        self._pitch_gaps.clear()
        self._pitch_offset = None
        self._rigid_faded = 0

    def reset(self) -> None:
        """Forget the face and the timestamps (the calibration is kept)."""
        self._theta = None
        self._last_ts = None
        self._motion = []
        reset = getattr(getattr(self.finder, "__self__", None), "reset", None)
        if reset is not None:
            reset()
        self._bad = 0
        self._recovering = 0
        self._rigid_last = None
        self._status = TrackStatus.DETECTING

    def detect(self, image: NDArray[np.uint8]) -> TrackResult:
        """Stateless: find and fit a face in one image."""
        image = _check_image(image)
        t0 = time.perf_counter()
        cand = self._best_detection(image, 0)
        ms = (time.perf_counter() - t0) * 1e3
        if cand is None or cand.error > self.error_threshold:
            return TrackResult(TrackStatus.LOST, 0, ms=ms)
        return self._result(TrackStatus.TRACKING, 0, cand.theta, cand.error,
                            self.options.refine_passes + 1, ms, cand.landmarks)

    def decode_scale(self) -> int:
        """The JPEG DCT scale (1 or 2) the next frame may be decoded at without losing detail.

        2 while the face is followed cleanly (no bad fit pending, so no detection is due) and
        large enough that :func:`~service.core.features.face_frame` would halve the region
        at least once with a 10 % margin for the face growing: the half-size decode then
        stands in for that first ``pyrDown`` level (and costs less than the full decode).
        """
        th = self._theta
        if th is None or self._bad or self.options.mode == "paper":
            return 1
        ref = self.model.spec.ref_scale
        if self.model.fine_spec is not None and self.options.fine_landmarks:
            ref = max(ref, self.model.fine_spec.ref_scale)
        k = ref / float(th[5])
        return 2 if k * 1.1 < 0.75 else 1

    def track(self, image: NDArray[np.uint8], timestamp_ms: int, *, image_scale: int = 1,
              full_shape: tuple[int, int] | None = None) -> TrackResult:
        """Track one video frame.

        Parameters
        ----------
        image : ndarray of shape (H, W, 3) or (H, W), uint8
            BGR or grey frame.
        timestamp_ms : int
            Must be greater than the previous frame's.
        image_scale : int
            ``image`` is the frame decoded at ``1 / image_scale`` by JPEG DCT scaling (see
            :meth:`decode_scale`); results stay in the full frame's pixels.
        full_shape : (int, int), optional
            The full frame's (height, width), with ``image_scale`` > 1 (default: the reduced
            shape times the scale).

        Raises
        ------
        ValueError
            For a bad image or a timestamp that does not increase.
        """
        image = _check_image(image)
        sc = int(image_scale)
        if sc != 1 and (sc != 2 or image.ndim != 2 or self.options.mode == "paper"):
            raise ValueError("image_scale must be 1, or 2 for a grey frame (cascade mode)")
        shape = image.shape[:2] if sc == 1 else (
            tuple(full_shape) if full_shape is not None else (image.shape[0] * sc,
                                                              image.shape[1] * sc))

        def full_frame() -> NDArray[np.uint8]:
            """What a detection reads: the frame at full size (a half-size one upscaled)."""
            if sc == 1:
                return image
            return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)

        ts = int(timestamp_ms)
        if self._last_ts is not None and ts <= self._last_ts:
            raise ValueError(
                f"timestamp_ms must increase: got {ts} after {self._last_ts}"
            )
        ts_before, self._last_ts = self._last_ts, ts
        t0 = time.perf_counter()
        thr = self.error_threshold
        n_iters = 0
        if self._theta is None:
            cand = self._best_detection(full_frame(), ts)
            n_iters = self.options.refine_passes + 1
            if cand is not None and cand.error <= thr:
                self._accept(cand.theta, cand.error, cand.landmarks)
                status = TrackStatus.TRACKING
            else:
                status = TrackStatus.LOST if self._status in (
                    TrackStatus.LOST, TrackStatus.RECOVERING) else TrackStatus.DETECTING
                self._status = status
                return TrackResult(status, ts, ms=(time.perf_counter() - t0) * 1e3)
        else:
            th, err, n_iters, lms = self._fit(image, self._start(self._predicted(ts, ts_before)),
                                              scale=sc, stages=self._track_stages)
            ok = err <= thr and self._plausible(th, shape)
            if ok:
                self._bad = 0
                self._recovering = 0
                self._accept(th, err, lms)
                status = TrackStatus.TRACKING
            else:
                self._bad += 1
                self._motion = []  # no motion through a frame that did not fit
                status = TrackStatus.TRACKING if self._bad < self.options.max_bad_frames \
                    else TrackStatus.RECOVERING
                if status is TrackStatus.RECOVERING:
                    best = self._best_detection(full_frame(), ts,
                                                current=Candidate(th, err, "track", lms))
                    if best is not None and best.error <= thr:
                        self._bad = 0
                        self._recovering = 0
                        self._accept(best.theta, best.error, best.landmarks)
                        th, err, lms = best.theta, best.error, best.landmarks
                        status = TrackStatus.TRACKING
                    else:
                        self._recovering += 1
                        if self._recovering >= self.options.lost_after_frames:
                            self._theta = None
                            self._status = TrackStatus.LOST
                            return TrackResult(TrackStatus.LOST, ts,
                                               ms=(time.perf_counter() - t0) * 1e3)
                if status is not TrackStatus.TRACKING and self._plausible(th, shape):
                    self._theta = th  # keep following while it is still plausible
                    self._last_err = err
                    self._lms = lms
                elif status is TrackStatus.TRACKING and self._bad:
                    self._theta = th
                    self._last_err = err
                    self._lms = lms
        self._status = status
        assert self._theta is not None
        return self._result(status, ts, self._theta, self._last_err, n_iters,
                            (time.perf_counter() - t0) * 1e3, self._lms)

    # -- internals ---------------------------------------------------------------------------

    _last_err: float = field(default=float("nan"), init=False, repr=False)
    _lms: NDArray[np.float64] | None = field(default=None, init=False, repr=False)
    # the last fit's (theta, vertices, projection, read-out), for _result of that same theta
    _readout: tuple | None = field(default=None, init=False, repr=False)

    def _start(self, prev: NDArray[np.float64]) -> NDArray[np.float64]:
        th = prev.copy()
        th[SU] = self.shape_units
        th[AU] = 0.0
        return th

    def _fit(self, image: NDArray[np.uint8], theta0: NDArray[np.float64], scale: int = 1,
             fine: bool = True, stages: tuple | None = None
             ) -> tuple[NDArray[np.float64], float, int, NDArray[np.float64] | None]:
        """Parameters, predicted error, iterations and (refined) iBUG-68 read-out or None.

        ``fine``: the read-out gets the model's fine refinement too (:meth:`_fine`); a
        detection fits many candidates without it and refines only the one it keeps.
        ``stages``: the cascade to run (a detection's, :attr:`_stages`, by default).
        """
        m = self.model
        if self.options.mode == "paper":
            from .aam import search

            aam = m.paper[self.options.colour]  # type: ignore[index]
            th0 = theta0.copy()
            th0[SU] = aam.su
            res = search(aam, image, m.geom, th0, au_lo=m.au_lo, au_hi=m.au_hi)
            return res.theta, res.error, res.n_iters, None
        fixed = self._su is not None
        stages = self._stages if stages is None else stages
        th, phi, frame = run_cascade(image, m.lgeom, m.spec, stages, theta0,
                                     fixed_su=fixed, return_frame=True, image_scale=scale)
        self._clip_units(th)
        head = m.heads.get("ibug68")
        if m.refiner is None or head is None:
            return th, m.quality.predict(phi), len(stages), None
        verts, pts, lms0, lms, lengths = refine_tail(m.refiner, frame[0], m.spec, frame[1], th,
                                                     m.geom, head)
        self._readout = (th, verts, pts, lms0)  # _result reuses it for the same parameters
        err = m.quality.predict(phi, lengths)
        if not self.options.refine_landmarks:
            return th, err, len(stages), None
        return th, err, len(stages), self._fine(image, scale, th, lms) if fine else lms

    def _fine(self, image: NDArray[np.uint8], scale: int, th: NDArray[np.float64],
              lms: NDArray[np.float64]) -> NDArray[np.float64]:
        """``lms`` after the model's fine refinement (unchanged when it has none)."""
        m = self.model
        if (m.fine is None or m.fine_spec is None or m.fine_points is None
                or not self.options.fine_landmarks):
            return lms
        return fine_pass(m.fine, m.fine_spec, m.fine_points, image, scale, th, lms)[0]

    def _clip_units(self, th: NDArray[np.float64]) -> None:
        """A fit's units, in place, to the training fits' range (shape units to 3 sd)."""
        m = self.model
        th[AU] = np.clip(th[AU], m.au_lo if m.au_min is None else m.au_min,
                         m.au_hi if m.au_max is None else m.au_max)
        lim = 3.0 * m.su_sd
        th[SU] = np.clip(th[SU], m.su_mean - lim, m.su_mean + lim)

    def _fit_from(self, image, theta0) -> Candidate:
        passes = self.options.refine_passes
        m = self.model
        if (self.options.detect_cascade and m.detect_stages is not None
                and self.options.mode != "paper"):
            # the detection cascade's pass, then the main cascade's from it
            stages = m.iterated_stages(self.options.extra_iterations, detect=True)
            th0 = run_cascade(image, m.lgeom, m.spec, stages, theta0,
                              fixed_su=self._su is not None)[0]
            self._clip_units(th0)
            theta0, passes = self._start(th0), max(1, passes) - 1
        th, err, _, lms = self._fit(image, theta0, fine=False)
        for _ in range(passes):
            th2, err2, _, lms2 = self._fit(image, self._start(th), fine=False)
            if err2 <= err or not np.isfinite(err):
                th, err, lms = th2, err2, lms2
        if not self._plausible(th, image.shape):
            err = float("inf")
        return Candidate(th, err, "detect", lms)

    def _best_detection(self, image, ts: int, current: Candidate | None = None
                        ) -> Candidate | None:
        """Fit every detector candidate (at several sizes) and the current track; best wins.

        Each candidate is fitted in two rounds: its box's ``start_scales``, then
        ``refit_scales`` of the best first fit's own face box (see ``TrackerOptions``). A
        first-round fit must agree with the detector's box (mesh box IoU), a second-round
        fit with the first fit's, so a degenerate fit (a shrunken or drifted mesh that
        happens to score well) is never accepted.
        """
        assert self.finder is not None
        bgr = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        boxes = self.finder(bgr, ts)[: self.options.max_candidates]
        self._n_searches += 1
        if not boxes and self.options.rotated_search_every and (
                self._n_searches % self.options.rotated_search_every == 1):
            from .detect import (
                DetectorOptions,
                detect_cascade,
                detect_cascade_rotated,
            )
            from .detect import _downscale as downscale
            from .detect import _scale_box as scale_box

            # the finder's cascade works on a reduced frame; look harder: full resolution
            # (bounded by max_detect_side), upright, with local contrast (a backlit face), and
            # tilted
            grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            small, k = downscale(grey, self.options.max_detect_side)
            fine = DetectorOptions(cascade_max_side=max(48, *small.shape[:2]))
            local = replace(fine, cascade_contrast="local")
            found = (detect_cascade(small, fine) or detect_cascade(small, local)
                     or detect_cascade_rotated(small, options=fine))[: self.options.max_candidates]
            boxes = [scale_box(b, k) for b in found]
        cands = [] if current is None else [current]
        for b in boxes:
            found = self._fit_box(image, b, b.angle, b, self.options.start_scales, b.source)
            top = min(found, key=lambda c: c.error, default=None)
            if top is not None and self.options.refit_scales and math.isfinite(top.error):
                # the fitted face's box, at the detector's angle unless the fit turned the
                # face far from it (a skin blob's angle can be 40 degrees off the face's)
                ang = -float(top.theta[2])
                if abs(ang - b.angle) <= REFIT_TURN:
                    ang = b.angle
                face = _mesh_box(self.model, top.theta)
                found = self._fit_box(image, face, ang, face, self.options.refit_scales,
                                      b.source) or found
            cands += found
        if not cands:
            return None
        best = min(cands, key=lambda c: c.error)
        if best.source != "track" and best.landmarks is not None:
            best = replace(best, landmarks=self._fine(image, 1, best.theta, best.landmarks))
        if best.source != "track" and best.error <= self.error_threshold:
            self.detection_sources[best.source] = self.detection_sources.get(best.source, 0) + 1
        return best

    def _fit_box(self, image, start: Box, angle: float, box: Box, scales: tuple[float, ...],
                 source: str) -> list[Candidate]:
        """Fits from ``scales`` sizes of ``start`` that agree with ``box`` (mesh box IoU).

        ``angle``: the starts' in-plane rotation (radians, the :class:`Box` convention);
        ``source``: the detector's, which the candidates carry.
        """
        from .detect import box_iou

        out = []
        for k in scales:
            th0 = self.model.pose_from_box(start.x, start.y, start.width * k, angle)
            th0[SU] = self.shape_units
            c = self._fit_from(image, th0)
            if box_iou(_mesh_box(self.model, c.theta), box) >= self.options.min_box_agreement:
                out.append(Candidate(c.theta, c.error, source, c.landmarks))
        return out

    def _plausible(self, th: NDArray[np.float64], shape: tuple[int, ...]) -> bool:
        h, w = shape[:2]
        s = th[5]
        if not math.isfinite(float(th.sum())) or s < self.options.min_scale_px \
                or s > 2 * max(h, w):  # the sum is finite only if every element is
            return False
        if abs(th[0]) > 1.0 or abs(th[1]) > 1.2:
            return False
        return -0.5 * s < th[3] < w + 0.5 * s and -0.5 * s < th[4] < h + 0.5 * s

    def _fits_well(self, err: float) -> bool:
        """A fit good enough to calibrate on (shape units, the rigid pitch's zero)."""
        return err <= 0.8 * self.error_threshold

    def _predicted(self, ts: int, ts_before: int | None) -> NDArray[np.float64]:
        """The last pose moved on by the last frame-to-frame motion (``predict_motion``)."""
        th = self._theta
        assert th is not None
        k, h = self.options.predict_motion, self._motion
        if not k or len(h) < 2 or h[-1][1] is not th or h[-1][0] != ts_before:
            return th
        (t1, a), (t2, b) = h
        f = k * min(2.0, (ts - t2) / (t2 - t1))
        out = th.copy()
        out[2:5] = b[2:5] + f * (b[2:5] - a[2:5])
        out[5] = b[5] * (b[5] / a[5]) ** f
        return out

    def _accept(self, th: NDArray[np.float64], err: float,
                lms: NDArray[np.float64] | None = None) -> None:
        self._theta = th
        # the motion model's last two accepted frames (the frame's timestamp is _last_ts)
        self._motion = [*self._motion[-1:], (self._last_ts, th)]
        self._last_err = err
        self._lms = lms
        n_cal = self.options.calibration_frames
        if self._su is None and n_cal > 0:
            # well-fitted frames calibrate the person: the median over them is robust to
            # the expressions among them
            if self._fits_well(err):
                self._su_samples.append(th.copy())
            if len(self._su_samples) >= n_cal:
                samples = np.stack(self._su_samples)
                self._su = np.median(samples[:, SU], axis=0)
                self._au0 = np.median(samples[:, AU], axis=0)
                self._calibration = Calibration(
                    tuple(float(v) for v in self._su), len(self._su_samples),
                    str(self.model.info.get("data_hash", "")),
                    tuple(float(v) for v in self._au0))

    def _rigid_pitch(self, th: NDArray[np.float64], lms: NDArray[np.float64], head,
                     err: float) -> NDArray[np.float64]:
        """The fit's pose with the pitch of the rigid points' fit (see ``rigid_pitch``)."""
        opt = self.options
        own_zero = opt.rigid_zero == "shape"
        key = (th[SU].tobytes(), self._au0.tobytes())  # the neutral face: fixed once calibrated
        if self._rigid_pts is None or self._rigid_pts[0] != key:
            g = self.model.geom
            fm, fb = g._flat_mean, g._flat_basis  # type: ignore[attr-defined]
            depth = np.array([1.0, 1.0, opt.rigid_depth])
            pts = rigid_model_points(th, fm, fb, head.anchors, head.offsets, self._au0) * depth
            zero = 0.0
            if own_zero:  # the pitch the population's eyes and nose read for this face
                geo = th.copy()
                geo[N_POSE + PITCH_AMBIGUOUS_SU] = self.model.su_mean[PITCH_AMBIGUOUS_SU]
                zero = frontal_pitch_of(rigid_model_points(
                    geo, fm, fb, head.anchors, head.offsets, self._au0) * depth, pts)
            self._rigid_pts = (key, pts, zero)
        weights = None
        if opt.rigid_blink_fade is not None:
            lo, hi = opt.rigid_blink_fade
            e = float(th[AU][ActionUnit.EYES_CLOSED] - self._au0[ActionUnit.EYES_CLOSED])
            weights = np.ones(len(RIGID_LANDMARKS))
            weights[RIGID_OUTER_EYE_ROWS] = min(1.0, max(0.0, (hi - e) / (hi - lo)))
        p0 = th[:N_POSE].copy()
        if self._rigid_last is not None:  # from the last frame's rigid pitch: fewer steps
            p0[0] = self._rigid_last
        # three Gauss-Newton steps from the cascade's pose (and the last rigid pitch): within
        # 1e-4 degrees of the converged fit on the clips, for a third of its cost
        p = rigid_pose(self._rigid_pts[1], np.ascontiguousarray(lms[RIGID_LANDMARKS]), p0, 3,
                       weights)
        pose = th[:N_POSE].copy()
        if not np.isfinite(p[0]) or abs(p[0] - th[0]) >= 0.35:  # 20 degrees: the fit's
            self._rigid_last = None
            return pose
        self._rigid_last = float(p[0])
        if own_zero:
            pose[0] = p[0] + self._rigid_pts[2]
            return pose
        if self._pitch_offset is None:  # the cascade's pitch until the zero is known
            if self._fits_well(err):
                self._pitch_gaps.append(float(th[0] - p[0]))
            if len(self._pitch_gaps) >= max(1, opt.calibration_frames):
                self._pitch_offset = float(np.median(self._pitch_gaps))
            return pose
        # then a cross-fade over RIGID_FADE_FRAMES tracked frames: the head does not jump
        w = min(1.0, self._rigid_faded / RIGID_FADE_FRAMES)
        self._rigid_faded += 1
        pose[0] = th[0] + w * (p[0] + self._pitch_offset - th[0])
        return pose

    def _result(self, status: TrackStatus, ts: int, th: NDArray[np.float64], err: float,
                n_iters: int, ms: float, lms: NDArray[np.float64] | None = None
                ) -> TrackResult:
        g = self.model.geom
        head = self.model.heads.get("ibug68")
        if head is None:
            verts = g.vertices(th[SU], th[AU])
            pts, lms0 = project_points(verts, th[:N_POSE]), np.zeros((0, 2))
        elif self._readout is not None and self._readout[0] is th:  # from the fit
            _, verts, pts, lms0 = self._readout
        else:  # the read-out points are anchor vertices plus offsets: one compiled call
            verts, pts, lms0 = read_out(th, g._flat_mean, g._flat_basis,  # type: ignore[attr-defined]
                                        head.anchors, head.offsets)
        pose = th[:N_POSE]
        if lms is None:  # no refined read-out from the fit: the markup head's
            lms = lms0
        elif self.options.rigid_pitch and head is not None and status is TrackStatus.TRACKING:
            pose = self._rigid_pitch(th, lms, head, err)
        c = self.model.pitch_au
        if c is not None and self.options.decouple_pitch and self.options.mode == "default":
            pose = pose.copy()
            pose[0] -= float(c @ (th[AU] - self._au0))
        return TrackResult(status=status, timestamp_ms=ts, pose=Pose.from_array(pose),
                           action_units=th[AU] - self._au0, shape_units=th[SU].copy(),
                           points=pts,
                           vertices=verts, landmarks=lms, error=float(err),
                           n_iters=int(n_iters),
                           converged=bool(err <= self.error_threshold), ms=ms)
