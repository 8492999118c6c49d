"""``python -m client`` / ``facetrack-client``: the sample client of the tracking service.

Examples
--------
Stream a clip at its frame rate in live mode, writing the FBA stream and JSON lines::

    python -m client stream clip.mp4 --url ws://127.0.0.1:8000/v1/track --jsonl out.jsonl

Every frame, in order, as fast as the server allows::

    python -m client stream clip.mp4 --mode lossless --fast --fba out.fba --fap out.fap

Publish to a room, and watch it from elsewhere (the concatenated binary is one .fba)::

    python -m client stream clip.mp4 --room call-1 --url ws://127.0.0.1:8000/v1/track
    python -m client watch call-1 --url ws://127.0.0.1:8000 --fba far.fba

Upload a file over HTTP and get the whole track back::

    python -m client upload clip.mp4 --url http://127.0.0.1:8000 --fba out.fba --jsonl t.jsonl
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import ssl
import sys
from collections.abc import Sequence
from pathlib import Path

from .api import SessionClosed
from .sources import open_source
from .stream import _stderr, stream_source

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """Build the ``facetrack-client`` argument parser."""
    p = argparse.ArgumentParser(prog="facetrack-client", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("stream", help="stream a video, image folder or camera over WebSocket")
    s.add_argument("source", help="video file, folder of images, or camera index (0, 1, ...)")
    s.add_argument("--url", default="ws://127.0.0.1:8000/v1/track")
    s.add_argument("--mode", choices=["live", "lossless"], default="live")
    s.add_argument("--fast", action="store_true", help="do not pace at the source's frame rate")
    s.add_argument("--encoding", choices=["jpeg", "png", "grey", "bgr"], default="jpeg")
    s.add_argument("--quality", type=int, default=90, help="JPEG quality (default 90)")
    s.add_argument("--fps", type=float, help="frame rate (default: the source's, or 25)")
    s.add_argument("--max-frames", type=int)
    s.add_argument("--fba", type=Path, help="write the MPEG-4 FBA stream here")
    s.add_argument("--fap", type=Path, help="write an ASCII .fap file here")
    s.add_argument("--jsonl", type=Path, help="write one JSON line per reply here")
    s.add_argument("--points", action="store_true", help="ask for the 113 mesh points")
    s.add_argument("--fap-quant", type=int)
    s.add_argument("--intra-period", type=int)
    s.add_argument("--api-key")
    s.add_argument("--calibration", type=Path, help="start from a saved calibration (JSON)")
    s.add_argument("--save-calibration", type=Path, help="save the calibration (JSON)")
    s.add_argument("--reconnects", type=int, default=5, help="reconnection tries per drop")
    s.add_argument("--room", help="publish the FBA stream to this room (see `watch`)")
    s.add_argument("--cafile", type=Path,
                   help="trust this CA / self-signed certificate for wss:// URLs")
    s.add_argument("--compress", action="store_true",
                   help="offer permessage-deflate (raw frames over a slow link; costs CPU)")
    s.add_argument("--quiet", action="store_true", help="no live progress line")
    s.set_defaults(func=_cmd_stream)

    u = sub.add_parser("upload", help="upload a video or images over HTTP, get the track back")
    u.add_argument("files", nargs="+", type=Path)
    u.add_argument("--url", default="http://127.0.0.1:8000")
    u.add_argument("--fps", type=float)
    u.add_argument("--max-frames", type=int)
    u.add_argument("--fba", type=Path)
    u.add_argument("--jsonl", type=Path)
    u.add_argument("--api-key")
    u.add_argument("--quiet", action="store_true")
    u.set_defaults(func=_cmd_upload)

    w = sub.add_parser("watch", help="watch a room: the FBA stream its publisher sends")
    w.add_argument("room")
    w.add_argument("--url", default="ws://127.0.0.1:8000",
                   help="the service (ws://host:port) or the full /v1/rooms/ROOM URL")
    w.add_argument("--fba", type=Path, help="write the FBA stream here")
    w.add_argument("--jsonl", type=Path, help="write every text message here")
    w.add_argument("--api-key")
    w.add_argument("--cafile", type=Path, help="trust this CA for wss:// URLs")
    w.set_defaults(func=_cmd_watch)
    return p


def _cmd_stream(args: argparse.Namespace) -> int:
    source = open_source(args.source, fps=args.fps, max_frames=args.max_frames)
    fba = {
        k: v
        for k, v in (("fap_quant", args.fap_quant), ("intra_period", args.intra_period))
        if v is not None
    }
    calibration = json.loads(args.calibration.read_text()) if args.calibration else None
    summary = asyncio.run(
        stream_source(
            args.url,
            source,
            mode=args.mode,
            paced=not args.fast,
            encoding=args.encoding,
            jpeg_quality=args.quality,
            fba_path=args.fba,
            fap_path=args.fap,
            jsonl_path=args.jsonl,
            outputs={"points": args.points},
            fba=fba,
            api_key=args.api_key,
            calibration=calibration,
            max_reconnects=args.reconnects,
            compress=args.compress,
            room=args.room,
            ssl=_ssl_context(args.cafile),
            progress=None if args.quiet else _stderr,
            keep_replies=False,
        )
    )
    if not args.quiet:
        sys.stderr.write("\n")
    if args.save_calibration and summary.calibration is not None:
        args.save_calibration.write_text(json.dumps(summary.calibration))
    end = summary.end
    print(
        json.dumps(
            {
                "frames": end.n_frames if end else summary.stats.n_replies,
                "dropped": end.n_dropped if end else summary.stats.n_dropped,
                "errors": summary.stats.n_errors,
                "reconnects": summary.stats.n_reconnects,
                "wall_s": round(summary.wall_s, 3),
            }
        )
    )
    return 0


def _ssl_context(cafile: Path | None) -> ssl.SSLContext | None:
    return ssl.create_default_context(cafile=str(cafile)) if cafile is not None else None


def _cmd_watch(args: argparse.Namespace) -> int:
    from .api import watch_room

    base = args.url.rstrip("/")
    url = base if "/v1/rooms/" in base else f"{base}/v1/rooms/{args.room}"
    fh = args.fba.open("wb") if args.fba else None
    try:
        summary = asyncio.run(
            watch_room(url, api_key=args.api_key, fba_file=fh, ssl=_ssl_context(args.cafile))
        )
    finally:
        if fh is not None:
            fh.close()
    if args.jsonl:
        with args.jsonl.open("w") as out:
            for m in summary.messages:
                out.write(json.dumps(m) + "\n")
    end = next((m for m in summary.messages if m.get("type") == "end"), None)
    print(json.dumps({"frames": len(summary.frames), "fba_bytes": summary.n_bytes,
                      "ended": end is not None, "close_code": summary.close_code}))  # fmt: skip
    return 0 if end is not None else 1


def _cmd_upload(args: argparse.Namespace) -> int:
    import httpx

    options = {k: v for k, v in (("fps", args.fps), ("max_frames", args.max_frames)) if v}
    files = [("files", (f.name, f.open("rb"))) for f in args.files]
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    url = args.url.rstrip("/") + "/v1/track/file"
    jsonl = args.jsonl.open("w") if args.jsonl else None
    done = None
    try:
        with (
            httpx.Client(timeout=None) as http,
            http.stream(
                "POST", url, files=files, data={"options": json.dumps(options)}, headers=headers
            ) as resp,
        ):
            if resp.status_code != 200:
                resp.read()
                print(f"facetrack-client: {resp.status_code} {resp.text}", file=sys.stderr)
                return 1
            for line in resp.iter_lines():
                if not line:
                    continue
                obj = json.loads(line)
                kind = obj.get("type")
                if kind == "progress" and not args.quiet:
                    _stderr(f"{obj['n_done']}/{obj['n_total'] or '?'} frames")
                elif kind in ("frame", "error") and jsonl is not None:
                    jsonl.write(line + "\n")
                elif kind == "done":
                    done = obj
    finally:
        for _, (_, fh) in files:
            fh.close()
        if jsonl is not None:
            jsonl.close()
    if not args.quiet:
        sys.stderr.write("\n")
    if done is None:
        print("facetrack-client: the upload ended without a result", file=sys.stderr)
        return 1
    if args.fba:
        args.fba.write_bytes(base64.b64decode(done["fba_base64"]))
    print(json.dumps({"frames": done["n_frames"], "fps": done["fps"]}))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the client; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130
    except (SessionClosed, ValueError, OSError) as exc:
        print(f"facetrack-client: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
