"""Ablations of the default tracker on people the models never saw.

Uses the fold models that ``bench/eval_tracker.py`` saved (``out/fold{k}of{n}.npz``) and the
same person-wise folds (same seed), so each model is evaluated only on its held-out people:

- **stages**: landmark error after 1, 2, 3 and 4 cascade stages from a cascade-box start;
- **start sizes**: one start per detection versus three sizes (0.85, 1, 1.18);
- **calibration**: synthetic sequences tracked with and without per-person calibration
  (shape units and resting expression fixed after 30 frames), error over the frames after.

Run: ``python bench/eval_ablations.py`` (after ``eval_tracker.py --sections cv``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from eval_tracker import markup_error, person_folds  # noqa: E402

from service import settings  # noqa: E402
from service.core.annotations import iter_dataset  # noqa: E402
from service.core.detect import box_iou, detect_cascade, landmark_box  # noqa: E402
from service.core.model import _cached_fits, load_model  # noqa: E402
from service.core.sdm import run_cascade  # noqa: E402
from service.core.synth import synthetic_sequence  # noqa: E402
from service.core.tracker import Tracker, TrackerOptions  # noqa: E402


def stills(model, held_out, max_n: int, rng) -> dict:
    per_stage = {k: [] for k in range(1, len(model.stages) + 1)}
    one_start, three_starts = [], []
    for i in rng.permutation(len(held_out))[:max_n]:
        ad = held_out[i]
        img = cv2.imread(str(ad.ann.image_path))
        truth = landmark_box(ad.ann.points)
        best = max(detect_cascade(img), key=lambda b: box_iou(b, truth), default=None)
        if best is None or box_iou(best, truth) < 0.3:
            continue
        th0 = model.pose_from_box(best.x, best.y, best.width, best.angle)
        for k in per_stage:
            th, _ = run_cascade(img, model.lgeom, model.spec, model.stages[:k], th0)
            per_stage[k].append(markup_error(model, th, ad.ann))
        for opts, out in ((TrackerOptions(start_scales=(1.0,)), one_start),
                          (TrackerOptions(), three_starts)):
            tr = Tracker(model, opts, finder=lambda im, ts, b=best: [b])
            c = tr._best_detection(img, 0)
            if c is not None:
                out.append(markup_error(model, c.theta, ad.ann))
    return {"per_stage": {k: float(np.mean(v)) for k, v in per_stage.items()},
            "one_start": float(np.mean(one_start)), "three_starts": float(np.mean(three_starts)),
            "n": len(per_stage[1])}


def calibration(model, held_out, n_seq: int, rng) -> dict:
    res = {"calibrated": [], "uncalibrated": []}
    for i in rng.permutation(len(held_out))[:n_seq]:
        ad = held_out[i]
        img = cv2.imread(str(ad.ann.image_path))
        for key, n_cal in (("calibrated", 30), ("uncalibrated", 0)):
            tr = Tracker(model, TrackerOptions(calibration_frames=n_cal))
            errs = []
            seq = synthetic_sequence(img, ad.ann.points, ad.theta, np.random.default_rng(int(i)),
                                     n_frames=150)
            for k, fr in enumerate(seq):
                r = tr.track(fr.image, fr.timestamp_ms)
                if k < 40 or not r.has_face:
                    continue
                head = model.heads[ad.ann.markup.name]
                th = np.concatenate([r.pose.as_array(), r.shape_units, r.action_units + tr._au0])
                iod = np.linalg.norm(fr.points[ad.ann.markup.eye_outer[0]]
                                     - fr.points[ad.ann.markup.eye_outer[1]])
                errs.append(np.linalg.norm(head.points(model.geom, th) - fr.points, axis=1).mean()
                            / iod)
            res[key].append(float(np.mean(errs)) if errs else float("nan"))
    return {k: float(np.nanmean(v)) for k, v in res.items()} | {"n_sequences": n_seq}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--models", type=Path, default=ROOT / "out")
    ap.add_argument("--max-stills", type=int, default=60)
    ap.add_argument("--n-synth", type=int, default=4)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "eval_ablations.json")
    args = ap.parse_args()
    data = settings.data_dir()
    fits = _cached_fits(data, data / "candide3" / "candide3.wfm", list(iter_dataset(data)), 2,
                        None)
    rng = np.random.default_rng(0)
    folds = person_folds(fits[0], args.folds, rng)  # same seed and order as eval_tracker
    out: dict = {"command": " ".join(sys.argv), "folds": []}
    for fi, held in enumerate(folds):
        path = args.models / f"fold{fi + 1}of{args.folds}.npz"
        if not path.exists():
            print(f"missing {path}: run eval_tracker.py --sections cv first", file=sys.stderr)
            return 2
        model = load_model(path)
        held_out = [a for a in fits[0] if a.ann.person in held]
        r = {"stills": stills(model, held_out, args.max_stills, rng),
             "calibration": calibration(model, held_out, args.n_synth, rng)}
        print(json.dumps({f"fold{fi + 1}": r}), flush=True)
        out["folds"].append(r)
    args.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
