"""Real clips without ground truth: how the trackers' points move against each other (issue 10).

The clips (webcam and talking-head videos of people no model trained on) have no markup, so
no method's error can be measured on them. What can be measured is how alike the methods'
points *move*: for each pair of methods and each of the 15 points every markup means alike
(``eval_heldout.SEMANTIC15``), the difference of their positions, minus its mean over the
clip (a constant convention or person offset does not count), over the inter-ocular
distance (outer eye corners, the mean of both methods'). With MediaPipe FaceMesh and dlib as
two independent references, a tracker whose motion disagrees with both by more than they
disagree with each other follows the face worse; when ours agrees with each of them as
closely as they agree with each other, the three are alike within what this can tell.
Each tracker's own offset-free RMS error is estimated from the three pairs it forms with
MediaPipe and dlib (:func:`three_cornered_hat`). Also per method: jitter, the median over
frames of the mean over the 15 points of ``|p_k - (p_{k-1} + p_{k+1}) / 2|`` over the IOD
(true motion included: compare methods on the same clip only), and the frames with no
result.

- ours: ``Tracker.track`` on every frame (frames not ``tracking`` have no result);
- MediaPipe: FaceMesh in its tracking mode, read as iBUG points (``mediapipe68``);
- dlib: ``shape_predictor_68`` from its HOG box on every frame (its previous landmarks' box
  when HOG finds none), as ``eval_pose`` runs it.

Run::

    .venv/bin/python bench/eval_agreement.py --models current=models/default.npz \\
        --out out/agreement.json
"""

from __future__ import annotations

import sys
from itertools import combinations
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_peers import Peer, log  # noqa: E402
from eval_heldout import (  # noqa: E402
    SEMANTIC15,
    bench_parser,
    parse_models,
    parse_or_print,
    save_run,
)
from eval_pose import CLIPS  # noqa: E402
from mediapipe68 import mapping, to68  # noqa: E402

from service import settings  # noqa: E402
from service.core.detect import landmark_box  # noqa: E402
from service.core.tracker import Tracker  # noqa: E402
from service.core.video import read_frames  # noqa: E402


def _dlib_box(peer, prev):
    boxes, _ = peer.hog(0, 640)
    if boxes:
        return max(boxes, key=lambda b: (b[2] - b[0]) * (b[3] - b[1]))
    if prev is None:
        return None
    lb = landmark_box(prev)
    return (lb.x - 0.515 * lb.width, lb.y - 0.6 * lb.width,
            lb.x + 0.515 * lb.width, lb.y + 0.43 * lb.width)


def track_clip(models: dict, peer, mp68: dict, frames: list) -> dict[str, np.ndarray]:
    """Every method's (F, 68, 2) points on ``frames`` (NaN: no result)."""
    out = {n: np.full((len(frames), 68, 2), np.nan) for n in [*models, "mediapipe", "dlib"]}
    trs = {n: Tracker(m, opt) for n, (m, opt) in models.items()}
    prev = None
    for k, f in enumerate(frames):
        for n, tr in trs.items():
            r = tr.track(f, k * 40)
            if str(r.status) == "tracking":
                out[n][k] = r.landmarks
        peer.image(f)
        mesh, _ = peer.mesh("video", key="clip", reset=k == 0)
        if mesh is not None:
            out["mediapipe"][k] = to68(mesh, mp68)
        box = _dlib_box(peer, prev)
        if box is not None:
            prev, _ = peer.predict(box)
            out["dlib"][k] = prev
    return out


def compare(pts: dict[str, np.ndarray], rows=SEMANTIC15) -> dict:
    """Offset-free disagreement of every pair, and every method's jitter, over the IOD."""
    rows = list(rows)
    res: dict = {"pairs": {}, "jitter": {}, "no_result": {}}
    for n, p in pts.items():
        ok = np.all(np.isfinite(p), axis=(1, 2))
        res["no_result"][n] = int((~ok).sum())
        iod = np.linalg.norm(p[:, 45] - p[:, 36], axis=1)
        q = p[:, rows]
        j = np.linalg.norm(q[1:-1] - (q[:-2] + q[2:]) / 2, axis=2).mean(1) / iod[1:-1]
        res["jitter"][n] = float(np.nanmedian(j))
    for a, b in combinations(pts, 2):
        pa, pb = pts[a], pts[b]
        ok = np.all(np.isfinite(pa), axis=(1, 2)) & np.all(np.isfinite(pb), axis=(1, 2))
        if ok.sum() < 10:
            continue
        iod = 0.5 * (np.linalg.norm(pa[ok, 45] - pa[ok, 36], axis=1)
                     + np.linalg.norm(pb[ok, 45] - pb[ok, 36], axis=1))
        d = (pa[ok][:, rows] - pb[ok][:, rows]) / iod[:, None, None]  # (F, P, 2)
        off = d - d.mean(0, keepdims=True)
        res["pairs"][f"{a}~{b}"] = {
            "offset_free": float(np.linalg.norm(off, axis=2).mean()),
            "offset_free_rms": float(np.sqrt((off ** 2).sum(2).mean())),
            "mean": float(np.linalg.norm(d, axis=2).mean()),
            "per_point_offset_free": np.linalg.norm(off, axis=2).mean(0).round(4).tolist(),
            "frames": int(ok.sum()),
        }
    res["own"] = three_cornered_hat(res["pairs"], list(pts))
    return res


def three_cornered_hat(pairs: dict, names: list[str]) -> dict:
    """Each method's own offset-free RMS error from the three pairs of it and two others.

    If the methods' errors are independent, ``d_ab^2 = e_a^2 + e_b^2``, so
    ``e_a^2 = (d_ab^2 + d_ac^2 - d_bc^2) / 2`` (the "three-cornered hat" of clock
    comparisons). Every tracker is scored against MediaPipe and dlib; correlated errors
    (all trained on iBUG markups) make the estimates low, alike for every method.
    """
    def d2(a, b):
        v = pairs.get(f"{a}~{b}") or pairs.get(f"{b}~{a}")
        return None if v is None else v["offset_free_rms"] ** 2

    out = {}
    refs = ("mediapipe", "dlib")
    for n in names:
        if n in refs:
            continue
        ab, ac, bc = d2(n, refs[0]), d2(n, refs[1]), d2(*refs)
        if None in (ab, ac, bc):
            continue
        out[n] = float(np.sqrt(max(0.0, (ab + ac - bc) / 2)))
        out.setdefault(refs[0], float(np.sqrt(max(0.0, (ab + bc - ac) / 2))))
        out.setdefault(refs[1], float(np.sqrt(max(0.0, (ac + bc - ab) / 2))))
    return out


def tables(res: dict) -> str:
    lines = []
    for clip, r in res["clips"].items():
        pairs = r["pairs"]
        lines += [f"\n**{clip}** ({r['frames']} frames): offset-free disagreement of each pair "
                  "(15 points, over the IOD; mean with offsets in brackets)\n",
                  "| pair | offset-free | mean | frames |", "|---|---|---|---|"]
        for k, v in pairs.items():
            lines.append(f"| {k} | {v['offset_free']:.4f} | ({v['mean']:.4f}) | {v['frames']} |")
        lines += ["", "| method | own offset-free RMS error (three-cornered hat, with the "
                  "first tracker for the peers) | jitter (15 points, over the IOD) | "
                  "frames without a result |", "|---|---|---|---|"]
        for n, j in r["jitter"].items():
            own = r.get("own", {}).get(n)
            lines.append(f"| {n} | {'-' if own is None else f'{own:.4f}'} | {j:.4f} | "
                         f"{r['no_result'][n]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = bench_parser("agreement.json")
    ap.description = __doc__.splitlines()[0]
    ap.add_argument("--max-frames", type=int, default=None, help="per clip")
    args = parse_or_print(ap, argv, tables)
    if args is None:
        return 0
    models = parse_models(args.models)
    data = settings.data_dir()
    peer = Peer()
    if "mediapipe" not in peer.info:
        raise SystemExit("MediaPipe is not in .venv-peers (bench_peers.py says how)")
    mp68 = mapping(peer, data, log=log)
    res: dict = {"command": " ".join(sys.argv), "peer": peer.info, "clips": {}}
    for clip in CLIPS:
        frames = list(read_frames(data / "faces" / clip, args.max_frames))
        r = compare(track_clip(models, peer, mp68, frames))
        r["frames"] = len(frames)
        res["clips"][Path(clip).stem] = r
        log(f"{clip}: " + ", ".join(f"{k} {v['offset_free']:.4f}"
                                    for k, v in r["pairs"].items()))
    peer.close()
    return save_run(args.out, res, tables)


if __name__ == "__main__":
    raise SystemExit(main())
