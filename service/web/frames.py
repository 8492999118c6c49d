"""Frame payloads: read and check a JPEG/PNG header, bound the decoder's work, decode.

Every accepted frame costs a bounded amount of decoder work, however it is crafted:

- the size check reads only the container header (JPEG ``SOFn`` segment, PNG ``IHDR``
  chunk), so a payload that claims 30000 x 30000 pixels is refused before any pixel buffer
  is allocated (``too_many_pixels``); a header claiming 0 x 0 is malformed (``bad_header``);
- a JPEG must be a Huffman-coded baseline, extended or progressive image (``SOF0``-``SOF2``)
  of 8-bit precision with 1 or 3 components sampled 1x or 2x; others are refused
  (``undecodable`` for processes the codec does not support, ``too_complex`` for the
  structures that multiply the decoder's work). A progressive JPEG may hold at most
  ``max_scans`` scans (:data:`MAX_JPEG_SCANS`): libjpeg walks the whole coefficient buffer once
  per scan, so a small file of repeated scans would otherwise cost seconds (``too_complex``);
- a PNG's compressed data is inflated, incrementally and bounded, before the codec sees it:
  data that inflates past what ``IHDR`` declares (``height * (1 + row bytes)``, per Adam7 pass
  when interlaced) is refused (``too_complex``), so a 1 MB file cannot expand to 1 GiB.

The cheap checks (:func:`check_payload`) run where the frame is received; the bounded inflate
runs with the decode (:func:`decode_payload`), where the compute is. Only numpy, OpenCV and the
standard library are imported here.
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .protocol import ErrorCode, FrameEncoding

__all__ = [
    "MAX_JPEG_SCANS",
    "MAX_PNG_CHUNKS",
    "FrameError",
    "FrameSpec",
    "image_size",
    "check_payload",
    "decode_payload",
    "decode_frame",
    "jpeg_scans",
    "png_inflated_bytes",
    "sniff_upload",
    "still_size",
]

#: Default most scans of a progressive JPEG (libjpeg's own progressions use 10 for colour,
#: 6 for grey; each scan costs about one pass over the frame's coefficients).
MAX_JPEG_SCANS = 16
#: Most chunks of a PNG (libpng writes 8 KiB IDAT chunks: a 4 MiB frame has about 512).
MAX_PNG_CHUNKS = 4096

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Start-of-frame markers that carry the image size (all SOFn except DHT C4, JPG C8, DAC CC).
_SOF_MARKERS = frozenset(
    {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
)
# Huffman-coded sequential (baseline, extended) and progressive DCT: what the service decodes.
_SOF_DECODED = frozenset({0xC0, 0xC1, 0xC2})
_SOF_NAMES = {0xC3: "lossless", 0xC5: "hierarchical", 0xC6: "hierarchical",
              0xC7: "hierarchical", 0xC9: "arithmetic-coded", 0xCA: "arithmetic-coded",
              0xCB: "arithmetic-coded", 0xCD: "hierarchical", 0xCE: "hierarchical",
              0xCF: "hierarchical"}  # fmt: skip
# a marker inside entropy-coded data: 0xFF followed by anything but stuffing (00), RSTn, fill
_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")
# PNG colour type -> (channels, allowed bit depths)
_PNG_COLOUR = {0: (1, (1, 2, 4, 8, 16)), 2: (3, (8, 16)), 3: (1, (1, 2, 4, 8)),
               4: (2, (8, 16)), 6: (4, (8, 16))}  # fmt: skip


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
    max_scans : int
        Most scans of a progressive JPEG (:data:`MAX_JPEG_SCANS`).
    reduced_decode : bool
        JPEG frames may be decoded at half size while the tracker allows it
        (``FACETRACK_REDUCED_DECODE``; :func:`decode_payload`'s ``scale``).
    """

    encoding: FrameEncoding
    width: int | None
    height: int | None
    max_pixels: int
    max_scans: int = MAX_JPEG_SCANS
    reduced_decode: bool = False


@dataclass(frozen=True)
class _Header:
    """What an image header says: size, and for PNG what bounds the inflated data."""

    width: int
    height: int
    png_bits_per_pixel: int = 0
    png_interlaced: bool = False


def _too_complex(message: str) -> FrameError:
    return FrameError(ErrorCode.TOO_COMPLEX, message)


def _jpeg_header(data: bytes | memoryview) -> _Header:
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
            if i + 10 > n:
                break
            precision, height, width, n_comp = struct.unpack_from(">BHHB", buf, i + 4)
            if width == 0 or height == 0:
                raise FrameError(
                    ErrorCode.BAD_HEADER, f"JPEG header claims an empty {width}x{height} image"
                )
            if marker not in _SOF_DECODED:
                raise FrameError(
                    ErrorCode.UNDECODABLE,
                    f"{_SOF_NAMES[marker]} JPEG (SOF{marker - 0xC0}) is not supported; "
                    "send baseline or progressive Huffman-coded JPEG",
                )
            if precision != 8:
                raise _too_complex(f"JPEG of {precision}-bit precision; only 8-bit is accepted")
            if n_comp not in (1, 3):
                raise _too_complex(f"JPEG with {n_comp} components; 1 (grey) or 3 accepted")
            if seg_len != 8 + 3 * n_comp or i + 2 + seg_len > n:
                raise FrameError(ErrorCode.BAD_HEADER, "JPEG SOF segment of the wrong length")
            for c in range(n_comp):
                hv = buf[i + 11 + 3 * c]
                if not (1 <= hv >> 4 <= 2 and 1 <= hv & 15 <= 2):
                    raise _too_complex(
                        f"JPEG sampling factors {hv >> 4}x{hv & 15}; only 1 and 2 are accepted"
                    )
            return _Header(width, height)
        if marker == 0xDA:  # start of scan before any SOF
            break
        i += 2 + seg_len
    raise FrameError(ErrorCode.BAD_HEADER, "JPEG header has no frame size (SOF) segment")


def jpeg_scans(data: bytes | memoryview, stop_after: int | None = None) -> int:
    """Number of scans (SOS segments) in a JPEG, found by walking its markers.

    Segments are skipped by their lengths (an EXIF thumbnail in ``APP1`` does not count);
    entropy-coded data is searched for the next marker (stuffed ``FF 00`` and ``RSTn`` are
    not markers).

    Parameters
    ----------
    data : bytes
        The JPEG.
    stop_after : int, optional
        Stop counting once the count exceeds this (the walk costs at most that many scans).

    Returns
    -------
    int
    """
    buf = data if isinstance(data, bytes) else bytes(data)
    n_scans = 0
    i = 2
    n = len(buf)
    while i + 4 <= n:
        m = _MARKER.search(buf, i)
        if m is None:
            break
        j = m.start()
        marker = buf[j + 1]
        if marker == 0xD9:  # EOI
            break
        if marker == 0xD8 or marker == 0x01:
            i = j + 2
            continue
        if j + 4 > n:
            break
        (seg_len,) = struct.unpack_from(">H", buf, j + 2)
        if marker == 0xDA:
            n_scans += 1
            if stop_after is not None and n_scans > stop_after:
                break
        i = j + 2 + max(seg_len, 2)
    return n_scans


def _png_header(data: bytes | memoryview) -> _Header:
    if bytes(data[:8]) != _PNG_SIGNATURE:
        raise FrameError(ErrorCode.BAD_HEADER, "not a PNG image (bad signature)")
    if len(data) < 33 or bytes(data[8:16]) != b"\x00\x00\x00\x0dIHDR":
        raise FrameError(ErrorCode.BAD_HEADER, "PNG image has no IHDR chunk")
    width, height, depth, colour, method, filt, interlace = struct.unpack_from(
        ">IIBBBBB", bytes(data[16:29])
    )
    if width == 0 or height == 0:
        raise FrameError(ErrorCode.BAD_HEADER, f"PNG header claims an empty {width}x{height} image")
    if width > 1 << 31 or height > 1 << 31:
        raise FrameError(ErrorCode.BAD_HEADER, "PNG width and height must be below 2**31")
    kind = _PNG_COLOUR.get(colour)
    if kind is None or depth not in kind[1] or method != 0 or filt != 0 or interlace > 1:
        raise FrameError(
            ErrorCode.BAD_HEADER,
            f"PNG IHDR is invalid (bit depth {depth}, colour type {colour}, "
            f"compression {method}, filter {filt}, interlace {interlace})",
        )
    return _Header(width, height, kind[0] * depth, interlace == 1)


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
        ``BAD_HEADER`` when the header is not of that format or claims 0 x 0 pixels;
        ``UNDECODABLE`` / ``TOO_COMPLEX`` for a JPEG the service does not decode (see the
        module docstring).
    """
    h = _header(encoding, data)
    return h.width, h.height


def _header(encoding: FrameEncoding, data: bytes | memoryview) -> _Header:
    if encoding is FrameEncoding.JPEG:
        return _jpeg_header(data)
    if encoding is FrameEncoding.PNG:
        return _png_header(data)
    raise ValueError(f"{encoding} has no header")


def png_inflated_bytes(width: int, height: int, bits_per_pixel: int, interlaced: bool) -> int:
    """Bytes a PNG's image data inflates to: one filter byte plus the packed row, per row.

    Parameters
    ----------
    width, height : int
    bits_per_pixel : int
        Channels times bit depth.
    interlaced : bool
        Adam7: the seven passes' rows, each with its filter byte.
    """

    def rows(w: int, h: int) -> int:
        return 0 if w == 0 or h == 0 else h * (1 + (w * bits_per_pixel + 7) // 8)

    if not interlaced:
        return rows(width, height)
    total = 0
    # Adam7 passes: (x0, y0, dx, dy)
    for x0, y0, dx, dy in ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4),
                           (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2)):  # fmt: skip
        total += rows((width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy)
    return total


def _check_png_data(data: bytes | memoryview, header: _Header) -> None:
    """Walk the chunks and inflate the IDAT stream, refusing more than IHDR declares."""
    expected = png_inflated_bytes(
        header.width, header.height, header.png_bits_per_pixel, header.png_interlaced
    )
    view = memoryview(data)
    n = len(view)
    i = 8
    inflater = zlib.decompressobj()
    produced = 0
    n_chunks = 0
    seen_end = False
    while i + 12 <= n:
        (length,) = struct.unpack_from(">I", view, i)
        kind = bytes(view[i + 4 : i + 8])
        if length > n - i - 12:
            raise FrameError(ErrorCode.UNDECODABLE, f"PNG chunk {kind!r} runs past the data")
        n_chunks += 1
        if n_chunks > MAX_PNG_CHUNKS:
            raise _too_complex(f"PNG of more than {MAX_PNG_CHUNKS} chunks")
        if kind == b"IDAT":
            chunk: bytes | memoryview = view[i + 8 : i + 8 + length]
            while chunk:
                # at most 1 MiB at a time, never more than one byte past the budget
                try:
                    out = inflater.decompress(chunk, min(1 << 20, expected - produced + 1))
                except zlib.error as exc:
                    raise FrameError(ErrorCode.UNDECODABLE, f"PNG data is corrupt: {exc}") from None
                produced += len(out)
                if produced > expected:
                    raise _too_complex(
                        f"PNG data inflates past the {expected} bytes its IHDR "
                        f"({header.width}x{header.height}) declares"
                    )
                chunk = inflater.unconsumed_tail
                if inflater.eof or not out:
                    break
        elif kind == b"IEND":
            seen_end = True
            break
        i += 12 + length
    if not seen_end or produced < expected:
        raise FrameError(ErrorCode.UNDECODABLE, "PNG image data is truncated or corrupt")


def check_payload(spec: FrameSpec, data: bytes | memoryview) -> tuple[int, int]:
    """Check a payload against the session's frame spec and limits, cheaply.

    Reads the image header and, for a JPEG claiming more scans than ``spec.max_scans`` by a
    byte count, walks its markers. Runs where the frame is received (no pixel work).

    Returns
    -------
    width, height : int

    Raises
    ------
    FrameError
        ``EMPTY_MESSAGE``, ``BAD_HEADER``, ``TOO_MANY_PIXELS``, ``WRONG_SIZE``,
        ``TOO_COMPLEX`` or ``UNDECODABLE``.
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
    header = _header(spec.encoding, data)
    width, height = header.width, header.height
    if width * height > spec.max_pixels:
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
    if spec.encoding is FrameEncoding.JPEG:
        # bytes.count is an upper bound (APPn data may hold FF DA); walk only when it is over
        buf = data if isinstance(data, bytes) else bytes(data)
        if buf.count(b"\xff\xda") > spec.max_scans:
            n_scans = jpeg_scans(buf, stop_after=spec.max_scans)
            if n_scans > spec.max_scans:
                raise _too_complex(
                    f"JPEG of more than {spec.max_scans} scans (progressive scans each cost "
                    "a pass over the whole image)"
                )
    return width, height


def decode_payload(
    spec: FrameSpec, data: bytes | memoryview, *, colour: bool = True, scale: int = 1
) -> NDArray[np.uint8]:
    """Check and decode one payload to an image for the tracker (see :func:`decode_frame`)."""
    return decode_frame(spec, data, colour=colour, scale=scale)[0]


def decode_frame(
    spec: FrameSpec, data: bytes | memoryview, *, colour: bool = True, scale: int = 1,
    checked: tuple[int, int] | None = None,
) -> tuple[NDArray[np.uint8], tuple[int, int]]:
    """Check and decode one payload to an image for the tracker; also the frame's full size.

    Parameters
    ----------
    spec : FrameSpec
    data : bytes
    colour : bool
        True: BGR (a ``GREY`` frame is replicated to three channels). False: whatever is
        cheapest to hand the tracker while it follows a face: JPEG and PNG are decoded
        straight to grey (libjpeg skips the colour conversion: about half the decode time),
        ``GREY`` frames stay grey, ``BGR`` frames stay BGR.
    scale : {1, 2}
        2: a grey JPEG is decoded at half size by libjpeg's DCT scaling (its pixel ``j`` is
        the mean of full pixels ``2j, 2j + 1``); other frames ignore it. The full size is
        the header's, which is checked as always.
    checked : (int, int), optional
        The ``(width, height)`` that :func:`check_payload` returned for this very payload and
        ``spec`` where the frame was received: its header walk is not repeated. The decode
        checks remain (truncation, PNG inflation, the decoded size against the header's).

    Returns
    -------
    image : ndarray of shape (H, W, 3) or (H, W), uint8
        Half that size with ``scale`` 2 where it applies.
    size : (int, int)
        The frame's full (height, width), from its header (or the spec for raw frames).

    Raises
    ------
    FrameError
        Any :func:`check_payload` error, ``UNDECODABLE``, or ``TOO_COMPLEX`` for a PNG whose
        data inflates past its declared size.
    """
    width, height = checked if checked is not None else check_payload(spec, data)
    buf = np.frombuffer(data, dtype=np.uint8)
    if spec.encoding is FrameEncoding.GREY:
        grey = buf.reshape(height, width)
        return (np.asarray(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)) if colour else grey), (
            height, width)
    if spec.encoding is FrameEncoding.BGR:
        return buf.reshape(height, width, 3), (height, width)
    if spec.encoding is FrameEncoding.JPEG and not bytes(data[-16:]).rstrip(b"\x00").endswith(
        b"\xff\xd9"
    ):
        # libjpeg "decodes" a truncated file by padding it with grey; refuse it instead.
        raise FrameError(ErrorCode.UNDECODABLE, "truncated JPEG image (no EOI marker at the end)")
    if spec.encoding is FrameEncoding.PNG:
        _check_png_data(data, _png_header(data))
    if scale == 2 and spec.encoding is FrameEncoding.JPEG and not colour:
        image = cv2.imdecode(buf, cv2.IMREAD_REDUCED_GRAYSCALE_2)
        if image is None or image.shape[:2] != ((height + 1) // 2, (width + 1) // 2):
            raise FrameError(ErrorCode.UNDECODABLE, f"{spec.encoding} image could not be decoded")
        return np.asarray(image, dtype=np.uint8), (height, width)
    image = cv2.imdecode(buf, cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
    if image is None or image.shape[:2] != (height, width):
        raise FrameError(ErrorCode.UNDECODABLE, f"{spec.encoding} image could not be decoded")
    return np.asarray(image, dtype=np.uint8), (height, width)


# -- uploads ---------------------------------------------------------------------------------

#: Leading bytes of the containers an upload may be (OpenCV/FFmpeg read them); anything else
#: is refused before a decoder sees it (FFmpeg would, for example, render a text file as a
#: video of its characters).
_VIDEO_MAGIC: tuple[tuple[int, bytes], ...] = (
    (4, b"ftyp"), (4, b"moov"), (4, b"mdat"), (4, b"free"), (4, b"wide"), (4, b"skip"),  # mp4/mov
    (0, b"\x1a\x45\xdf\xa3"),  # Matroska / WebM
    (0, b"RIFF"),  # AVI (checked below)
    (0, b"\x00\x00\x01\xba"), (0, b"\x00\x00\x01\xb3"),  # MPEG program stream / video
    (0, b"\x00\x00\x00\x01"), (0, b"\x00\x00\x01"),  # H.264/H.265 Annex B elementary stream
    (0, b"FLV"), (0, b"OggS"), (0, b"YUV4MPEG2"), (0, b"GIF87a"), (0, b"GIF89a"),
    (0, b"\x30\x26\xb2\x75\x8e\x66\xcf\x11"),  # ASF / WMV
)  # fmt: skip
_IMAGE_MAGIC: tuple[bytes, ...] = (
    b"\xff\xd8", _PNG_SIGNATURE, b"BM", b"P5", b"P6", b"P2", b"P3",
    b"II*\x00", b"MM\x00*",
)  # fmt: skip


def sniff_upload(head: bytes) -> str | None:
    """What an uploaded file is, from its first bytes: ``"image"``, ``"video"`` or None.

    Parameters
    ----------
    head : bytes
        The file's first bytes (at least 400 for MPEG transport streams).
    """
    if any(head.startswith(m) for m in _IMAGE_MAGIC):
        return "image"
    for offset, magic in _VIDEO_MAGIC:
        if head[offset : offset + len(magic)] == magic:
            if magic == b"RIFF" and head[8:12] != b"AVI ":
                return None
            return "video"
    if len(head) > 376 and head[0] == head[188] == head[376] == 0x47:  # MPEG-TS packets
        return "video"
    return None


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    """Width and height of a binary or ASCII PNM (P1-P6) header."""
    fields: list[bytes] = []
    for line in data[:4096].split(b"\n"):
        fields += line.split(b"#", 1)[0].split()
        if len(fields) >= 3:
            break
    if len(fields) >= 3 and fields[1].isdigit() and fields[2].isdigit():
        return int(fields[1]), int(fields[2])
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """Width and height of a TIFF's first image (tags 256, 257 of its first IFD)."""
    e = "<" if data[:2] == b"II" else ">"
    if len(data) < 8:
        return None
    (ifd,) = struct.unpack(e + "I", data[4:8])
    if ifd + 2 > len(data):
        return None
    (n,) = struct.unpack(e + "H", data[ifd : ifd + 2])
    size: dict[int, int] = {}
    for k in range(min(n, 512)):
        at = ifd + 2 + 12 * k
        if at + 12 > len(data):
            break
        tag, typ, count = struct.unpack(e + "HHI", data[at : at + 8])
        if tag in (256, 257) and count == 1 and typ in (3, 4):
            fmt = e + ("H" if typ == 3 else "I")
            size[tag] = struct.unpack(fmt, data[at + 8 : at + 8 + struct.calcsize(fmt)])[0]
    if 256 in size and 257 in size:
        return size[256], size[257]
    return None


def still_size(data: bytes) -> tuple[int, int] | None:
    """Width and height a BMP, PNM (pgm/ppm/pbm) or TIFF header claims, without decoding.

    None when ``data`` is none of these or its header cannot be read, so an upload checks
    ``max_pixels`` before OpenCV allocates or decodes anything.
    """
    if data[:2] == b"BM" and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return abs(w), abs(h)  # a negative height: a top-down bitmap
    if len(data) >= 2 and data[:1] == b"P" and data[1:2] in b"123456":
        return _pnm_size(data)
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff_size(data)
    return None
