"""Frame sources of the sample client: a video file, a folder of images, or a camera."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from service.web.protocol import FrameEncoding

__all__ = ["Source", "open_source", "encode_image"]

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".pgm", ".ppm", ".tif", ".tiff")


@dataclass
class Source:
    """An opened source.

    Attributes
    ----------
    frames : iterator of (image, timestamp_ms)
        ``image`` is ndarray of shape (H, W, 3), uint8 BGR; ``timestamp_ms`` is the frame's
        time in the source (video: index / fps; camera: wall clock since opening).
    fps : float
        Nominal frame rate.
    width, height : int
    n_frames : int or None
        Number of frames when known.
    live : bool
        True for a camera (it paces itself).
    """

    frames: Iterator[tuple[NDArray[np.uint8], int]]
    fps: float
    width: int
    height: int
    n_frames: int | None
    live: bool = False


def _capture(
    cap: cv2.VideoCapture, fps: float, max_frames: int | None, live: bool
) -> Iterator[tuple[NDArray[np.uint8], int]]:
    t0 = time.perf_counter()
    i = 0
    try:
        while max_frames is None or i < max_frames:
            ok, img = cap.read()
            if not ok:
                return
            ts = int((time.perf_counter() - t0) * 1000) if live else round(i * 1000.0 / fps)
            yield np.asarray(img, dtype=np.uint8), ts
            i += 1
    finally:
        cap.release()


def open_source(spec: str, *, fps: float | None = None, max_frames: int | None = None) -> Source:
    """Open a video file, a folder of images (sorted by name) or a camera index.

    Parameters
    ----------
    spec : str
        A path to a video, a path to a folder, or a camera index such as ``"0"``.
    fps : float, optional
        Override the frame rate (required meaning for image folders; default 25).
    max_frames : int, optional
        Stop after this many frames.

    Raises
    ------
    ValueError
        The source cannot be opened.
    """
    path = Path(spec)
    if spec.isdigit() and not path.exists():
        cap = cv2.VideoCapture(int(spec))
        if not cap.isOpened():
            raise ValueError(f"camera {spec} cannot be opened")
        rate = fps or float(cap.get(cv2.CAP_PROP_FPS) or 30.0)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        return Source(_capture(cap, rate, max_frames, True), rate, w, h, None, live=True)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
        if max_frames is not None:
            files = files[:max_frames]
        if not files:
            raise ValueError(f"{path} has no images")
        first = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
        if first is None:
            raise ValueError(f"{files[0]} is not a readable image")
        rate = fps or 25.0

        def stills() -> Iterator[tuple[NDArray[np.uint8], int]]:
            for i, f in enumerate(files):
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise ValueError(f"{f} is not a readable image")
                yield np.asarray(img, dtype=np.uint8), round(i * 1000.0 / rate)

        return Source(stills(), rate, first.shape[1], first.shape[0], len(files))
    if not path.is_file():
        raise ValueError(f"{spec}: no such file, folder or camera")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path} is not a video OpenCV can read")
    rate = fps or float(cap.get(cv2.CAP_PROP_FPS) or 25.0)
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    if n is not None and max_frames is not None:
        n = min(n, max_frames)
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    return Source(_capture(cap, rate, max_frames, False), rate, w, h, n)


def encode_image(
    image: NDArray[np.uint8], encoding: FrameEncoding, *, jpeg_quality: int = 90
) -> bytes:
    """Encode a BGR image for the wire.

    Parameters
    ----------
    image : ndarray of shape (H, W, 3), uint8
    encoding : FrameEncoding
    jpeg_quality : int
        1-100.
    """
    if encoding is FrameEncoding.BGR:
        return np.ascontiguousarray(image).tobytes()
    if encoding is FrameEncoding.GREY:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).tobytes()
    if encoding is FrameEncoding.PNG:
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise ValueError(f"could not encode the image as {encoding}")
    return buf.tobytes()
