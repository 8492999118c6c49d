"""Crafted abusive image payloads (made here, never stored): the cases of issue 12.

Used by the hardening tests and by ``bench/bench_frame_cost.py``. Each maker returns the
encoded bytes; none needs the research data.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

__all__ = [
    "jpeg_segments",
    "progressive_jpeg",
    "repeated_scan_jpeg",
    "png_chunk",
    "png_bomb",
    "plain_png",
    "noise_image",
]


def noise_image(width: int, height: int, seed: int = 0) -> np.ndarray:
    """Smooth gradients plus noise, BGR uint8 (compresses like a real photo)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    base = 128 + 60 * np.sin(x / 37.0) * np.cos(y / 53.0)
    img = np.stack([base, base[::-1], base[:, ::-1]], axis=2)
    img += rng.normal(0, 6, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def progressive_jpeg(image: np.ndarray, quality: int = 85) -> bytes:
    """``image`` as a standard progressive JPEG (libjpeg's default progression)."""
    ok, buf = cv2.imencode(
        ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_PROGRESSIVE, 1]
    )
    assert ok
    return buf.tobytes()


def jpeg_segments(data: bytes) -> list[tuple[int, bytes]]:
    """Split a JPEG into ``(marker, bytes)`` pieces; an SOS piece includes its scan data."""
    out: list[tuple[int, bytes]] = [(0xD8, data[:2])]
    i = 2
    while i < len(data):
        assert data[i] == 0xFF, i
        marker = data[i + 1]
        if marker == 0xD9:
            out.append((marker, data[i : i + 2]))
            break
        (n,) = struct.unpack_from(">H", data, i + 2)
        end = i + 2 + n
        if marker == 0xDA:  # the scan's entropy-coded data runs to the next real marker
            j = end
            while True:
                j = data.index(b"\xff", j)
                nxt = data[j + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7 or nxt == 0xFF:
                    j += 1
                    continue
                break
            end = j
        out.append((marker, data[i:end]))
        i = end
    return out


def repeated_scan_jpeg(width: int = 3840, height: int = 2160, target_bytes: int = 100_000) -> bytes:
    """A progressive JPEG whose scans repeat until the file is about ``target_bytes``.

    A flat image makes every scan a few bytes, so a 100 kB file holds thousands of scans,
    each of which makes libjpeg walk the whole coefficient buffer of the frame: the
    decoder's work grows with the number of scans, not with the file size.
    """
    img = np.full((height, width, 3), 128, np.uint8)
    segs = jpeg_segments(progressive_jpeg(img))
    scans = [s for m, s in segs if m == 0xDA]
    # repeat the refinement scans of the AC bands (the last scans of the progression),
    # which the decoder accepts again and again
    head = b"".join(s for m, s in segs if m not in (0xDA, 0xD9))
    body = b"".join(scans)
    extra = scans[-1]
    n = max(0, (target_bytes - len(head) - len(body) - 2) // len(extra))
    return head + body + extra * n + b"\xff\xd9"


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    """One PNG chunk with its CRC."""
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def png_bomb(
    width: int = 3840, height: int = 2160, inflated_bytes: int = 1 << 30, level: int = 9
) -> bytes:
    """A PNG whose IHDR says ``width`` x ``height`` RGB but whose IDAT inflates to far more.

    ``inflated_bytes`` of zeros compress about 1000:1, so the default is a ~1 MB file that
    inflates to 1 GiB.
    """
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    comp = zlib.compressobj(level)
    block = bytes(1 << 20)
    parts = []
    for _ in range(inflated_bytes // len(block)):
        parts.append(comp.compress(block))
    parts.append(comp.flush())
    idat = b"".join(parts)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", idat)
        + png_chunk(b"IEND", b"")
    )


def plain_png(image: np.ndarray) -> bytes:
    """``image`` as an ordinary PNG."""
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()
