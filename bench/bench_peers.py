"""Peer benchmark: our tracker against dlib's 68-point shape predictor (issue 2).

dlib is a *benchmark peer only*; the product never imports it. It lives in a separate,
git-ignored venv ``.venv-peers`` (dlib-bin + face_recognition_models, which ships
``shape_predictor_68_face_landmarks.dat``). This script runs under the product venv and
calls dlib in a subprocess of ``.venv-peers/bin/python`` (``--peer-worker``) over
stdin/stdout, so the product venv never needs dlib and dlib's venv never needs our package.

Run (about 15-25 minutes on 2 cores, most of it building the hold-out model once)::

    python3 -m venv .venv-peers
    .venv-peers/bin/pip install dlib-bin face_recognition_models 'numpy<2' \
        'opencv-python-headless<5' absl-py attrs flatbuffers 'protobuf<5' matplotlib
    .venv-peers/bin/pip install --no-deps mediapipe==0.10.14   # optional: FaceMesh peer
    .venv/bin/python bench/bench_peers.py --out out/bench_peers.json

The hold-out model (every annotated face except the evaluation people) is cached in
``out/holdout.npz`` and reused when its person list matches.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "out"
HOLDOUT = OUT / "holdout.npz"
PEER_PY = ROOT / ".venv-peers" / "bin" / "python"
EVAL_SOURCES = ("helen_test", "helen_subset")
IMM_PERSONS = tuple(f"imm{i}" for i in range(31, 41))


#: Largest CANDIDE-3 fit residual (over the IOD) of a still rendered as a synthetic sequence:
#: a render's ground truth is its fit, so the benchmarks keep the stills they had while
#: training rejected fits above this too (it accepts up to ``MAX_FIT_RESIDUAL`` since).
SYNTH_MAX_RESIDUAL = 0.08


def render_stills(accepted: list, n: int, keep=lambda ad: True) -> list:
    """The first ``n`` of ``accepted`` (``fit_dataset``) fitted within SYNTH_MAX_RESIDUAL."""
    return [ad for ad in accepted if ad.residual <= SYNTH_MAX_RESIDUAL and keep(ad)][:n]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def eval_annotations(data_dir):
    """The evaluation faces and the set of their persons (excluded from the hold-out model)."""
    from service.core.annotations import iter_dataset

    anns = [
        a
        for a in iter_dataset(data_dir)
        if a.source in EVAL_SOURCES or (a.source == "imm" and a.person in IMM_PERSONS)
    ]
    return anns, sorted({a.person for a in anns})


def holdout_model(data_dir, held_out: list[str]):
    """Build (or reuse) the model trained without ``held_out`` persons."""
    from service.core.model import BuildOptions, build_model, load_model, save_model

    meta = HOLDOUT.with_suffix(".json")
    if HOLDOUT.exists() and meta.exists() and json.loads(meta.read_text()) == held_out:
        log(f"reusing {HOLDOUT}")
        return load_model(HOLDOUT)
    ho = set(held_out)
    t0 = time.perf_counter()
    m = build_model(
        data_dir, BuildOptions(person_filter=lambda p: p not in ho), progress=lambda s: log(s)
    )
    save_model(m, HOLDOUT)
    meta.write_text(json.dumps(held_out))
    log(f"hold-out model built in {time.perf_counter() - t0:.0f} s")
    return load_model(HOLDOUT)


# --------------------------------------------------------------------------- dlib peer worker
# Runs under .venv-peers/bin/python. Framed protocol on stdin: 4-byte little-endian length,
# JSON header, then (op "image") h*w*3 BGR bytes. One JSON line answers each request.


def peer_worker() -> int:
    import struct
    from importlib.metadata import version

    import dlib
    import face_recognition_models

    dat = face_recognition_models.pose_predictor_model_location()
    pred = dlib.shape_predictor(dat)
    hog = dlib.get_frontal_face_detector()
    inp, out = sys.stdin.buffer, sys.stdout
    rgb = None
    info = {
        "dlib": dlib.__version__,
        "model": Path(dat).name,
        "face_recognition_models": version("face_recognition_models"),
    }
    try:  # MediaPipe's FaceMesh (legacy solution, models bundled in its wheel): optional
        import mediapipe as mp

        info["mediapipe"] = mp.__version__
    except ImportError:
        mp = None
    meshes: dict = {}
    out.write(json.dumps(info) + "\n")
    out.flush()
    while True:
        raw = inp.read(4)
        if len(raw) < 4:
            return 0
        hdr = json.loads(inp.read(struct.unpack("<I", raw)[0]))
        if hdr["op"] == "image":
            h, w = hdr["h"], hdr["w"]
            bgr = np.frombuffer(inp.read(h * w * 3), np.uint8).reshape(h, w, 3)
            rgb = np.ascontiguousarray(bgr[:, :, ::-1])
            ans: dict = {}
        elif hdr["op"] == "predict":
            l_, t_, r_, b_ = (int(round(v)) for v in hdr["rect"])
            rect = dlib.rectangle(l_, t_, r_, b_)
            t0 = time.perf_counter()
            sh = pred(rgb, rect)
            ms = (time.perf_counter() - t0) * 1e3
            ans = {"pts": [[sh.part(i).x, sh.part(i).y] for i in range(68)], "ms": ms}
        elif hdr["op"] == "hog":
            # HOG on the image scaled to at most max_side pixels (big HELEN photos take
            # tens of seconds at full size); boxes are returned in full-image pixels
            import cv2

            t0 = time.perf_counter()
            k = min(1.0, float(hdr.get("max_side", 640)) / max(rgb.shape[:2]))
            small = (
                rgb if k == 1.0 else cv2.resize(rgb, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
            )
            dets = hog(small, int(hdr.get("upsample", 0)))
            ms = (time.perf_counter() - t0) * 1e3
            ans = {
                "boxes": [[d.left() / k, d.top() / k, d.right() / k, d.bottom() / k] for d in dets],
                "ms": ms,
            }
        elif hdr["op"] == "mesh":
            # MediaPipe FaceMesh on the current image: 468 (x, y, z) in pixels (z at x's
            # scale), or null. mode "static": every image on its own (own face detector);
            # "video": one tracking graph per key (reset: a new one), as an app runs it.
            if mp is None:
                ans = {"error": "mediapipe is not installed in .venv-peers"}
            else:
                key = (hdr.get("mode", "static"), hdr.get("key", ""))
                if hdr.get("reset") and key in meshes:
                    meshes.pop(key).close()
                if key not in meshes:
                    meshes[key] = mp.solutions.face_mesh.FaceMesh(
                        static_image_mode=key[0] == "static",
                        max_num_faces=int(hdr.get("max_faces", 1)),
                        refine_landmarks=bool(hdr.get("refine", True)),
                        min_detection_confidence=0.5, min_tracking_confidence=0.5)
                t0 = time.perf_counter()
                r = meshes[key].process(rgb)
                ms = (time.perf_counter() - t0) * 1e3
                h, w = rgb.shape[:2]
                faces = [[[p.x * w, p.y * h, p.z * w] for p in f.landmark[:468]]
                         for f in (r.multi_face_landmarks or [])]
                ans = {"pts": faces[0] if faces else None, "faces": faces, "ms": ms}
        else:
            ans = {"error": f"unknown op {hdr['op']}"}
        out.write(json.dumps(ans) + "\n")
        out.flush()


class Peer:
    """Client of :func:`peer_worker` in the ``.venv-peers`` subprocess."""

    def __init__(self) -> None:
        import subprocess

        if not PEER_PY.exists():
            raise SystemExit(f"{PEER_PY} missing: create .venv-peers (see the module docstring)")
        self.proc = subprocess.Popen(
            [str(PEER_PY), __file__, "--peer-worker"], stdin=subprocess.PIPE, stdout=subprocess.PIPE
        )
        self.info = json.loads(self.proc.stdout.readline())

    def _ask(self, hdr: dict, payload: bytes = b"") -> dict:
        import struct

        h = json.dumps(hdr).encode()
        self.proc.stdin.write(struct.pack("<I", len(h)) + h + payload)
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def image(self, bgr) -> None:
        bgr = np.ascontiguousarray(bgr)
        self._ask({"op": "image", "h": bgr.shape[0], "w": bgr.shape[1]}, bgr.tobytes())

    def predict(self, ltrb) -> tuple[np.ndarray, float]:
        a = self._ask({"op": "predict", "rect": [float(v) for v in ltrb]})
        return np.asarray(a["pts"], np.float64), a["ms"]

    def hog(self, upsample: int = 0, max_side: int = 640) -> tuple[list, float]:
        a = self._ask({"op": "hog", "upsample": upsample, "max_side": max_side})
        return a["boxes"], a["ms"]

    def mesh(self, mode: str = "static", key: str = "", reset: bool = False,
             refine: bool = True, max_faces: int = 1) -> tuple[np.ndarray | None, float]:
        """MediaPipe FaceMesh on the current image: (468, 3) pixels or None, and its ms.

        With ``max_faces`` > 1 the first array is (n, 468, 3) (n may be 0).
        """
        a = self._ask({"op": "mesh", "mode": mode, "key": key, "reset": reset,
                       "refine": refine, "max_faces": max_faces})
        if "error" in a:
            raise RuntimeError(a["error"])
        if max_faces > 1:
            return np.asarray(a["faces"], np.float64).reshape(-1, 468, 3), a["ms"]
        return (None if a["pts"] is None else np.asarray(a["pts"], np.float64)), a["ms"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


# --------------------------------------------------------------------------- metrics

INNER49 = np.array([i for i in range(17, 68) if i not in (60, 64)])
FAIL = 0.1


def ltrb(box) -> tuple[float, float, float, float]:
    return (
        box.x - box.width / 2,
        box.y - box.height / 2,
        box.x + box.width / 2,
        box.y + box.height / 2,
    )


def imm_pairs():
    """(iBUG mix rows, IMM mix rows) over the CANDIDE vertices both tables share."""
    from service.core.annotations import IBUG68, IMM58

    vi = {int(v): k for k, v in enumerate(IBUG68.vertices)}
    vm = {int(v): k for k, v in enumerate(IMM58.vertices)}
    common = sorted(set(vi) & set(vm))
    return (
        IBUG68.mix[[vi[v] for v in common]],
        IMM58.mix[[vm[v] for v in common]],
        np.array(common),
    )


def errors68(pred, truth) -> dict:
    """Point-to-point errors over the outer-eye-corner distance (36, 45)."""
    iod = float(np.linalg.norm(truth[36] - truth[45]))
    d = np.linalg.norm(pred - truth, axis=1) / iod
    return {"all68": float(d.mean()), "inner49": float(d[INNER49].mean())}


def errors_imm(pred68, truth58, pairs) -> dict:
    """Errors on the IMM-58 / iBUG-68 correspondences over IMM's outer-eye-corner distance.

    ``inner49`` here is the subset of correspondences without a jaw point (iBUG >= 17).
    """
    mi, mm, _ = pairs
    iod = float(np.linalg.norm(truth58[21] - truth58[13]))
    d = np.linalg.norm(mi @ pred68 - mm @ truth58, axis=1) / iod
    no_jaw = ~np.any(mi[:, :17] > 0, axis=1)
    return {"imm_common": float(d.mean()), "inner49": float(d[no_jaw].mean())}


def summary(vals) -> dict:
    v = np.asarray(vals, float)
    if v.size == 0:
        return {"n": 0}
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "fail": float(np.mean(v > FAIL)),
    }


# --------------------------------------------------------------------------- stills


def eval_stills(model, anns, peer, limit: int | None) -> dict:
    import cv2

    from service.core.detect import box_iou, detect_cascade, landmark_box
    from service.core.tracker import Tracker

    pairs = imm_pairs()
    rows: list[dict] = []
    n_miss: dict[str, int] = {}
    n_hog_miss: dict[str, int] = {}
    hog_rel = []  # dlib HOG box relative to the landmark box: (dx/w, dy/w, w_hog/w, h_hog/w)
    for k, a in enumerate(anns[:limit] if limit else anns):
        img = cv2.imread(str(a.image_path), cv2.IMREAD_COLOR)
        truth_box = landmark_box(a.points)
        boxes = detect_cascade(img)
        best = max(boxes, key=lambda b: box_iou(b, truth_box), default=None)
        src = a.source
        peer.image(img)
        row: dict = {"source": src, "image": a.image_path.name}
        if best is None or box_iou(best, truth_box) < 0.3:
            n_miss[src] = n_miss.get(src, 0) + 1
        else:
            box = best
            tr = Tracker(model, finder=lambda im, ts, b=box: [b])
            t0 = time.perf_counter()
            r = tr.detect(img)
            ours_ms = (time.perf_counter() - t0) * 1e3
            if r.has_face and r.landmarks.shape == (68, 2):
                row["ours_haar"] = _score(r.landmarks, a, pairs)
                row["ours_haar"]["ms"] = ours_ms
            else:
                row["ours_haar"] = None  # no face: counted as a failure
            pts, ms = peer.predict(ltrb(box))
            row["dlib_haar"] = _score(pts, a, pairs)
            row["dlib_haar"]["ms"] = ms
        hboxes, hog_ms = peer.hog(0, 640)
        row["hog_ms"] = hog_ms
        hb = [_box_from_ltrb(b) for b in hboxes]
        hbest = max(hb, key=lambda b: box_iou(b, truth_box), default=None)
        if hbest is None or box_iou(hbest, truth_box) < 0.3:
            n_hog_miss[src] = n_hog_miss.get(src, 0) + 1
        else:
            l_, t_, r_, b_ = ltrb(hbest)
            pts, ms = peer.predict((l_, t_, r_, b_))
            row["dlib_hog"] = _score(pts, a, pairs)
            row["dlib_hog"]["ms"] = ms
            if src != "imm":
                w = truth_box.width
                hog_rel.append(
                    (
                        (hbest.x - truth_box.x) / w,
                        (hbest.y - truth_box.y) / w,
                        hbest.width / w,
                        hbest.height / w,
                    )
                )
        rows.append(row)
        if (k + 1) % 50 == 0:
            log(f"stills: {k + 1}/{len(anns)}")
    return {
        "rows": rows,
        "haar_miss": n_miss,
        "hog_miss": n_hog_miss,
        "hog_rel": np.median(np.array(hog_rel), axis=0).tolist() if hog_rel else None,
    }


def _box_from_ltrb(b):
    from service.core.types import Box

    l_, t_, r_, b_ = b
    return Box((l_ + r_) / 2, (t_ + b_) / 2, float(r_ - l_), float(b_ - t_), 0.0, 1.0, "dlib")


def _score(pred68, a, pairs) -> dict:
    if a.points.shape[0] == 68:
        return errors68(pred68, a.points)
    return errors_imm(pred68, a.points, pairs)


def table_stills(res: dict) -> list[str]:
    groups = {
        "HELEN test (helen_test + helen_subset)": ("helen_test", "helen_subset"),
        "IMM persons 31-40": ("imm",),
    }
    lines = [
        "| set | method (start box) | n | detector misses | no result | mean | median | "
        "fail >0.1 | inner-49 mean | inner-49 median | ms/face (landmarks only) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    both = ("ours_haar", "dlib_haar", "dlib_hog")
    for gname, srcs, same in [(g, x, False) for g, x in groups.items()] + [
        (g + ", same faces (all three started)", x, True) for g, x in groups.items()
    ]:
        rows = [
            r
            for r in res["rows"]
            if r["source"] in srcs and (not same or all(m in r for m in both))
        ]
        key = "all68" if srcs[0] != "imm" else "imm_common"
        for meth, label, misses in (
            ("ours_haar", "ours, default mode (Haar)", res["haar_miss"]),
            ("dlib_haar", "dlib 68 (same Haar box)", res["haar_miss"]),
            ("dlib_hog", "dlib 68 (own HOG box)", res["hog_miss"]),
        ):
            vals, inner, ms, n_none = [], [], [], 0
            for r in rows:
                if meth not in r:
                    continue
                if r[meth] is None:
                    n_none += 1
                    vals.append(np.inf)
                    continue
                vals.append(r[meth][key])
                inner.append(r[meth].get("inner49", np.nan))
                ms.append(r[meth]["ms"])
            s = summary(vals)  # no result counts as a failure; mean over results only
            if n_none:
                fin = [v for v in vals if np.isfinite(v)]
                s["mean"], s["median"] = float(np.mean(fin)), float(np.median(vals))
            si = summary([v for v in inner if np.isfinite(v)])
            nm = "-" if same else sum(misses.get(x, 0) for x in srcs)
            fmt = lambda d, f: f"{d[f]:.4f}" if d.get("n") else "-"  # noqa: E731
            lines.append(
                f"| {gname} | {label} | {s['n']} | {nm} | {n_none} | {fmt(s, 'mean')} | "
                f"{fmt(s, 'median')} | {fmt(s, 'fail')} | {fmt(si, 'mean')} | "
                f"{fmt(si, 'median')} | {np.median(ms):.2f} |"
            )
    return lines


# --------------------------------------------------------------------------- synthetic video


def eval_synth(model, anns, peer, n_seq: int, n_frames: int, hog_rel, rng) -> dict:
    import cv2

    from service import settings
    from service.core.adaptations import fit_dataset
    from service.core.detect import box_iou, detect_cascade, landmark_box
    from service.core.synth import synthetic_sequence
    from service.core.tracker import Tracker

    data = settings.data_dir()
    pool = [a for a in anns if a.source == "helen_test"]
    pick = rng.choice(len(pool), size=min(3 * n_seq, len(pool)), replace=False)
    accepted, _ = fit_dataset(
        data, data / "candide3" / "candide3.wfm", n_workers=1, anns=[pool[i] for i in pick]
    )
    stills = render_stills(accepted, n_seq)
    # fallback (e.g. --limit runs on IMM only): the relation measured on all HELEN-test stills
    rel = np.asarray(hog_rel if hog_rel is not None else (0.0, -0.085, 1.03, 1.03))
    meths = ("ours_track", "dlib_prev", "dlib_haar")
    errs = {m: np.full((len(stills), n_frames), np.inf) for m in meths}
    inner = {m: np.full((len(stills), n_frames), np.nan) for m in meths}
    resid = {m: np.full((len(stills), n_frames, 68, 2), np.nan) for m in meths}
    ms = {m: [] for m in meths}
    for si, ad in enumerate(stills):
        img = cv2.imread(str(ad.ann.image_path), cv2.IMREAD_COLOR)
        tr = Tracker(model)
        prev = None
        seq_rng = np.random.default_rng(1000 + si)
        for k, fr in enumerate(
            synthetic_sequence(img, ad.ann.points, ad.theta, seq_rng, n_frames=n_frames)
        ):
            truth = fr.points
            iod = float(np.linalg.norm(truth[36] - truth[45]))
            t0 = time.perf_counter()
            r = tr.track(fr.image, fr.timestamp_ms)
            ms["ours_track"].append((time.perf_counter() - t0) * 1e3)
            preds = {}
            if r.has_face and r.landmarks.shape == (68, 2):
                preds["ours_track"] = r.landmarks
            peer.image(fr.image)
            # dlib, video style (the usual dlib tracking loop): its own HOG detector until
            # it finds a face, then each frame starts from the previous frame's landmarks
            # mapped to a HOG-like box (median HOG-box / landmark-box relation measured on
            # the stills). No re-detection: dlib gives no fit confidence to trigger one.
            if prev is None:
                hb, _ = peer.hog(0)
                prev_box = hb[0] if hb else None
            else:
                lb = landmark_box(prev)
                cx, cy = lb.x + rel[0] * lb.width, lb.y + rel[1] * lb.width
                w, h = rel[2] * lb.width, rel[3] * lb.width
                prev_box = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
            if prev_box is not None:
                p, m = peer.predict(prev_box)
                ms["dlib_prev"].append(m)
                preds["dlib_prev"] = p
                prev = p
            # dlib, detector style: every frame from the Haar box that best overlaps the
            # truth (IoU >= 0.3, as on the stills: an oracle choice among the cascade's
            # boxes); a frame without one counts as a failure
            tb = landmark_box(truth)
            haar = [b for b in detect_cascade(fr.image) if box_iou(b, tb) >= 0.3]
            if haar:
                best = max(haar, key=lambda b: box_iou(b, tb))
                p, m = peer.predict(ltrb(best))
                ms["dlib_haar"].append(m)
                preds["dlib_haar"] = p
            for meth, p in preds.items():
                d = np.linalg.norm(p - truth, axis=1) / iod
                errs[meth][si, k] = d.mean()
                inner[meth][si, k] = d[INNER49].mean()
                resid[meth][si, k] = (p - truth) / iod
        log(
            f"synth {si + 1}/{len(stills)}: "
            + ", ".join(f"{m} {np.median(errs[m][si]):.3f}" for m in meths)
            + " (median)"
        )
    out = {
        "n_sequences": len(stills),
        "n_frames": n_frames,
        "stills": [ad.ann.image_path.name for ad in stills],
    }
    for meth in meths:
        e = errs[meth]
        fin = np.isfinite(e)
        rr = resid[meth]
        # jitter: second difference of the error vector (prediction - truth), so the true
        # motion cancels: mean over points of |r_k - (r_{k-1} + r_{k+1}) / 2|, IOD units
        j = np.linalg.norm(rr[:, 1:-1] - (rr[:, :-2] + rr[:, 2:]) / 2, axis=-1).mean(axis=-1)
        out[meth] = {
            "mean": float(e[fin].mean()),
            "median": float(np.median(e[fin])),
            "fail": float(np.mean(~(e <= FAIL))),
            "inner49_mean": float(np.nanmean(inner[meth])),
            "jitter": float(np.nanmedian(j)),
            "seq_lost_at_end": int(np.sum(~(e[:, -1] <= FAIL))),
            "ms": float(np.median(ms[meth])) if ms[meth] else None,
        }
    return out


def table_synth(res: dict) -> list[str]:
    label = {
        "ours_track": "ours, `Tracker.track` (default mode, own finder)",
        "dlib_prev": "dlib 68, box from previous frame's landmarks (start: own HOG)",
        "dlib_haar": "dlib 68, best-IoU Haar box of every frame (oracle pick)",
    }
    lines = [
        "| method | mean | median | fail >0.1 | inner-49 mean | jitter (median) | "
        "sequences failed at last frame | ms/frame (landmarks only) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, lab in label.items():
        r = res[m]
        lines.append(
            f"| {lab} | {r['mean']:.4f} | {r['median']:.4f} | {r['fail']:.3f} | "
            f"{r['inner49_mean']:.4f} | {r['jitter']:.4f} | {r['seq_lost_at_end']}"
            f"/{res['n_sequences']} | {r['ms']:.2f} |"
        )
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build-only", action="store_true")
    ap.add_argument("--peer-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--limit", type=int, default=None, help="first N stills only (smoke test)")
    ap.add_argument("--n-synth", type=int, default=8)
    ap.add_argument("--n-frames", type=int, default=150)
    ap.add_argument("--out", type=Path, default=OUT / "bench_peers.json")
    ap.add_argument(
        "--tables-from",
        type=Path,
        default=None,
        help="print the markdown tables of a saved --out JSON and exit",
    )
    ap.add_argument(
        "--model",
        type=Path,
        default=None,
        help="use this model instead of the hold-out one (smoke tests only: in-sample)",
    )
    args = ap.parse_args(argv)
    if args.peer_worker:
        return peer_worker()
    if args.tables_from is not None:
        res = json.loads(args.tables_from.read_text())
        print("\n".join(table_stills(res["stills"])))
        if res["synth"]:
            print("\n" + "\n".join(table_synth(res["synth"])))
        return 0
    sys.path.insert(0, str(ROOT))
    from service import settings

    data_dir = settings.data_dir()
    anns, held_out = eval_annotations(data_dir)
    log(f"{len(anns)} evaluation faces, {len(held_out)} held-out persons")
    if args.model is not None:
        from service.core.model import load_model

        model = load_model(args.model)
    else:
        model = holdout_model(data_dir, held_out)
    if args.build_only:
        return 0
    peer = Peer()
    log(f"peer: dlib {peer.info}")
    t0 = time.perf_counter()
    st = eval_stills(model, anns, peer, args.limit)
    log(f"stills done in {time.perf_counter() - t0:.0f} s; HOG box rel. {st['hog_rel']}")
    t0 = time.perf_counter()
    sy = (
        eval_synth(
            model, anns, peer, args.n_synth, args.n_frames, st["hog_rel"], np.random.default_rng(0)
        )
        if args.n_synth
        else None
    )
    log(f"synth done in {time.perf_counter() - t0:.0f} s")
    peer.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"peer": peer.info, "stills": st, "synth": sy}, indent=1))
    print("\n".join(table_stills(st)))
    if sy:
        print()
        print("\n".join(table_synth(sy)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
