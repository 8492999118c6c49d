"""``facetrack fba``: decode, convert and render MPEG-4 FBA / FAP files."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..core.candide import load_wfm
from ..core.video import read_frames
from ..settings import candide_path
from .fapfile import FapFrame, FapSequence, read_fap, read_jsonl, write_fap, write_jsonl
from .faps import Fap
from .fapu import faps_from_track_record, fapu_from_neutral, load_feature_map
from .fba import (
    DEFAULT_MASK,
    EncoderOptions,
    FbaEncoder,
    decode_partial,
    format_frame,
)
from .player import FapPlayer, side_by_side, write_frames

__all__ = ["register", "load_frames", "options_from_args"]

_FORMATS = (".fba", ".fap", ".jsonl")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``fba decode``, ``fba convert`` and ``fba render``."""
    p = sub.add_parser("fba", help="MPEG-4 FBA bitstreams and FAP files")
    fsub = p.add_subparsers(dest="fba_command", required=True)

    d = fsub.add_parser("decode", help="print a .fba stream frame by frame")
    d.add_argument("file", type=Path)
    d.set_defaults(func=_cmd_decode)

    c = fsub.add_parser("convert", help="convert between .fba, .fap and .jsonl "
                        "(a tracker .jsonl with pose/action_units is mapped to FAPs)")
    c.add_argument("input", type=Path)
    c.add_argument("output", type=Path)
    _encoder_args(c)
    c.set_defaults(func=_cmd_convert)

    r = fsub.add_parser("render", help="play FAPs on the neutral CANDIDE-3 model")
    r.add_argument("input", type=Path, help=".fba, .fap or .jsonl")
    r.add_argument("--out", type=Path, required=True, help="video.mp4 or a directory of PNGs")
    r.add_argument("--video", type=Path, default=None,
                   help="original video: render the mesh beside its frames")
    r.add_argument("--size", type=int, default=480, help="height of the mesh panel, pixels")
    r.add_argument("--max-frames", type=int, default=None)
    r.set_defaults(func=_cmd_render)


def _encoder_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fap-quant", type=int, default=EncoderOptions.fap_quant)
    p.add_argument("--intra-period", type=int, default=EncoderOptions.intra_period)
    p.add_argument("--frame-rate", type=float, default=None,
                   help="default: the input's, else 25")
    p.add_argument("--mask", default="auto",
                   help="'auto' (the FAPs present in the input), 'default' (the tracker's "
                        "FAPs) or comma-separated FAP numbers")
    p.add_argument("--plane-start-codes", choices=("none", "intra", "all"),
                   default=EncoderOptions.plane_start_codes)


def load_frames(path: Path) -> tuple[list[FapFrame], float]:
    """Frames and frame rate of a ``.fba``, ``.fap`` or ``.jsonl`` file."""
    suffix = path.suffix.lower()
    if suffix == ".fba":
        frames, err = decode_partial(path.read_bytes())
        if err is not None:
            raise err
        rate = float(frames[0].frame_rate) if frames and frames[0].frame_rate else 25.0
        return [FapFrame.from_fba(f) for f in frames], rate
    if suffix == ".fap":
        seq = read_fap(path)
        return list(seq.frames), seq.frame_rate
    if suffix == ".jsonl":
        with path.open(encoding="utf-8") as fh:
            first = next((line for line in fh if line.strip()), "")
        if first and "action_units" in json.loads(first):
            return _track_frames(path), 25.0
        return read_jsonl(path), 25.0
    raise ValueError(f"{path}: unknown format (expected one of {', '.join(_FORMATS)})")


def _track_frames(path: Path) -> list[FapFrame]:
    """FAP frames of a tracker JSON-lines file (frames without a face repeat the last one)."""
    wfm = load_wfm(candide_path())
    fm = load_feature_map()
    fu = fapu_from_neutral(wfm.vertices, fm)
    frames: list[FapFrame] = []
    last: dict[Fap, int] = {}
    with path.open(encoding="utf-8") as fh:
        for line in fh:
            if not line.strip():
                continue
            rec = json.loads(line)
            if rec.get("status", "tracking") in ("tracking", "recovering"):
                last = faps_from_track_record(rec, wfm, fu, feature_map=fm)
            ts = rec.get("timestamp_ms")
            frames.append(FapFrame(len(frames), dict(last), None, None,
                                   int(ts) if isinstance(ts, int | float) else None))
    return frames


def options_from_args(args: argparse.Namespace, frames: list[FapFrame], rate: float
                      ) -> EncoderOptions:
    """Build the encoder options from the command line and the input."""
    if args.mask == "default":
        mask = set(DEFAULT_MASK)
    elif args.mask == "auto":
        mask = set().union(*(fr.faps for fr in frames)) if frames else set(DEFAULT_MASK)
        if any(fr.viseme is not None for fr in frames):
            mask.add(Fap.VISEME)
        if any(fr.expression is not None for fr in frames):
            mask.add(Fap.EXPRESSION)
    else:
        try:
            mask = {Fap(int(x)) for x in args.mask.split(",") if x.strip()}
        except ValueError:
            raise ValueError(f"--mask: expected FAP numbers 1..68, got {args.mask!r}") from None
    return EncoderOptions(
        fap_quant=args.fap_quant,
        intra_period=args.intra_period,
        frame_rate=args.frame_rate if args.frame_rate is not None else rate,
        mask=frozenset(mask),
        plane_start_codes=args.plane_start_codes,
    )


def _cmd_decode(args: argparse.Namespace) -> int:
    frames, err = decode_partial(args.file.read_bytes())
    out = sys.stdout
    for f in frames:
        out.write(format_frame(f) + "\n")
    if err is not None:
        print(f"facetrack: error: {args.file}: {err} ({len(err.frames)} frames decoded)",
              file=sys.stderr)
        return 1
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    frames, rate = load_frames(args.input)
    suffix = args.output.suffix.lower()
    if suffix == ".fba":
        opts = options_from_args(args, frames, rate)
        enc = FbaEncoder(opts)
        chunks = [enc.header()]
        for fr in frames:
            chunks.append(enc.encode_frame(
                fr.faps,
                viseme=fr.viseme if Fap.VISEME in opts.mask else None,
                expression=fr.expression if Fap.EXPRESSION in opts.mask else None,
            ))
        chunks.append(enc.end())
        args.output.write_bytes(b"".join(chunks))
    elif suffix == ".fap":
        write_fap(args.output, FapSequence(tuple(frames), rate, args.input.stem))
    elif suffix == ".jsonl":
        write_jsonl(args.output, frames)
    else:
        raise ValueError(f"{args.output}: unknown format (expected one of {', '.join(_FORMATS)})")
    print(f"{args.input} -> {args.output}: {len(frames)} frames", file=sys.stderr)
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    frames, rate = load_frames(args.input)
    if args.max_frames is not None:
        frames = frames[: args.max_frames]
    player = FapPlayer(load_wfm(candide_path()))
    size = (args.size, args.size)
    originals = read_frames(args.video) if args.video is not None else None

    def images() -> Iterator[np.ndarray]:
        held = {}
        for fr in frames:
            held.update(fr.faps)  # FAPs absent from a frame keep their value
            mesh = player.render(held, size=size)
            if originals is None:
                yield mesh
                continue
            orig = next(originals, None)
            if orig is None:
                return
            yield side_by_side(orig, mesh)

    n = write_frames(images(), args.out, fps=rate)
    print(f"{args.out}: {n} frames", file=sys.stderr)
    return 0
