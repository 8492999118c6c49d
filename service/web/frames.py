"""Frame payloads: read the image size from a JPEG/PNG header, check limits, decode.

The size check reads only the container header (JPEG ``SOFn`` segment, PNG ``IHDR`` chunk), so
a payload that claims 30000 x 30000 pixels is refused before any pixel buffer is allocated.
Only numpy, OpenCV and the standard library are imported here.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .protocol import ErrorCode, FrameEncoding

__all__ = ["FrameError", "FrameSpec", "image_size", "check_payload", "decode_payload"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Start-of-frame markers that carry the image size (all SOFn except DHT C4, JPG C8, DAC CC).
_SOF_MARKERS = frozenset(
    {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
)


class FrameError(ValueError):
    """A frame that is refused; ``code`` is the :class:`ErrorCode` sent to the client."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code

    def __reduce__(self) -> tuple[type[FrameError], tuple[ErrorCode, str]]:
        return (FrameError, (self.code, str(self)))  # picklable across the compute process


@dataclass(frozen=True)
class FrameSpec:
    """What every frame of a session must look like.

    Attributes
    ----------
    encoding : FrameEncoding
    width, height : int or None
        Required for raw encodings; when given for JPEG/PNG, frames of another size are refused.
    max_pixels : int
        Largest ``width * height`` accepted.
    """

    encoding: FrameEncoding
    width: int | None
    height: int | None
    max_pixels: int


def _jpeg_size(data: bytes | memoryview) -> tuple[int, int]:
    buf = bytes(data[: 1 << 16]) if len(data) > (1 << 16) else bytes(data)
    if buf[:2] != b"\xff\xd8":
        raise FrameError(ErrorCode.BAD_HEADER, "not a JPEG image (no SOI marker)")
    i = 2
    n = len(buf)
    while i + 4 <= n:
        if buf[i] != 0xFF:
            raise FrameError(ErrorCode.BAD_HEADER, f"corrupt JPEG header at byte {i}")
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length
            i += 2
            continue
        (seg_len,) = struct.unpack_from(">H", buf, i + 2)
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                break
            height, width = struct.unpack_from(">HH", buf, i + 5)
            return width, height
        if marker == 0xDA:  # start of scan before any SOF
            break
        i += 2 + seg_len
    raise FrameError(ErrorCode.BAD_HEADER, "JPEG header has no frame size (SOF) segment")


def _png_size(data: bytes | memoryview) -> tuple[int, int]:
    if bytes(data[:8]) != _PNG_SIGNATURE:
        raise FrameError(ErrorCode.BAD_HEADER, "not a PNG image (bad signature)")
    if len(data) < 24 or bytes(data[12:16]) != b"IHDR":
        raise FrameError(ErrorCode.BAD_HEADER, "PNG image has no IHDR chunk")
    width, height = struct.unpack_from(">II", bytes(data[16:24]))
    return width, height


def image_size(encoding: FrameEncoding, data: bytes | memoryview) -> tuple[int, int]:
    """Width and height claimed by a JPEG or PNG header, without decoding.

    Parameters
    ----------
    encoding : FrameEncoding
        ``JPEG`` or ``PNG``.
    data : bytes
        The encoded image (only the first 64 KiB are read).

    Returns
    -------
    width, height : int

    Raises
    ------
    FrameError
        ``BAD_HEADER`` when the header is not of that format.
    """
    if encoding is FrameEncoding.JPEG:
        return _jpeg_size(data)
    if encoding is FrameEncoding.PNG:
        return _png_size(data)
    raise ValueError(f"{encoding} has no header")


def check_payload(spec: FrameSpec, data: bytes | memoryview) -> tuple[int, int]:
    """Check a payload against the session's frame spec and limits, cheaply.

    Returns
    -------
    width, height : int

    Raises
    ------
    FrameError
        ``EMPTY_MESSAGE``, ``BAD_HEADER``, ``TOO_MANY_PIXELS`` or ``WRONG_SIZE``.
    """
    if len(data) == 0:
        raise FrameError(ErrorCode.EMPTY_MESSAGE, "frame has an empty image payload")
    if spec.encoding in (FrameEncoding.GREY, FrameEncoding.BGR):
        assert spec.width is not None and spec.height is not None
        channels = 1 if spec.encoding is FrameEncoding.GREY else 3
        expected = spec.width * spec.height * channels
        if len(data) != expected:
            raise FrameError(
                ErrorCode.WRONG_SIZE,
                f"raw {spec.encoding} frame of {spec.width}x{spec.height} needs {expected} bytes, "
                f"got {len(data)}",
            )
        return spec.width, spec.height
    width, height = image_size(spec.encoding, data)
    if width * height > spec.max_pixels or width == 0 or height == 0:
        raise FrameError(
            ErrorCode.TOO_MANY_PIXELS,
            f"image header claims {width}x{height} = {width * height} pixels; "
            f"the limit is {spec.max_pixels}",
        )
    if spec.width is not None and (width, height) != (spec.width, spec.height):
        raise FrameError(
            ErrorCode.WRONG_SIZE,
            f"image is {width}x{height}, the hello announced {spec.width}x{spec.height}",
        )
    return width, height


def decode_payload(
    spec: FrameSpec, data: bytes | memoryview, *, colour: bool = True
) -> NDArray[np.uint8]:
    """Check and decode one payload to an image for the tracker.

    Parameters
    ----------
    spec : FrameSpec
    data : bytes
    colour : bool
        True: BGR (a ``GREY`` frame is replicated to three channels). False: whatever is
        cheapest to hand the tracker while it follows a face: JPEG and PNG are decoded
        straight to grey (libjpeg skips the colour conversion: about half the decode time),
        ``GREY`` frames stay grey, ``BGR`` frames stay BGR.

    Returns
    -------
    image : ndarray of shape (H, W, 3) or (H, W), uint8

    Raises
    ------
    FrameError
        Any :func:`check_payload` error, or ``UNDECODABLE``.
    """
    width, height = check_payload(spec, data)
    buf = np.frombuffer(data, dtype=np.uint8)
    if spec.encoding is FrameEncoding.GREY:
        grey = buf.reshape(height, width)
        return np.asarray(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)) if colour else grey
    if spec.encoding is FrameEncoding.BGR:
        return buf.reshape(height, width, 3)
    if spec.encoding is FrameEncoding.JPEG and not bytes(data[-16:]).rstrip(b"\x00").endswith(
        b"\xff\xd9"
    ):
        # libjpeg "decodes" a truncated file by padding it with grey; refuse it instead.
        raise FrameError(ErrorCode.UNDECODABLE, "truncated JPEG image (no EOI marker at the end)")
    image = cv2.imdecode(buf, cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
    if image is None or image.shape[:2] != (height, width):
        raise FrameError(ErrorCode.UNDECODABLE, f"{spec.encoding} image could not be decoded")
    return np.asarray(image, dtype=np.uint8)
