"""Training data and the pieces the model build adds (issue 10): held-out sets, mirrored
markups, degradations, expression re-renders, the landmark refinement, the fit-quality model."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.core.adaptations import (
    IBUG68_MIRROR,
    Adaptation,
    degrade,
    make_crops,
    mirror_permutation,
)
from service.core.annotations import iter_dataset, iter_heldout, markup_targets
from service.core.face import AU
from service.core.fitting import fit_landmarks
from service.core.refine import train_refiner
from service.core.synth import expression_sequence, render_expression, warp_points


@pytest.fixture(scope="module")
def lfpw_adaptation(data_dir, geom):
    ann = next(a for a in iter_dataset(data_dir) if a.source == "lfpw_train")
    t, v, w = markup_targets(ann)
    fit = fit_landmarks(geom, t, v, w, ann.iod)
    return Adaptation(ann, fit.theta, fit.residual)


def test_held_out_sets_share_no_person_or_photo_with_training(data_dir):
    train = list(iter_dataset(data_dir))
    held = list(iter_heldout(data_dir))
    assert {a.source for a in held} == {"300w_indoor", "300w_outdoor", "lfpw_test"}
    assert len(held) >= 600
    assert not {a.person for a in train} & {a.person for a in held}
    assert not {a.image_path for a in train} & {a.image_path for a in held}
    # LFPW's near-duplicates of test photos are not trained on
    names = {a.image_path.stem for a in train if a.source == "lfpw_train"}
    assert not names & {"image_0862", "image_0215", "image_0828"}
    assert len(names) > 790


def test_mirrored_crop_markup_follows_the_mirrored_fit(lfpw_adaptation, geom):
    ad = lfpw_adaptation
    crops = make_crops([ad], rng=np.random.default_rng(0), mirror_perm=mirror_permutation(geom))
    assert len(crops) == 2 and crops[1].mirrored
    assert sorted(IBUG68_MIRROR.tolist()) == list(range(68))
    for c in crops:
        assert c.points is not None and c.points.shape == (68, 2)
        p = geom.project(c.theta)
        # eye corners and mouth corners of the markup sit on their CANDIDE vertices
        for i, v in ((36, 53), (45, 20), (48, 64), (54, 31), (39, 56), (42, 23)):
            assert np.linalg.norm(p[v] - c.points[i]) < 0.12 * c.iod, (c.mirrored, i)
        # iBUG order survives the flip: the subject's right eye is on the image's left
        assert c.points[36, 0] < c.points[45, 0]


def test_degrade_keeps_the_image_and_changes_it(lfpw_adaptation):
    img = cv2.imread(str(lfpw_adaptation.ann.image_path))
    rng = np.random.default_rng(3)
    for _ in range(8):
        out = degrade(img, rng)
        assert out.shape == img.shape and out.dtype == np.uint8
        assert np.abs(out.astype(int) - img).mean() > 0.3


def test_warp_points_moves_the_markup_with_the_mesh(lfpw_adaptation, geom):
    """The re-rendered crops' markup: where the whole mesh moves by one affine map, every
    point (inside the mesh or not) moves by it; the jaw drop moves the lower lip and chin
    down and leaves the eyes where they were."""
    ad = lfpw_adaptation
    src = geom.project(ad.theta)
    np.testing.assert_allclose(warp_points(ad.ann.points, geom.faces, src, src), ad.ann.points,
                               atol=1e-9)
    a = np.array([[1.1, 0.2], [-0.1, 0.9]])
    t = np.array([5.0, -3.0])
    far = np.vstack([ad.ann.points, src.min(0) - 40.0])  # one point well outside the mesh
    np.testing.assert_allclose(warp_points(far, geom.faces, src, src @ a.T + t), far @ a.T + t,
                               atol=1e-6)
    th = ad.theta.copy()
    th[AU.start + 1] += 0.6  # jaw drop
    moved = warp_points(ad.ann.points, geom.faces, src, geom.project(th)) - ad.ann.points
    down = moved[:, 1] / ad.ann.iod
    assert down[[57, 8]].min() > 0.05  # lower lip, chin
    assert np.abs(moved[36:48]).max() / ad.ann.iod < 0.01  # eyes


def test_render_expression_moves_only_the_mesh(lfpw_adaptation, geom):
    ad = lfpw_adaptation
    img = cv2.imread(str(ad.ann.image_path))
    src = geom.project(ad.theta)
    same = render_expression(img, geom.faces, src, src)
    assert np.abs(same.astype(int) - img).max() <= 1
    th = ad.theta.copy()
    th[AU.start + 1] += 0.6  # jaw drop
    out = render_expression(img, geom.faces, src, geom.project(th))
    diff = np.abs(out.astype(int) - img).sum(axis=2) > 0
    ys, xs = np.nonzero(diff)
    assert len(ys) > 50
    hull = cv2.convexHull(np.concatenate([src, geom.project(th)]).astype(np.float32))
    inside = [cv2.pointPolygonTest(hull, (float(x), float(y)), True) > -2
              for x, y in zip(xs[::7], ys[::7], strict=True)]
    assert all(inside)


def test_expression_sequence_keeps_the_pose(lfpw_adaptation, geom):
    img = cv2.imread(str(lfpw_adaptation.ann.image_path))
    frames = list(expression_sequence(img, lfpw_adaptation.theta, geom,
                                      np.random.default_rng(0), n_frames=60))
    poses = np.stack([f.theta[:6] for f in frames])
    assert np.ptp(poses, axis=0).max() == 0.0
    aus = np.stack([f.theta[AU] for f in frames])
    assert np.ptp(aus, axis=0).max() > 0.3
    assert frames[0].image.shape == (480, 640, 3)


def test_refiner_learns_a_per_point_linear_map():
    rng = np.random.default_rng(0)
    n, p, d = 600, 5, 16
    desc = rng.normal(size=(n, p, d)).astype(np.float32)
    w = rng.normal(size=(p, d, 2))
    target = np.einsum("npd,pdc->npc", desc, w) + 0.05 * rng.normal(size=(n, p, 2)) + 1.0
    ref, rep = train_refiner(desc, target, np.arange(n) % 5 == 0, alphas=(1e-3, 1e-2, 1.0))
    assert rep["alpha"] < 1.0
    pred = ref.frame_delta(desc[0])
    np.testing.assert_allclose(pred, target[0], atol=0.2)
    assert rep["val_px_after"] < 0.1 * rep["val_px_before"]


def test_joint_maps_learn_what_a_point_owes_its_neighbours():
    """Each point's correction depends on the next point's descriptor too: the per-point maps
    cannot learn that, the joint map of their group can. The compiled refinement applies the
    joint maps exactly as the numpy ones."""
    from service.core.features import FrameSpec, orientation_maps, sample_descriptors

    rng = np.random.default_rng(2)
    spec = FrameSpec()
    n, p, d = 3000, 6, spec.desc_len
    desc = rng.normal(size=(n, p, d)).astype(np.float32)
    w_own, w_next = rng.normal(size=(p, d, 2)) / d, rng.normal(size=(p, d, 2)) / d
    target = (np.einsum("npd,pdc->npc", desc, w_own)
              + np.einsum("npd,pdc->npc", np.roll(desc, -1, axis=1), w_next))
    target += 0.01 * rng.normal(size=target.shape)
    groups = ((0, 1, 2), (3, 4, 5))
    val = np.arange(n) % 5 == 0
    ref, rep = train_refiner(desc, target, val, alphas=(1e-3, 1e-2), joint_groups=groups,
                             joint_alphas=(1e-3, 1e-2))
    alone, _ = train_refiner(desc, target, val, alphas=(1e-3, 1e-2))
    assert alone.joint is None and ref.joint is not None
    # the next point's part is learnt inside a group (points 2 and 5 take theirs across one)
    assert rep["val_px_after_joint"] < 0.75 * rep["val_px_after"]
    err = np.linalg.norm(np.stack([ref.frame_delta(desc[i]) for i in np.flatnonzero(val)])
                         - target[val], axis=2).mean(0)
    assert err[[0, 1, 3, 4]].max() < 0.5 * err[[2, 5]].min()
    # compiled and numpy alike, on real maps
    maps = orientation_maps(rng.uniform(0, 255, (spec.size, spec.size)).astype(np.float32),
                            spec)
    pts = rng.uniform(20, spec.size - 20, (p, 2))
    got, lengths = ref.refine(maps, spec, np.eye(2, 3), pts)
    want = ref.frame_delta(sample_descriptors(maps, spec, pts))
    np.testing.assert_allclose(got - pts, want, atol=1e-4)
    # the per-point maps are the same with or without the joint ones, and so are the
    # lengths (the fit-quality estimate's inputs: the per-point maps' corrections)
    np.testing.assert_array_equal(ref.weights, alone.weights)
    np.testing.assert_array_equal(lengths, alone.refine(maps, spec, np.eye(2, 3), pts)[1])
    np.testing.assert_allclose(alone.refine(maps, spec, np.eye(2, 3), pts)[0] - pts,
                               alone.frame_delta(sample_descriptors(maps, spec, pts)), atol=1e-4)
    with pytest.raises(ValueError):  # groups that share a point
        train_refiner(desc, target, val, joint_groups=((0, 1), (1, 2)))


def test_model_refines_landmarks_and_estimates_their_error(model, lfpw_test_faces):
    """The built model's refinement and fit-quality estimate on held-out faces: the refined
    read-out is nearer the markup than the mesh's, and the estimate ranks the errors."""
    from service.core.tracker import Tracker, TrackerOptions

    if model.refiner is None:
        pytest.skip("model built without the landmark refinement")
    refined, plain, est = [], [], []
    for a, img, box in lfpw_test_faces:
        for opt, out in ((TrackerOptions(), refined), (TrackerOptions(refine_landmarks=False),
                                                        plain)):
            c = Tracker(model, opt, finder=lambda im, ts, b=box: [b])._best_detection(img, 0)
            lm = c.landmarks if c.landmarks is not None else model.heads["ibug68"].points(
                model.geom, c.theta)
            out.append(np.linalg.norm(lm - a.points, axis=1).mean() / a.iod)
            if out is refined:  # the default tracker's estimate of its own fit
                est.append(c.error)
    assert len(refined) >= 30
    assert np.mean(refined) < 0.97 * np.mean(plain)
    rank = np.corrcoef(np.argsort(np.argsort(est)), np.argsort(np.argsort(refined)))[0, 1]
    assert rank > 0.3, rank


def test_refiner_banks_per_yaw_range_blend_continuously():
    """Two yaw ranges with different true maps: the banks learn each, the one map for all
    cannot, and between the banks' centres the corrections move linearly."""
    rng = np.random.default_rng(1)
    n, p, d = 2000, 3, 8
    desc = rng.normal(size=(n, p, d)).astype(np.float32)
    yaw = rng.uniform(-0.6, 0.6, n)
    w_left, w_right = rng.normal(size=(p, d, 2)), rng.normal(size=(p, d, 2))
    target = np.where((yaw < 0)[:, None, None], np.einsum("npd,pdc->npc", desc, w_left),
                      np.einsum("npd,pdc->npc", desc, w_right))
    target += 0.02 * rng.normal(size=target.shape)
    ref, rep = train_refiner(desc, target, np.arange(n) % 5 == 0, alphas=(1e-3, 1e-2),
                             yaw=yaw, yaw_edges=(0.0,))
    assert len(ref.banks) == 2 and ref.centres[0] < 0 < ref.centres[1]
    assert rep["val_px_after_banks"] < 0.3 * rep["val_px_after"]  # the banks fit, one cannot
    x = desc[0]
    left, right = ref.frame_delta(x, -0.6), ref.frame_delta(x, 0.6)
    np.testing.assert_allclose(left, np.einsum("pd,pdc->pc", x, w_left), atol=0.05)
    np.testing.assert_allclose(right, np.einsum("pd,pdc->pc", x, w_right), atol=0.05)
    mid = 0.5 * (ref.centres[0] + ref.centres[1])
    np.testing.assert_allclose(ref.frame_delta(x, mid), 0.5 * (left + right), atol=1e-5)
    np.testing.assert_array_equal(ref.frame_delta(x, ref.centres[0]), left)
    np.testing.assert_array_equal(ref.frame_delta(x), ref.frame_delta(x, None))  # no yaw
    with pytest.raises(ValueError):  # a range without samples
        train_refiner(desc, target, np.arange(n) % 5 == 0, yaw=yaw, yaw_edges=(0.0, 5.0))


def test_open_mouth_gap_and_the_crops_it_adds(data_dir, model):
    """How far the inner lips part: near 0 on most faces, a third of the IOD and more on the
    rare wide-open ones; other markups (IMM's 58 points) never count. The build records how
    many faces were over ``open_mouth_gap`` and cuts each ``open_mouth_copies`` times."""
    from service.core.model import BuildOptions, open_mouth_gap

    anns = list(iter_dataset(data_dir))
    gaps = {id(a): open_mouth_gap(a) for a in anns}
    assert all(gaps[id(a)] == 0.0 for a in anns if a.markup.name != "ibug68")
    ibug = np.array([gaps[id(a)] for a in anns if a.markup.name == "ibug68"])
    assert np.median(ibug) < 0.1 and (ibug > 0.3).sum() >= 10  # mostly closed; some wide open
    opts = BuildOptions()
    n_open = model.info["n_open_mouth"]
    assert 0 < n_open <= int((ibug > opts.open_mouth_gap).sum())
    # each face is cut once and mirrored; the open ones copies - 1 more times
    assert model.info["n_crops"] == 2 * (model.info["n_used"]
                                         + n_open * (opts.open_mouth_copies - 1))


def test_fits_are_clipped_to_the_training_range_not_its_percentiles(model):
    """The tracker clips a fit's action units to their whole range over the training fits
    (``au_min``, ``au_max``, kept in the model file), which holds a wide-open jaw that the
    1st-99th percentile range (``au_lo``, ``au_hi``) cuts at about half its opening."""
    from service.core.candide import ActionUnit

    assert model.au_min is not None and model.au_max is not None
    assert np.all(model.au_min <= model.au_lo) and np.all(model.au_max >= model.au_hi)
    jaw = int(ActionUnit.JAW_DROP)
    assert model.au_max[jaw] > 1.3 * model.au_hi[jaw]


def test_rare_faces_and_detection_fits_train_the_refinements(data_dir, model, monkeypatch,
                                                              tmp_path):
    """The refinements' extra samples (``BuildOptions.rare_residual``,
    ``refine_detect_fits``): the faces rejected for their fit's residual alone are refitted
    under the looser limit, cut with their mirror image and run from tracking starts through
    the main cascade; the detection path's fits run a detector start through both cascades.
    Each sample is a pose near its face's markup, with the face frame the refinement reads;
    a face is a validation one exactly when its person is one of the cascade's."""
    from service.core import model as M
    from service.core.adaptations import fit_dataset
    from service.core.features import orientation_maps

    monkeypatch.setenv("FACETRACK_MODEL_DIR", str(tmp_path))  # the refits' cache
    anns = [a for a in iter_dataset(data_dir) if a.source == "lfpw_train"][:12]
    wfm = data_dir / "candide3" / "candide3.wfm"
    accepted, rejected = fit_dataset(data_dir, wfm, n_workers=1, anns=anns, max_residual=0.0)
    assert not accepted and all(why.startswith("residual") for _, why in rejected)
    small = replace_iod(anns[0])
    rejected = [(small, "face too small (IOD 10.0 px)"), *rejected]  # never refitted
    geom, lgeom = model.geom, model.lgeom
    perm = mirror_permutation(geom)
    fits = fit_dataset(data_dir, wfm, n_workers=1, anns=anns)[0]
    crops = make_crops(fits, rng=np.random.default_rng(0), mirror_perm=perm)
    persons = sorted({c.person for c in crops})
    val = {persons[0]}
    samples = {"img": np.arange(len(crops)),
               "is_val": np.array([c.person in val for c in crops])}
    opts = M.BuildOptions(rare_residual=0.5, n_workers=1, degrade_fraction=0.0)
    lines: list[str] = []
    rare = M._rare_samples(data_dir, wfm, rejected, opts, geom, perm, model.su_mean, lgeom,
                           model.stages, samples, crops, lines.append)
    assert rare is not None and rare["kind"] == "rare" and lines
    n_crops = 2 * len(anns)  # every residual rejection refitted, mirrored; the small one not
    assert len(rare["greys"]) == len(rare["points"]) == n_crops
    assert len(rare["img"]) == len(rare["frames"]) == n_crops * opts.sdm.n_perturb
    head = model.heads["ibug68"]
    map_shape = orientation_maps(np.zeros((model.spec.size,) * 2, np.float32), model.spec).shape
    for i, th, (maps, aff) in zip(rare["img"], rare["theta"], rare["frames"], strict=True):
        pts = rare["points"][i]
        iod = np.linalg.norm(pts[45] - pts[36])
        assert np.linalg.norm(head.points(geom, th) - pts, axis=1).mean() < 0.15 * iod
        assert maps.shape == map_shape and aff.shape == (2, 3)
    assert rare["is_val"].any() and not rare["is_val"].all()
    # off below the accepted fits' own limit
    assert M._rare_samples(data_dir, wfm, rejected, M.BuildOptions(rare_residual=0.05), geom,
                           perm, model.su_mean, lgeom, model.stages, samples, crops,
                           lines.append) is None
    det = M._detect_samples([cv2.cvtColor(c.image, cv2.COLOR_BGR2GRAY) for c in crops], crops,
                            opts, lgeom, model.stages, model.detect_stages, model.su_mean,
                            samples, 10, lines.append)
    assert det is not None and det["kind"] == "detect" and len(det["img"]) == 10
    assert len(set(det["img"].tolist())) == 10  # one per crop drawn
    for i, th, v in zip(det["img"], det["theta"], det["is_val"], strict=True):
        pts = det["points"][i]
        iod = np.linalg.norm(pts[45] - pts[36])
        assert np.linalg.norm(head.points(geom, th) - pts, axis=1).mean() < 0.15 * iod
        assert v == (crops[i].person in val)
    # the default build trains its refinements on both sets
    rep, opts = model.info["refine_report"], M.BuildOptions()
    assert rep["n_detect"] == opts.refine_detect_fits
    assert rep["n_rare"] >= 100 * 2 * opts.sdm.n_perturb  # 100+ faces, mirrored, each start


def replace_iod(ann):
    """``ann`` with its markup shrunk to a 10-pixel inter-ocular distance."""
    from dataclasses import replace

    c = ann.points.mean(0)
    return replace(ann, points=c + (ann.points - c) * (10.0 / ann.iod))
