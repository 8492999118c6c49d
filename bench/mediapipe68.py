"""MediaPipe FaceMesh as a 68-point peer: its 468 vertices mapped onto the iBUG-68 markup.

FaceMesh's vertices are not the iBUG points (the jaw line, the brows' ridge and the inner lips
sit elsewhere), so each iBUG point is read as an affine combination (weights summing to one)
of the ``K`` mesh vertices nearest to it on average, with the weights fitted by least squares
on annotated *training* stills (``annotations.iter_dataset``: HELEN, AFW, LFPW train; never
the held-out people). That is the most favourable reading of the mesh a linear map allows,
so MediaPipe's error is not inflated by a convention difference. The map is cached in
``out/mediapipe68.json`` with the images it was fitted on.

Used by ``eval_heldout.py`` (stills, synthetic video) and ``eval_pose.py`` (the independent
head pose on real clips). FaceMesh runs in ``.venv-peers`` (see ``bench_peers.py``).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "out" / "mediapipe68.json"
K = 4


def _fit_point(cand: np.ndarray, target: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Weights (K,) summing to 1 with ``sum_k w_k cand[:, k] ~ target``, IOD-weighted."""
    # w_K = 1 - sum(w_:K-1): minimise || (cand[:, :-1] - cand[:, -1:]) w - (t - cand[:, -1]) ||
    a = (cand[:, :-1] - cand[:, -1:]) / scale[:, None, None]  # (n, K-1, 2)
    b = (target - cand[:, -1]) / scale[:, None]  # (n, 2)
    a = a.transpose(0, 2, 1).reshape(-1, cand.shape[1] - 1)
    w, *_ = np.linalg.lstsq(a, b.reshape(-1), rcond=None)
    return np.append(w, 1.0 - w.sum())


def learn_mapping(peer, anns, log=print) -> dict:
    """Fit the 468 -> 68 map on ``anns`` (68-point stills) with FaceMesh run by ``peer``."""
    meshes, truths = [], []
    for k, a in enumerate(anns):
        img = cv2.imread(str(a.image_path), cv2.IMREAD_COLOR)
        peer.image(img)
        m, _ = peer.mesh("static")
        if m is not None and np.linalg.norm(m[:, :2].mean(0) - a.points.mean(0)) < \
                0.5 * np.linalg.norm(a.points[45] - a.points[36]):
            meshes.append(m[:, :2])
            truths.append(a.points)
        if (k + 1) % 200 == 0:
            log(f"mediapipe map: {k + 1}/{len(anns)} faces")
    mesh, truth = np.stack(meshes), np.stack(truths)  # (n, 468, 2), (n, 68, 2)
    iod = np.linalg.norm(truth[:, 45] - truth[:, 36], axis=1)
    idx, wts = [], []
    for i in range(68):
        d = np.linalg.norm(mesh - truth[:, i:i + 1], axis=2) / iod[:, None]  # (n, 468)
        near = np.argsort(d.mean(0))[:K]
        idx.append(near.tolist())
        wts.append(_fit_point(mesh[:, near], truth[:, i], iod).tolist())
    return {"k": K, "index": idx, "weights": wts, "n_faces": len(meshes),
            "images": [str(a.image_path.name) for a in anns]}


def training_stills(data_dir, n_faces: int = 600) -> list:
    """``n_faces`` seeded 68-point training stills (the map's and the canonical mesh's)."""
    from service.core.annotations import iter_dataset

    anns = [a for a in iter_dataset(data_dir) if a.points.shape == (68, 2)]
    pick = np.random.default_rng(0).choice(len(anns), size=min(n_faces, len(anns)),
                                           replace=False)
    return [anns[i] for i in sorted(pick)]


def mapping(peer, data_dir, n_faces: int = 600, log=print) -> dict:
    """The cached map, or a new one fitted on ``n_faces`` seeded training stills."""
    anns = training_stills(data_dir, n_faces)
    names = [a.image_path.name for a in anns]
    if CACHE.exists():
        m = json.loads(CACHE.read_text())
        if m.get("images") == names and m.get("mediapipe") == peer.info.get("mediapipe"):
            return m
    m = learn_mapping(peer, anns, log)
    m["mediapipe"] = peer.info.get("mediapipe")
    CACHE.parent.mkdir(parents=True, exist_ok=True)
    CACHE.write_text(json.dumps(m))
    log(f"mediapipe map fitted on {m['n_faces']} training faces -> {CACHE}")
    return m


def to68(mesh: np.ndarray, m: dict) -> np.ndarray:
    """(68, 2) iBUG points from a (468, >=2) FaceMesh."""
    idx = np.asarray(m["index"])
    w = np.asarray(m["weights"])
    return np.einsum("ik,ikd->id", w, mesh[idx, :2])


# --------------------------------------------------------------------------- 3-D head pose
# FaceMesh's vertices are 3-D (x, y right/down in pixels, z depth at x's scale, negative
# towards the camera). The head pose of a frame is the rotation of a 3-D Procrustes fit of
# the mesh's rigid vertices to a canonical mesh: the mean FaceMesh of the training stills
# (generalised Procrustes), whose own pose in CANDIDE-3's frame is that of CANDIDE-3's rigid
# points fitted to its iBUG points (``eval_pose.independent_pose``), so the angles are in the
# tracker's convention and zero where CANDIDE-3's neutral face looks straight at the camera.

CANON = ROOT / "out" / "mediapipe_canonical.json"


def _model_frame(mesh: np.ndarray) -> np.ndarray:
    """FaceMesh (x right, y down, z away) -> the model frame (x right, y up, z towards)."""
    return mesh[:, :3] * np.array([1.0, -1.0, -1.0])


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: ``s, R, t`` minimising ``|| s R src + t - dst ||`` over the rows."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    e = np.diag([1.0, 1.0, d])
    rot = u @ e @ vt
    s = float((sig * np.diag(e)).sum() / (a ** 2).sum())
    return s, rot, md - s * rot @ ms


def euler(rot: np.ndarray) -> np.ndarray:
    """(rx, ry, rz) of ``rot = Rz Ry Rx`` (``candide.rotation_matrix``), radians."""
    return np.array([np.arctan2(rot[2, 1], rot[2, 2]), -np.arcsin(np.clip(rot[2, 0], -1, 1)),
                     np.arctan2(rot[1, 0], rot[0, 0])])


def rigid_vertices(canon: np.ndarray, m: dict) -> np.ndarray:
    """FaceMesh vertices that expression hardly moves, picked on the canonical mesh.

    The nose (near iBUG 27-35), the eye corners (36, 39, 42, 45) and the forehead above the
    brows; not the mouth, jaw, cheeks, brows or eyelids.
    """
    p = to68(canon[:, [0, 1]] * np.array([1.0, -1.0]), m) * np.array([1.0, -1.0])  # model xy
    iod = np.linalg.norm(p[45] - p[36])
    xy = canon[:, :2]

    def near(idx, r):
        return np.min(np.linalg.norm(xy[:, None] - p[list(idx)][None], axis=2), axis=1) < r * iod

    brow_top = p[17:27, 1].max()
    forehead = (xy[:, 1] > brow_top + 0.12 * iod) & (np.abs(xy[:, 0] - p[27, 0]) < 0.6 * iod)
    keep = (near(range(27, 31), 0.12) | near(range(31, 36), 0.06)
            | near((36, 39, 42, 45), 0.06) | forehead)
    return np.flatnonzero(keep)


def canonical(peer, data_dir, m: dict, log=print) -> dict:
    """The canonical mesh (cached in ``out/mediapipe_canonical.json``) and its CANDIDE pose."""
    from eval_pose import independent_pose

    from service import settings
    from service.core.candide import rotation_matrix
    from service.core.model import load_model

    if CANON.exists():
        c = json.loads(CANON.read_text())
        if c.get("images") == m["images"] and c.get("mediapipe") == m.get("mediapipe"):
            return c
    meshes = []
    anns = training_stills(data_dir, len(m["images"]))
    if [a.image_path.name for a in anns] != m["images"]:
        raise ValueError("the map was fitted on other stills: delete out/mediapipe68.json")
    for a in anns:
        peer.image(cv2.imread(str(a.image_path), cv2.IMREAD_COLOR))
        mesh, _ = peer.mesh("static")
        if mesh is not None:
            meshes.append(_model_frame(mesh))
    ref = meshes[0] - meshes[0].mean(0)
    ref /= np.linalg.norm(ref)
    for _ in range(4):  # generalised Procrustes: align all to the mean, renormalise
        aligned = []
        for x in meshes:
            s, rot, t = _similarity(x, ref)
            aligned.append(s * x @ rot.T + t)
        ref = np.mean(aligned, 0)
        ref -= ref.mean(0)
        ref /= np.linalg.norm(ref)
    model = load_model(settings.default_model_path(), with_skin=False, accept_older=True)
    for _ in range(3):  # turn the mean to face the camera: its pose is then read best
        img_pts = to68(ref[:, :2] * np.array([1.0, -1.0]) * 1000.0, m)  # y down, any scale
        r = rotation_matrix(*independent_pose(img_pts, model.geom, model.su_mean)[:3])
        ref = ref @ r  # r^T applied to every vertex
    img_pts = to68(ref[:, :2] * np.array([1.0, -1.0]) * 1000.0, m)
    pose = independent_pose(img_pts, model.geom, model.su_mean)[:3]
    c = {"mesh": ref.tolist(), "pose": pose.tolist(), "n_faces": len(meshes),
         "rigid": rigid_vertices(ref, m).tolist(), "images": m["images"],
         "mediapipe": m.get("mediapipe"), "rotation": rotation_matrix(*pose).tolist()}
    CANON.write_text(json.dumps(c))
    log(f"mediapipe canonical mesh from {len(meshes)} stills, {len(c['rigid'])} rigid "
        f"vertices, its pose (deg) {np.degrees(pose[:3]).round(2).tolist()}")
    return c


def pose3d(mesh: np.ndarray, c: dict) -> np.ndarray:
    """(rx, ry, rz) radians of a frame's FaceMesh ``(468, 3)`` in CANDIDE-3's convention."""
    idx = np.asarray(c["rigid"])
    _, rot, _ = _similarity(np.asarray(c["mesh"])[idx], _model_frame(mesh)[idx])
    return euler(rot @ np.asarray(c["rotation"]))
