"""Bitrate of the FBA encoder: kbit/s at 25 fps for several fap_quant and intra periods.

Works on a synthetic sequence (smooth random action units and head pose plus tracking
jitter, mapped to FAPs on CANDIDE-3) or on a tracker JSON-lines file (``--track``, lines
with ``pose`` and ``action_units``). For each setting it prints the FBA bitrate, the size of
the same data as JSON lines (the FAPs, and the tracker's pose + AUs), the encode time and the
closed-loop error: FAPs -> FBA -> decode -> played on the neutral CANDIDE-3 model, mean and
max feature-point error as a fraction of the inter-ocular distance.

    .venv/bin/python bench/bench_fba.py [--track FILE.jsonl] [--frames 750] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.core.candide import load_wfm
from service.core.types import AU_NAMES
from service.fap.fapu import faps_from_track_record, fapu_from_neutral
from service.fap.fba import DEFAULT_MASK, SYMMETRIC_MASK, EncoderOptions, FbaEncoder, decode
from service.fap.player import FapPlayer, feature_error
from service.settings import candide_path

FPS = 25.0


def _smooth(rng, n, k, width):
    x = rng.standard_normal((n + 4 * width, k))
    kern = np.exp(-0.5 * (np.arange(-2 * width, 2 * width + 1) / width) ** 2)
    kern /= kern.sum()
    return np.stack([np.convolve(x[:, j], kern, mode="valid")[:n] for j in range(k)], axis=1)


def synthetic_track(n_frames, seed, noise):
    """Tracker-like records: smooth AUs in [0, 1] (speech-rate jaw) and head pose."""
    rng = np.random.default_rng(seed)
    aus = _smooth(rng, n_frames, len(AU_NAMES), 6) * 2.5
    aus[:, 1] = 0.35 + 0.35 * np.sin(np.cumsum(rng.uniform(0.3, 0.7, n_frames)))  # jaw
    aus = np.clip(aus + noise * rng.standard_normal(aus.shape), -0.3, 1.0)
    pose = _smooth(rng, n_frames, 3, 15) * np.array([1.5, 2.5, 1.0])
    pose += noise * 0.2 * rng.standard_normal(pose.shape)
    return [
        {"frame": k, "status": "tracking", "timestamp_ms": int(k * 1000 / FPS),
         "pose": {"rx": float(pose[k, 0]), "ry": float(pose[k, 1]), "rz": float(pose[k, 2]),
                  "tx": 320.0, "ty": 240.0, "scale": 200.0},
         "action_units": dict(zip(AU_NAMES, (float(a) for a in aus[k]), strict=True))}
        for k in range(n_frames)
    ]


def load_track(path):
    with Path(path).open() as fh:
        return [json.loads(line) for line in fh if line.strip()]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", type=Path, default=None, help="tracker JSON lines")
    ap.add_argument("--frames", type=int, default=750)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.01, help="synthetic AU jitter (std)")
    ap.add_argument("--only-default", action="store_true", help="measure the default only")
    args = ap.parse_args()

    wfm = load_wfm(candide_path())
    fu = fapu_from_neutral(wfm.vertices)
    player = FapPlayer(wfm, fapu=fu)
    records = load_track(args.track) if args.track else synthetic_track(args.frames, args.seed,
                                                                        args.noise)
    faps, targets, last = [], [], {}
    basis = wfm.animation_basis()
    for rec in records:
        if rec.get("status", "tracking") in ("tracking", "recovering"):
            last = faps_from_track_record(rec, wfm, fu, faps=sorted(DEFAULT_MASK))
            alpha = np.array([rec["action_units"].get(n, 0.0) for n in AU_NAMES])
            target = wfm.vertices + basis @ alpha
        faps.append(last)
        targets.append(target)
    n = len(faps)
    seconds = n / FPS
    fap_json = sum(
        len(json.dumps({"index": k, "faps": {str(int(f)): v for f, v in fr.items()}},
                       separators=(",", ":"))) + 1
        for k, fr in enumerate(faps)
    )
    track_json = sum(len(json.dumps({k: rec[k] for k in ("frame", "timestamp_ms", "pose",
                                                          "action_units") if k in rec},
                                    separators=(",", ":"))) + 1 for rec in records)
    src = str(args.track) if args.track else f"synthetic (seed {args.seed}, noise {args.noise})"
    print(f"# {src}: {n} frames = {seconds:.1f} s at {FPS:g} fps, {len(DEFAULT_MASK)} FAPs "
          f"per frame")
    print(f"# JSON lines: FAPs {fap_json * 8 / seconds / 1000:.2f} kbit/s, tracker pose+AUs "
          f"{track_json * 8 / seconds / 1000:.2f} kbit/s")
    print("| fap_quant | intra_period | p_range | mask | kbit/s | ratio to FAP JSON "
          "| encode ms/frame | intra frames | mean err (IOD) | max err (IOD) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    d = EncoderOptions()
    settings = [(q, d.intra_period, d.p_range, sym) for q in (1, 4, 8, 10, 12, 16, 24)
                for sym in (False, True)]
    settings += [(d.fap_quant, p, d.p_range, True) for p in (1, 5, 25, 1000)]
    settings += [(d.fap_quant, d.intra_period, r, True) for r in (1, 2, 3, 6, None)]
    if args.only_default:
        settings = [(d.fap_quant, d.intra_period, d.p_range, True)]
    iod = fu.inter_ocular
    for q, period, p_range, sym in settings:
        opts = EncoderOptions(fap_quant=q, intra_period=period, p_range=p_range,
                              mask=SYMMETRIC_MASK if sym else DEFAULT_MASK, interpolate=sym)
        enc = FbaEncoder(opts)
        t0 = time.perf_counter()
        chunks = [enc.header()] + [enc.encode_frame(fr) for fr in faps] + [enc.end()]
        ms = (time.perf_counter() - t0) * 1000 / n
        data = b"".join(chunks)
        decoded = decode(data)
        errs = np.concatenate([
            feature_error(player.animate(v), targets[k], list(v))
            for k, v in enumerate(fr.interpolated() for fr in decoded)
        ]) / iod
        kbps = len(data) * 8 / seconds / 1000
        n_intra = sum(fr.is_intra for fr in decoded)
        default = " (default)" if opts == EncoderOptions() else ""
        mask = f"{len(opts.mask)} sym" if sym else f"{len(opts.mask)} full"
        print(f"| {q} | {period} | {p_range} | {mask} | {kbps:.2f}{default} "
              f"| {len(data) / fap_json:.3f} | {ms:.2f} | {n_intra} | {errs.mean():.4f} "
              f"| {errs.max():.4f} |")


if __name__ == "__main__":
    main()
