"""``facetrack model build|info`` and ``facetrack track VIDEO``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the model and tracking subcommands."""
    pm = sub.add_parser("model", help="build or inspect the trained model")
    msub = pm.add_subparsers(dest="model_command", required=True)
    b = msub.add_parser("build", help="train the default model from the data directory")
    b.add_argument("--data-dir", type=Path, default=None, help="default: FACETRACK_DATA_DIR")
    b.add_argument("--out", type=Path, default=None, help="default: <model dir>/default.npz")
    b.add_argument("--no-paper", action="store_true", help="skip the paper-mode model")
    b.add_argument("--seed", type=int, default=0)
    b.set_defaults(func=_cmd_build)
    i = msub.add_parser("info", help="print the model's build summary")
    i.add_argument("path", type=Path, nargs="?", default=None)
    i.set_defaults(func=_cmd_info)

    t = sub.add_parser("track", help="track a face through a video file")
    t.add_argument("video", type=Path)
    t.add_argument("--out", type=Path, required=True, help="JSON lines, one per frame")
    t.add_argument("--mode", choices=("default", "paper"), default="default")
    t.add_argument("--colour", choices=("rgb", "grey"), default="rgb", help="paper mode texture")
    t.add_argument("--overlay", type=Path, default=None, help="mp4 with the mesh drawn")
    t.add_argument("--plot", type=Path, default=None, help="PNG of pose and AUs over time")
    t.add_argument("--model", type=Path, default=None, help="model file (default: built one)")
    t.add_argument("--max-frames", type=int, default=None)
    t.add_argument("--calibration", type=Path, default=None, help="saved calibration JSON")
    t.add_argument("--save-calibration", type=Path, default=None)
    t.add_argument("--no-points", action="store_true", help="omit the 113 points per frame")
    t.set_defaults(func=_cmd_track)


def _progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _cmd_build(args: argparse.Namespace) -> int:
    from .model import (
        BuildOptions,
        build_model,
        default_model_path,
        quality_spearmans,
        save_model,
    )

    out = args.out or default_model_path()
    t0 = time.perf_counter()
    model = build_model(args.data_dir, BuildOptions(seed=args.seed, paper=not args.no_paper),
                        progress=_progress)
    save_model(model, out)
    info = model.info
    print(json.dumps({
        "model": str(out),
        "size_mb": round(out.stat().st_size / 1e6, 2),
        "images": info["n_images"], "used": info["n_used"], "rejected": info["n_rejected"],
        "rejected_reasons": info["rejected_reasons"],
        "fit_residual_median": round(info["fit_residual_median"], 4),
        "paper_variance_explained": info.get("paper_variance_explained"),
        "sdm_validation": [round(r["val_error_after"], 4) for r in info["sdm_report"]],
        "detect_sdm_validation": [round(r["val_error_after"], 4)
                                  for r in info.get("detect_sdm_report") or ()],
        # the fit-quality estimate's rank correlation with the true error on the validation
        # people's converged fits: all, tracking fits, detection-path fits
        "quality_validation_spearman": {k: round(v, 3) for k, v in
                                        quality_spearmans(info.get("quality_report")).items()},
        "seconds": round(time.perf_counter() - t0, 1),
    }, indent=1))
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from .model import default_model_path, load_model

    m = load_model(args.path or default_model_path())
    print(json.dumps(m.info, indent=1))
    return 0


def open_model(path: Path | None):
    """The model at ``path``, or the default one (built when absent)."""
    from .model import ensure_model, load_model

    return load_model(path) if path else ensure_model(progress=_progress)


def _cmd_track(args: argparse.Namespace) -> int:
    import cv2

    from .tracker import Tracker, TrackerOptions

    if not args.video.exists():
        raise ValueError(f"no such video: {args.video}")
    model = open_model(args.model)
    cal = json.loads(args.calibration.read_text()) if args.calibration else None
    tracker = Tracker(model, TrackerOptions(mode=args.mode, colour=args.colour), cal)
    cap = cv2.VideoCapture(str(args.video))
    if not cap.isOpened():
        raise ValueError(f"cannot open video {args.video}")
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    n_total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    writer = None
    rows = []
    args.out.parent.mkdir(parents=True, exist_ok=True)
    k = 0
    t_start = time.perf_counter()
    with args.out.open("w") as f:
        while True:
            ok, frame = cap.read()
            if not ok or (args.max_frames is not None and k >= args.max_frames):
                break
            ts = round(k * 1000.0 / fps)
            res = tracker.track(frame, ts)
            d = {"frame": k, **res.to_json(with_points=not args.no_points)}
            f.write(json.dumps(d) + "\n")
            rows.append(res)
            if args.overlay is not None:
                if writer is None:
                    h, w = frame.shape[:2]
                    args.overlay.parent.mkdir(parents=True, exist_ok=True)
                    writer = cv2.VideoWriter(str(args.overlay), cv2.VideoWriter_fourcc(*"mp4v"),
                                             fps, (w, h))
                writer.write(draw_mesh(frame, res, model.geom.faces))
            k += 1
            if k % 100 == 0:
                el = time.perf_counter() - t_start
                _progress(f"frame {k}/{n_total or '?'}  {k / el:.0f} fps  status {res.status}")
    cap.release()
    if writer is not None:
        writer.release()
    if args.plot is not None:
        plot_track(rows, fps, args.plot)
    if args.save_calibration is not None and tracker.calibration() is not None:
        args.save_calibration.write_text(json.dumps(tracker.calibration(), indent=1))
    states: dict[str, int] = {}
    for r in rows:
        states[str(r.status)] = states.get(str(r.status), 0) + 1
    ms = np.array([r.ms for r in rows]) if rows else np.zeros(1)
    print(json.dumps({"frames": k, "states": states, "ms_mean": round(float(ms.mean()), 3),
                      "ms_median": round(float(np.median(ms)), 3), "out": str(args.out)}))
    return 0


def draw_mesh(frame: np.ndarray, res, faces: np.ndarray) -> np.ndarray:
    """The frame with the tracked mesh drawn (green tracking, orange recovering)."""
    import cv2

    img = frame.copy() if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    colour = {"tracking": (0, 255, 0), "recovering": (0, 160, 255)}.get(str(res.status),
                                                                         (0, 0, 255))
    if res.has_face:
        p = np.round(res.points * 4).astype(np.int32)
        cv2.polylines(img, [p[f] for f in faces], True, colour, 1, cv2.LINE_AA, shift=2)
    cv2.putText(img, f"{res.status} err {res.error:.3f}", (5, 15), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, colour, 1, cv2.LINE_AA)
    return img


def plot_track(rows, fps: float, path: Path) -> None:
    """Plot pose and action units over time into a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .types import AU_NAMES

    t = np.array([r.timestamp_ms for r in rows]) / 1000.0
    pose = np.array([r.pose.as_array() for r in rows])
    aus = np.array([r.action_units for r in rows])
    has = np.array([r.has_face for r in rows])
    pose[~has] = np.nan
    aus[~has] = np.nan
    fig, ax = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    for j, n in enumerate(("rx", "ry", "rz")):
        ax[0].plot(t, np.degrees(pose[:, j]), label=n)
    ax[0].set_ylabel("rotation (deg)")
    for j, n in enumerate(("tx", "ty")):
        ax[1].plot(t, pose[:, 3 + j], label=n)
    ax[1].plot(t, pose[:, 5], label="scale")
    ax[1].set_ylabel("pixels")
    for j, n in enumerate(AU_NAMES):
        ax[2].plot(t, aus[:, j], label=n)
    ax[2].set_ylabel("action units")
    err = np.array([r.error for r in rows], dtype=float)
    ax[3].plot(t, err, "k", lw=0.8, label="fit error")
    codes = {"tracking": 0, "recovering": 1, "detecting": 2, "lost": 3}
    ax[3].plot(t, [codes[str(r.status)] * 0.05 for r in rows], "r.", ms=2,
               label="state (0 track, .05 recover, .1 detect, .15 lost)")
    ax[3].set_ylabel("error / state")
    ax[3].set_xlabel("time (s)")
    for a in ax:
        a.legend(loc="upper right", fontsize=7, ncol=4)
        a.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)



