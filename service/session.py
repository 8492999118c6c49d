"""One tracking session: the per-connection owner of all frame-to-frame state.

A :class:`TrackingSession` holds the session's tracker (mutable, not thread safe), its MPEG-4
FBA encoder, the FAPU of the person's neutral face and the counters. Everything else in the
service is immutable or shared read-only (the trained model). The web layer creates one per
WebSocket connection or upload, calls it from one thread at a time, and drops it on close.

No web library is imported here: the session is a plain object over arrays, testable alone.
"""

from __future__ import annotations

import io
import pickle
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields, is_dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.core.types import TrackResult, TrackStatus

__all__ = ["SessionOptions", "SessionFrame", "TrackingSession"]


@dataclass(frozen=True)
class SessionOptions:
    """Options of one session (validated by the protocol layer before they get here).

    Attributes
    ----------
    fps : float
        Frame rate of the source, written into the FBA stream header.
    intra_period : int or None
        Frames between FBA intra frames (None: the encoder's default).
    fap_quant : int or None
        FBA quantiser scale, 0-31 (None: the encoder's default).
    fap_mask : tuple of int or None
        FAP numbers to code; ``None``: the encoder's default (the FAPs the tracker moves).
    calibration : mapping or None
        A saved person calibration from :meth:`TrackingSession.calibration`.
    fine_landmarks : bool
        Run the model's fine landmark refinement (``TrackerOptions.fine_landmarks``).
    """

    fps: float = 25.0
    intra_period: int | None = None
    fap_quant: int | None = None
    fap_mask: tuple[int, ...] | None = None
    calibration: Mapping[str, Any] | None = None
    fine_landmarks: bool = True


@dataclass(frozen=True)
class SessionFrame:
    """What one frame produced.

    Attributes
    ----------
    result : TrackResult
    faps : dict of int to int
        FAP number → value in FAPU (empty while no neutral face is known).
    chunk : bytes
        This frame's FBA chunk.
    intra : bool
        The chunk is an intra frame.
    tail : bytes
        One byte: the bits the encoder still holds after this chunk, completed by MPEG-4
        stuffing. A client whose connection drops appends it to close its file at this frame
        (then the end code ``00 00 01 B1``, or a resumed stream).
    track_ms : float
        Track + FAP mapping + encode time, milliseconds.
    clock : tuple of (int, float)
        The stream clock after this chunk: ``(t0_ms, next_pts_ms)``, the ``timestamp_ms``
        that is time 0 of the FBA stream and the decoder time of the next frame slot. A
        resumed session continues it (:meth:`TrackingSession.resume`).
    """

    result: TrackResult
    faps: dict[int, int]
    chunk: bytes
    intra: bool
    tail: bytes
    track_ms: float
    clock: tuple[int, float] = (0, 0.0)


class TrackingSession:
    """Tracker + FAP mapper + FBA encoder + counters of one stream.

    Parameters
    ----------
    model : ActiveModel
        The shared, read-only trained model.
    options : SessionOptions

    Notes
    -----
    Not thread safe: call it from one thread at a time (the web layer runs one frame of a
    session at a time in its pool).
    """

    def __init__(self, model: Any, options: SessionOptions | None = None) -> None:
        from service.core.tracker import Tracker, TrackerOptions
        from service.fap.fba import EncoderOptions, FbaEncoder

        self.options = opts = options or SessionOptions()
        calibration = dict(opts.calibration) if opts.calibration else None
        self._tracker = Tracker(model, TrackerOptions(fine_landmarks=opts.fine_landmarks),
                                calibration)
        enc: dict[str, Any] = {
            "frame_rate": max(1, round(opts.fps * 16)) / 16,  # the stream codes 1/16 fps
            "plane_start_codes": "intra",  # resume splices rely on the intra start codes
        }
        if opts.intra_period is not None:
            enc["intra_period"] = opts.intra_period
        if opts.fap_quant is not None:
            enc["fap_quant"] = opts.fap_quant
        if opts.fap_mask is not None:
            enc["mask"] = opts.fap_mask
        self._encoder = FbaEncoder(EncoderOptions(**enc))
        self._resuming = False
        self._fapu: Any = None
        self._neutral: NDArray[np.float64] | None = None
        self._neutral_key: object = None
        self._fmap: Any = None
        self._meter: Any = None
        self._faps: dict[int, int] = {}
        self._status: TrackStatus | None = None
        self._force_intra = False
        self._t0_ms: int | None = None  # timestamp_ms of the stream's time 0
        self.n_frames = 0
        self.n_reinits = 0
        self.n_encoded = 0

    # -- stream ---------------------------------------------------------------------------

    def header(self) -> bytes:
        """Start the FBA stream; returns its header chunk (sent first)."""
        self._resuming = False
        self._t0_ms = None
        return self._encoder.header()

    def resume(self, t0_ms: int | None = None, next_pts_ms: float | None = None) -> None:
        """Start the FBA stream as the continuation of a stream the client already holds.

        The client's file ends with a frame chunk followed by the ``tail`` byte of that frame
        (:attr:`SessionFrame.tail`), i.e. byte aligned after MPEG-4 stuffing. The next chunk
        therefore starts directly with the plane start code of an intra frame (the stuffing
        byte a new stream would put before it is left out), so the appended file decodes as
        one stream.

        Parameters
        ----------
        t0_ms, next_pts_ms : int and float, optional
            The stream clock of the last frame the client holds (:attr:`SessionFrame.clock`),
            so that frame times go on where they stopped. Without it the first resumed frame
            takes the next slot and becomes the new time origin.
        """
        self._encoder.header()  # the client's file already has the header
        self._encoder.force_intra()
        self._resuming = True
        self._t0_ms = None
        if t0_ms is not None and next_pts_ms is not None:
            self._t0_ms = int(t0_ms)
            self._encoder.set_clock(next_pts_ms)

    def end(self) -> bytes:
        """Return the FBA end chunk (sent last)."""
        return self._encoder.end()

    def force_intra(self) -> None:
        """Code the next frame as an intra frame (resume, seek, new listener)."""
        self._force_intra = True

    def reset(self) -> None:
        """Forget the face (the tracker re-detects on the next frame); keep the calibration."""
        self._tracker.reset()
        self._status = None

    @property
    def wants_colour(self) -> bool:
        """Whether the next frame should be decoded in colour (see ``Tracker.wants_colour``)."""
        return self._tracker.wants_colour

    def calibration(self) -> dict[str, Any] | None:
        """Return the person calibration (JSON-ready), or ``None`` while there is none."""
        return self._tracker.calibration()

    @staticmethod
    def warm_up(model: Any) -> None:
        """Run the per-frame paths once on synthetic frames, for a fresh process.

        The tracking cascade, the fit-quality model, the FAP mapping (feature map, FAPU), the
        FBA encoder and the face finder each pay a first-call cost (page faults over the
        model's arrays, caches, lazy imports): tens of ms. A compute process calls this before
        it reports ready, so its first sessions' first tracked frames are not slow.
        """
        s = TrackingSession(model)
        s.header()
        t = s._tracker
        grey = np.full((480, 640), 127, np.uint8)
        theta = t._start(model.pose_from_box(320.0, 240.0, 200.0, 0.0))
        t._fit(grey, theta)  # a detection's cascade
        fit = t._fit(grey, theta, stages=t._track_stages)  # a tracked frame's: (theta, error, ...)
        s._map_faps(t._result(TrackStatus.TRACKING, 0, fit[0], fit[1], fit[2], 0.0))
        s._encoder.encode_frame({})
        t.detect(np.full((480, 640, 3), 127, np.uint8))  # the face finder (cascade, skin)

    # -- moving a session between processes ------------------------------------------------

    def export_state(self) -> bytes:
        """The session's whole frame-to-frame state as bytes, without the shared model.

        The trained model (and each of its fields) and the cached FAP feature map are written
        as references, so the state is small (about 200 kB while following a face) and
        :meth:`from_state` in another process, with its own copy of the same model, continues
        the session exactly: the same FAPs and FBA bytes as if it had stayed. The service
        moves a session to its detection process while it looks for a face and back after.
        """
        buf = io.BytesIO()
        _StatePickler(buf, _shared_objects(self._tracker.model)).dump(self)
        return buf.getvalue()

    @classmethod
    def from_state(cls, model: Any, state: bytes) -> TrackingSession:
        """Rebuild a session from :meth:`export_state` over this process's ``model``."""
        session = _StateUnpickler(io.BytesIO(state), _shared_objects(model)).load()
        if not isinstance(session, cls):
            raise TypeError("not a TrackingSession state")
        return session

    # -- frames ---------------------------------------------------------------------------

    def decode_scale(self) -> int:
        """The JPEG DCT scale the next frame may be decoded at (``Tracker.decode_scale``)."""
        return self._tracker.decode_scale()

    def track(self, image: NDArray[np.uint8], timestamp_ms: int, *, image_scale: int = 1,
              full_shape: tuple[int, int] | None = None) -> SessionFrame:
        """Track one frame, map it to FAPs and code its FBA chunk.

        Parameters
        ----------
        image : ndarray of shape (H, W, 3) or (H, W), uint8
            BGR or grey frame.
        timestamp_ms : int
            Capture time; must not go backwards.
        image_scale, full_shape
            A grey frame decoded at half size (see :meth:`decode_scale` and
            ``Tracker.track``).

        Returns
        -------
        SessionFrame

        Raises
        ------
        ValueError
            A timestamp going backwards or an image the tracker refuses; the session's state is
            unchanged and the next frame can follow.
        """
        t0 = time.perf_counter()
        result = self._tracker.track(image, int(timestamp_ms), image_scale=image_scale,
                                     full_shape=full_shape)
        if result.status is not TrackStatus.TRACKING and self._status is TrackStatus.TRACKING:
            self.n_reinits += 1
        self._status = result.status
        if result.has_face:
            faps = self._map_faps(result)
            if faps is not None:
                self._faps = faps
        else:
            self._faps = {}  # no face: the neutral face (all FAPs zero)
        if self._t0_ms is None:  # time 0 of the stream: this frame, one slot after the last
            self._t0_ms = int(timestamp_ms) - int(self._encoder.next_pts_ms)
        chunk = self._encoder.encode_frame(
            self._faps, force_intra=self._force_intra, pts_ms=timestamp_ms - self._t0_ms
        )
        self._force_intra = False
        if self._resuming:
            if chunk[:5] != _STUFFED_PLANE_START:
                raise RuntimeError("FBA encoder did not start the resumed stream intra")
            chunk = chunk[1:]
            self._resuming = False
        intra = self._encoder.chunk_intra
        self.n_encoded += 1
        self.n_frames += 1
        ms = (time.perf_counter() - t0) * 1000.0
        clock = (self._t0_ms, self._encoder.next_pts_ms)
        return SessionFrame(result, dict(self._faps), chunk, intra, self._encoder.tail(), ms, clock)

    def fapu(self) -> dict[str, float]:
        """FAPU of the neutral face the FAPs are measured on now (model units; AU radians).

        The person's calibrated neutral face when there is one, else the population's mean
        face with the shape units known so far.
        """
        from service.fap.faps import Fapu

        fapu = self._ensure_neutral()
        return {u: fapu.of(Fapu(u)) for u in ("IRISD", "ES", "ENS", "MNS", "MW", "AU")}

    def _ensure_neutral(self) -> Any:
        from service.fap.fapu import FapMeter, fapu_from_neutral, load_feature_map

        # the neutral face changes only when the calibration does (None: the population's
        # mean neutral face until then)
        key = self._tracker.calibration_key
        if self._neutral is None or key != self._neutral_key:
            neutral = self._tracker.neutral_vertices
            if neutral is None:
                geom = self._tracker.model.geom
                neutral = geom.vertices(self._tracker.shape_units,
                                        np.zeros(geom.au_basis.shape[2]))
            self._neutral = np.array(neutral, copy=True)
            self._neutral_key = key
            self._fmap = load_feature_map()
            self._fapu = fapu_from_neutral(self._neutral, self._fmap)
            self._meter = FapMeter(self._neutral, self._fapu, feature_map=self._fmap)
        return self._fapu

    def _map_faps(self, result: TrackResult) -> dict[int, int] | None:
        if result.vertices.shape[0] == 0:
            return None
        self._ensure_neutral()
        pose = result.pose
        values = self._meter.measure(result.vertices, pose.rx, pose.ry, pose.rz)
        return dict(zip(self._meter.keys, values, strict=True))


def _shared_objects(model: Any) -> dict[str, Any]:
    """Read-only objects a session refers to but never owns: name → object."""
    from service.fap.fapu import load_feature_map

    shared: dict[str, Any] = {"model": model, "feature_map": load_feature_map()}
    if is_dataclass(model):
        for f in fields(model):
            shared[f"model.{f.name}"] = getattr(model, f.name)
    return shared


class _StatePickler(pickle.Pickler):
    """Pickles a session with the shared read-only objects as named references."""

    def __init__(self, file: io.BytesIO, shared: dict[str, Any]) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        # only containers and objects: small ints, None, True are shared by the interpreter
        self._ids = {id(v): k for k, v in shared.items() if not isinstance(v, (int, float, bool,
                                                                                 str, type(None)))}

    def persistent_id(self, obj: Any) -> str | None:
        return self._ids.get(id(obj))


class _StateUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BytesIO, shared: dict[str, Any]) -> None:
        super().__init__(file)
        self._shared = shared

    def persistent_load(self, pid: Any) -> Any:
        try:
            return self._shared[pid]
        except KeyError:
            raise pickle.UnpicklingError(f"unknown shared object {pid!r}") from None


#: Stuffing at an aligned position (0x7F) followed by ``fba_object_plane_start_code``.
_STUFFED_PLANE_START = b"\x7f\x00\x00\x01\xbb"
