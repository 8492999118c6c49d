"""Stream a source through the service and write the results (the CLI's engine)."""

from __future__ import annotations

import asyncio
import json
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from ssl import SSLContext
from typing import Any, TextIO

import numpy as np

from service.web.protocol import CalibrationReply, EndReply, ErrorReply, FrameEncoding, Mode

from .api import ClientStats, FrameEvent, TrackClient
from .sources import Source, encode_image

__all__ = ["StreamSummary", "stream_source", "format_progress"]


@dataclass
class StreamSummary:
    """What a streamed source gave.

    Attributes
    ----------
    replies : list of dict
        Every frame reply (JSON objects, in order).
    errors : list of dict
        Every error reply.
    end : EndReply or None
    stats : ClientStats
    wall_s : float
    calibration : dict or None
    """

    replies: list[dict[str, Any]] = field(default_factory=list)
    errors: list[dict[str, Any]] = field(default_factory=list)
    end: EndReply | None = None
    stats: ClientStats = field(default_factory=ClientStats)
    wall_s: float = 0.0
    calibration: dict[str, Any] | None = None


def format_progress(stats: ClientStats, n_total: int | None) -> str:
    """One status line: frames, fps, latency percentiles, drops, tracker state."""
    elapsed = max(time.perf_counter() - stats.t_start, 1e-9)
    lat = np.asarray(stats.latencies_ms[-200:]) if stats.latencies_ms else np.zeros(1)
    total = f"/{n_total}" if n_total else ""
    return (
        f"{stats.n_replies}{total} frames  {stats.n_replies / elapsed:5.1f} fps  "
        f"latency p50 {np.percentile(lat, 50):5.1f} ms p95 {np.percentile(lat, 95):5.1f} ms  "
        f"dropped {stats.n_dropped}  errors {stats.n_errors}  "
        f"reconnects {stats.n_reconnects}  {stats.status}"
    )


async def stream_source(
    url: str,
    source: Source,
    *,
    mode: Mode | str = Mode.LOSSLESS,
    paced: bool = True,
    encoding: FrameEncoding | str = FrameEncoding.JPEG,
    jpeg_quality: int = 90,
    fba_path: Path | None = None,
    fap_path: Path | None = None,
    jsonl_path: Path | None = None,
    outputs: Mapping[str, Any] | None = None,
    fba: Mapping[str, Any] | None = None,
    api_key: str | None = None,
    calibration: Mapping[str, Any] | None = None,
    max_reconnects: int = 5,
    window: int = 8,
    compress: bool = False,
    progress: Callable[[str], None] | None = None,
    keep_replies: bool = True,
    room: str | None = None,
    ssl: SSLContext | None = None,
) -> StreamSummary:
    """Send every frame of ``source`` and collect the replies.

    Parameters
    ----------
    url : str
        ``ws://host:port/v1/track``.
    source : Source
    mode : {"live", "lossless"}
    paced : bool
        Send at the source's frame rate (True) or as fast as the flow allows.
    encoding : FrameEncoding
        How frames travel (``jpeg``, ``png``, ``grey``, ``bgr``).
    fba_path, fap_path, jsonl_path : Path, optional
        Files to write: the FBA stream, the ASCII ``.fap`` and one JSON line per reply.
    outputs, fba, api_key, calibration, max_reconnects, window, compress, room, ssl
        As for :class:`~client.api.TrackClient`.
    progress : callable, optional
        Called with a status line about twice a second.
    keep_replies : bool
        Keep every reply in the summary (tests); False keeps only the counts.
    """
    enc = FrameEncoding(encoding)
    frame_fmt: dict[str, Any] = {"encoding": str(enc)}
    if enc in (FrameEncoding.GREY, FrameEncoding.BGR):
        frame_fmt.update(width=source.width, height=source.height)
    outs = dict(outputs or {})
    if fap_path is not None:
        outs["fap"] = True
    summary = StreamSummary()
    fba_file = fba_path.open("wb") if fba_path is not None else None
    jsonl: TextIO | None = jsonl_path.open("w") if jsonl_path is not None else None
    fap_frames: list[dict[int, int]] = []
    t0 = time.perf_counter()
    try:
        async with TrackClient(
            url,
            frame=frame_fmt,
            mode=mode,
            fps=source.fps,
            outputs=outs,
            fba=fba,
            api_key=api_key,
            calibration=calibration,
            fba_file=fba_file,
            max_reconnects=max_reconnects,
            window=window,
            compress=compress,
            room=room,
            ssl=ssl,
        ) as client:
            summary.stats = client.stats

            async def send_all() -> None:
                frames = iter(source.frames)
                start = time.perf_counter()
                while True:
                    item = await asyncio.to_thread(_next_encoded, frames, enc, jpeg_quality)
                    if item is None:
                        break
                    payload, ts = item
                    if paced and not source.live:
                        delay = start + ts / 1000.0 - time.perf_counter()
                        if delay > 0:
                            await asyncio.sleep(delay)
                    await client.send(payload, ts)
                await client.end()

            async def receive_all() -> None:
                last = 0.0
                async for ev in client.events():
                    if isinstance(ev, FrameEvent):
                        d = ev.reply.model_dump(exclude_none=True)
                        if keep_replies:
                            summary.replies.append(d)
                        if jsonl is not None:
                            jsonl.write(json.dumps(d) + "\n")
                        if fap_path is not None:
                            fap_frames.append({int(k): v for k, v in (ev.reply.faps or {}).items()})
                    elif isinstance(ev, ErrorReply):
                        summary.errors.append(ev.model_dump())
                        if jsonl is not None:
                            jsonl.write(ev.model_dump_json() + "\n")
                    elif isinstance(ev, CalibrationReply):
                        summary.calibration = ev.calibration
                    elif isinstance(ev, EndReply):
                        summary.end = ev
                    now = time.perf_counter()
                    if progress is not None and now - last > 0.5:
                        last = now
                        progress(format_progress(client.stats, source.n_frames))

            receiver = asyncio.create_task(receive_all())
            try:
                await send_all()
                await receiver
            finally:
                receiver.cancel()
            if progress is not None:
                progress(format_progress(client.stats, source.n_frames))
            summary.calibration = client.calibration or summary.calibration
    finally:
        if fba_file is not None:
            fba_file.close()
        if jsonl is not None:
            jsonl.close()
    summary.wall_s = time.perf_counter() - t0
    if fap_path is not None:
        write_fap(fap_path, fap_frames, source.fps)
    return summary


def _next_encoded(frames: Any, enc: FrameEncoding, quality: int) -> tuple[bytes, int] | None:
    item = next(frames, None)
    if item is None:
        return None
    img, ts = item
    return encode_image(img, enc, jpeg_quality=quality), ts


def write_fap(path: Path, frames: list[dict[int, int]], fps: float) -> None:
    """Write an ASCII ``.fap`` file with the service.fap.fapfile writer."""
    from service.fap.fapfile import FapFrame, FapSequence
    from service.fap.fapfile import write_fap as write

    seq = FapSequence(tuple(FapFrame(i, f) for i, f in enumerate(frames)), frame_rate=fps)  # type: ignore[arg-type]
    write(path, seq)


def _stderr(line: str) -> None:
    sys.stderr.write("\r" + line + "   ")
    sys.stderr.flush()
