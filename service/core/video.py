"""Reading video files frame by frame."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["read_frames"]


def read_frames(path: str | Path, max_frames: int | None = None) -> Iterator[NDArray[np.uint8]]:
    """Yield the BGR frames of a video file, at most ``max_frames`` of them.

    Raises
    ------
    OSError
        When the file cannot be opened as a video.
    """
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise OSError(f"cannot open video {path}")
    try:
        n = 0
        while max_frames is None or n < max_frames:
            ok, img = cap.read()
            if not ok:
                return
            n += 1
            yield img
    finally:
        cap.release()
