"""The trained model on real faces: search recovery, tracker API, CLI end to end."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from service.core.aam import search as aam_search
from service.core.annotations import iter_dataset, markup_targets
from service.core.face import SU
from service.core.fitting import fit_landmarks
from service.core.sdm import perturb_start, run_cascade, to_grey
from service.core.synth import synthetic_sequence
from service.core.tracker import Calibration, Tracker
from service.core.types import TrackStatus


@pytest.fixture(scope="module")
def rendered(data_dir, geom):
    """A face rendered at known parameters: an IMM still moved into a 640x480 frame."""
    ann = next(a for a in iter_dataset(data_dir) if a.image_path.name == "40-1m.jpg")
    t, v, w = markup_targets(ann)
    fit = fit_landmarks(geom, t, v, w, ann.iod)
    img = cv2.imread(str(ann.image_path))
    fr = next(iter(synthetic_sequence(img, ann.points, fit.theta, np.random.default_rng(5),
                                      n_frames=1, iod_px=70.0)))
    return fr


def _err(geom, a, b):
    pa, pb = geom.project(a), geom.project(b)
    return float(np.linalg.norm(pa - pb, axis=1).mean() / (0.94 * b[5]))


def test_descent_recovers_known_perturbations(model, rendered, geom):
    rng = np.random.default_rng(0)
    grey = to_grey(rendered.image)
    errs0, errs = [], []
    for _ in range(10):
        th0 = perturb_start(rendered.theta, model.su_mean, rng, track=True, calibrated=False)
        th, _ = run_cascade(grey, model.lgeom, model.spec, model.stages, th0)
        errs0.append(_err(geom, th0, rendered.theta))
        errs.append(_err(geom, th, rendered.theta))
    assert np.mean(errs0) > 0.08
    assert np.mean(errs) < 0.05, errs


def test_iterating_the_last_stage_descends_further(model, lfpw_test_faces):
    """A detection's main cascade is the model's with its last stage applied
    ``extra_iterations`` more times, on the same frame; the same tuple (and compiled weights)
    serves every fit. On people no model saw, the mesh's read-out of the markup ends nearer
    the annotation after the two extra iterations than after the stages alone."""
    from service.core.tracker import TrackerOptions

    assert Tracker(model, TrackerOptions(extra_iterations=0))._stages == model.stages
    stages = Tracker(model, TrackerOptions(extra_iterations=2))._stages
    assert len(stages) == len(model.stages) + 2 and stages[-1] is stages[-2] is model.stages[-1]
    assert Tracker(model, TrackerOptions(extra_iterations=2))._stages is stages
    with pytest.raises(ValueError, match="extra_iterations"):
        TrackerOptions(extra_iterations=-1)
    head = model.heads["ibug68"]
    errs: dict[int, list] = {0: [], 2: []}
    for a, img, box in lfpw_test_faces:
        for k, out in errs.items():
            opt = TrackerOptions(extra_iterations=k)
            tr = Tracker(model, opt, finder=lambda im, ts, b=box: [b])
            c = tr._best_detection(img, 0)
            out.append(np.linalg.norm(head.points(model.geom, c.theta) - a.points, axis=1).mean()
                       / a.iod)
    assert len(errs[0]) >= 30
    assert np.mean(errs[2]) < np.mean(errs[0]), {k: np.mean(v) for k, v in errs.items()}


def test_tracked_frames_iterate_the_last_stage_as_track_iterations_says(model, data_dir, geom):
    """A tracked frame's fit runs the main cascade with its last stage ``track_iterations``
    more times (none by default), whatever a detection's fits run; the result says how many
    stages ran."""
    from service.core.tracker import TrackerOptions

    ann = next(a for a in iter_dataset(data_dir) if a.image_path.name == "39-1m.jpg")
    t, v, w = markup_targets(ann)
    fit = fit_landmarks(geom, t, v, w, ann.iod)
    img = cv2.imread(str(ann.image_path))
    frames = list(synthetic_sequence(img, ann.points, fit.theta, np.random.default_rng(2),
                                     n_frames=4))
    assert TrackerOptions().track_iterations == 0
    assert Tracker(model)._track_stages == model.stages
    for k in (0, 2):
        tr = Tracker(model, TrackerOptions(track_iterations=k, extra_iterations=2))
        res = [tr.track(fr.image, fr.timestamp_ms) for fr in frames]
        assert all(r.status is TrackStatus.TRACKING for r in res)
        assert res[0].n_iters == TrackerOptions().refine_passes + 1  # the detection
        assert {r.n_iters for r in res[1:]} == {len(model.stages) + k}
    with pytest.raises(ValueError, match="track_iterations"):
        TrackerOptions(track_iterations=-1)


def test_tracking_starts_spread_by_the_option_detection_starts_do_not(model):
    """``perturb_start(spread=k)``: the same draws, the tracking motion k times as far; a
    detection start ignores it."""
    th = model.pose_from_box(320.0, 240.0, 120.0)
    th[:3] = [0.1, -0.2, 0.05]
    for track in (True, False):
        a = perturb_start(th, model.su_mean, np.random.default_rng(3), track=track,
                          calibrated=False)
        b = perturb_start(th, model.su_mean, np.random.default_rng(3), track=track,
                          calibrated=False, spread=1.5)
        k = 1.5 if track else 1.0
        np.testing.assert_allclose(b[:5] - th[:5], k * (a[:5] - th[:5]), atol=1e-12)
        np.testing.assert_allclose(np.log(b[5] / th[5]), k * np.log(a[5] / th[5]))


def test_the_detection_cascade_is_stored_and_older_models_have_none(model, tmp_path):
    """The model has two cascades: the main one (three stages) trained from tracking starts,
    the detection one (four) from detection starts, its first two stages' cells two cells
    apart. Both are saved;
    a model without a detection cascade (format 4) saves and loads as one."""
    from dataclasses import replace

    from service.core.model import load_model, save_model

    assert model.detect_stages is not None and len(model.detect_stages) == 4
    assert [st.dilation for st in model.detect_stages] == [2, 2, 1, 1]
    assert [st.dilation for st in model.stages] == [1, 1, 1]  # three stages, session 13
    rep = model.info["detect_sdm_report"]
    assert rep[-1]["val_error_after"] < 0.5 * rep[0]["val_error_before"]
    save_model(model, tmp_path / "m.npz")
    again = load_model(tmp_path / "m.npz", with_skin=False)
    for a, b in zip(again.detect_stages, model.detect_stages, strict=True):
        np.testing.assert_array_equal(a.weights, b.weights)
        assert (a.alpha, a.dilation) == (b.alpha, b.dilation)
    d = model.iterated_stages(2, detect=True)
    assert d[:4] == model.detect_stages and d[-1] is d[-2] is model.detect_stages[-1]
    save_model(replace(model, detect_stages=None), tmp_path / "one.npz")
    one = load_model(tmp_path / "one.npz", with_skin=False)
    assert one.detect_stages is None
    with pytest.raises(ValueError, match="no detection cascade"):
        one.iterated_stages(0, detect=True)


def test_detections_fit_better_with_the_detection_cascade_first(model, lfpw_test_faces):
    """On people no model saw, from the Haar box, a detection's landmarks are nearer the
    markup when the detection cascade makes the first pass than when the main cascade,
    trained from tracking starts, fits the box alone."""
    from service.core.tracker import TrackerOptions

    errs: dict[bool, list] = {True: [], False: []}
    for a, img, box in lfpw_test_faces:
        for k, out in errs.items():
            tr = Tracker(model, TrackerOptions(detect_cascade=k), finder=lambda im, ts, b=box: [b])
            c = tr._best_detection(img, 0)
            out.append(np.linalg.norm(c.landmarks - a.points, axis=1).mean() / a.iod)
    assert len(errs[True]) >= 30
    assert np.mean(errs[True]) < np.mean(errs[False]), {k: np.mean(v) for k, v in errs.items()}


def test_a_detection_fits_again_from_its_own_face_box(model, lfpw_test_faces):
    """A detector's box can sit well off the face it found. A detection fits the box's
    starts, then fits again from the best fit's own box (``refit_scales``), and that round's
    best stands for the box. On people no model saw, from boxes moved off the face (a
    head-and-shoulders box, a box moved sideways, a box at a wrong angle), the landmarks end
    nearer the markup with the second round than without it; from the Haar box they are no
    worse. The second round's starts are placed on the first round's fitted face, at the
    detector's angle unless that fit turned the face by more than ``REFIT_TURN``, and its
    fits need only agree with that face's box."""
    from dataclasses import replace

    from service.core.tracker import REFIT_TURN, TrackerOptions, _mesh_box
    from service.core.types import Box

    assert TrackerOptions().refit_scales == TrackerOptions().start_scales
    for bad in ({"refit_scales": (0.0,)}, {"start_scales": ()}, {"refit_scales": (float("nan"),)}):
        with pytest.raises(ValueError, match="scales"):
            TrackerOptions(**bad)

    def off(box: Box, kind: str) -> Box:
        w = box.width
        if kind == "shoulders":  # 1.9 times as large, its centre moved down to the chin: the
            # face overlaps it by less than min_box_agreement
            return replace(box, y=box.y + 0.4 * w, width=1.9 * w, height=1.9 * box.height)
        if kind == "beside":  # moved sideways by 0.3 of its width
            return replace(box, x=box.x + 0.3 * w)
        if kind == "tilted":  # a skin blob's angle: 34 degrees off the upright face
            return replace(box, angle=0.6)
        return box

    errs: dict[tuple[str, bool], list] = {}
    for a, img, box in lfpw_test_faces:
        for kind in ("haar", "shoulders", "beside", "tilted"):
            b = off(box, kind)
            for refit in (False, True):
                opt = TrackerOptions(refit_scales=TrackerOptions().refit_scales if refit else ())
                c = Tracker(model, opt, finder=lambda im, ts, b=b: [b])._best_detection(img, 0)
                e = np.inf if c is None else np.linalg.norm(c.landmarks - a.points, axis=1).mean()
                errs.setdefault((kind, refit), []).append(e / a.iod)
    mean = {k: float(np.mean(np.minimum(v, 1.0))) for k, v in errs.items()}
    assert len(errs["haar", True]) >= 30
    assert mean["beside", True] < 0.7 * mean["beside", False], mean
    assert mean["shoulders", True] < 0.6 * mean["shoulders", False], mean
    assert mean["tilted", True] < 0.95 * mean["tilted", False], mean
    assert mean["haar", True] <= 1.02 * mean["haar", False], mean

    # the second round: as many fits again, from the first round's best fit's box
    a, img, box = lfpw_test_faces[0]
    tr = Tracker(model, TrackerOptions(), finder=lambda im, ts, b=box: [b])
    starts = []
    fit_from = tr._fit_from
    tr._fit_from = lambda image, th0: (starts.append(th0.copy()), fit_from(image, th0))[1]
    first = Tracker(model, TrackerOptions(refit_scales=()), finder=lambda im, ts, b=box: [b])
    top = first._best_detection(img, 0)
    tr._best_detection(img, 0)
    n = len(TrackerOptions().start_scales)
    assert len(starts) == n + len(TrackerOptions().refit_scales)
    mb = _mesh_box(model, top.theta)
    turn = -top.theta[2]
    want = model.pose_from_box(mb.x, mb.y, mb.width,
                               turn if abs(turn - box.angle) > REFIT_TURN else box.angle)
    np.testing.assert_allclose(starts[n + 1][2:6], want[2:6], rtol=1e-6)


def test_paper_search_reduces_a_known_pose_perturbation(model, rendered, geom):
    aam = model.paper["rgb"]
    th_true = rendered.theta.copy()
    th_true[SU] = aam.su
    res0, res1 = [], []
    for dx in (-0.06, 0.06):
        th0 = th_true.copy()
        th0[3] += dx * th_true[5]
        r = aam_search(aam, rendered.image, geom, th0)
        res0.append(abs(th0[3] - th_true[3]))
        res1.append(abs(r.theta[3] - th_true[3]))
        assert r.n_iters >= 1
    assert np.mean(res1) < 0.5 * np.mean(res0)


def test_tracker_rejects_timestamp_going_backwards(model, rendered):
    tr = Tracker(model)
    tr.track(rendered.image, 100)
    with pytest.raises(ValueError, match="increase"):
        tr.track(rendered.image, 100)
    with pytest.raises(ValueError, match="increase"):
        tr.track(rendered.image, 50)


def test_tracker_rejects_bad_images(model):
    tr = Tracker(model)
    with pytest.raises(ValueError, match="uint8"):
        tr.track(np.zeros((100, 100), np.float32), 0)
    with pytest.raises(ValueError, match="shape"):
        tr.track(np.zeros((100, 100, 4), np.uint8), 1)


def test_tracker_tracks_a_synthetic_sequence(model, data_dir, geom):
    ann = next(a for a in iter_dataset(data_dir) if a.image_path.name == "39-1m.jpg")
    t, v, w = markup_targets(ann)
    fit = fit_landmarks(geom, t, v, w, ann.iod)
    img = cv2.imread(str(ann.image_path))
    tr = Tracker(model)
    errs = []
    for fr in synthetic_sequence(img, ann.points, fit.theta, np.random.default_rng(1),
                                 n_frames=40):
        r = tr.track(fr.image, fr.timestamp_ms)
        assert r.status is TrackStatus.TRACKING
        tt = ann.markup.mix @ fr.points
        iod = np.linalg.norm(fr.points[21] - fr.points[13])
        errs.append(np.linalg.norm(r.points[v] - tt, axis=1).mean() / iod)
    assert np.mean(errs) < 0.08


def test_motion_prediction_moves_the_start_on_by_the_last_motion(model):
    """A tracked frame starts from the last pose plus the last two accepted frames' motion
    (rotation in the image, position, scale), in proportion to the timestamps, at most twice
    the last gap; without two accepted frames just before it, from the last pose."""
    from service.core.tracker import TrackerOptions

    tr = Tracker(model)
    a = model.pose_from_box(300.0, 200.0, 100.0)
    b = a.copy()
    b[2:5] += [0.02, 4.0, -2.0]
    b[5] *= 1.1
    tr._last_ts = 0
    tr._accept(a, 0.01)
    tr._last_ts = 40
    tr._accept(b, 0.01)
    p = tr._predicted(80, 40)
    np.testing.assert_allclose(p[2:5], b[2:5] + (b[2:5] - a[2:5]))
    assert p[5] == pytest.approx(b[5] * 1.1)
    np.testing.assert_array_equal(np.delete(p, [2, 3, 4, 5]), np.delete(b, [2, 3, 4, 5]))
    np.testing.assert_allclose(tr._predicted(60, 40)[3], b[3] + 0.5 * 4.0)  # half the gap
    np.testing.assert_allclose(tr._predicted(400, 40)[3], b[3] + 2 * 4.0)  # at most twice
    assert tr._predicted(120, 80) is b  # the frame before was not accepted
    off = Tracker(model, TrackerOptions(predict_motion=0))
    off._motion, off._theta = list(tr._motion), b
    assert off._predicted(80, 40) is b
    with pytest.raises(ValueError, match="predict_motion"):
        TrackerOptions(predict_motion=-1)


def test_motion_prediction_takes_the_lag_out_of_a_moving_face(model, data_dir, geom):
    """On a face moving smoothly (a still shifted, turned and scaled frame by frame), the
    landmarks' error about their own mean over the sequence is lower when each frame starts
    from the predicted pose than from the last one: without it the fit lags the motion."""
    from service.core.tracker import TrackerOptions

    ann = next(a for a in iter_dataset(data_dir) if a.image_path.name == "39-1m.jpg")
    t, v, w = markup_targets(ann)
    fit = fit_landmarks(geom, t, v, w, ann.iod)
    img = cv2.imread(str(ann.image_path))
    frames = list(synthetic_sequence(img, ann.points, fit.theta, np.random.default_rng(4),
                                     n_frames=60, max_shift=0.25, max_rot_deg=20.0))
    wobble = {}
    for k in (0.0, 1.0):
        tr = Tracker(model, TrackerOptions(predict_motion=k))
        res = []
        for fr in frames:
            r = tr.track(fr.image, fr.timestamp_ms)
            assert r.status is TrackStatus.TRACKING
            iod = np.linalg.norm(fr.points[21] - fr.points[13])
            res.append((r.points[v] - ann.markup.mix @ fr.points) / iod)
        res = np.array(res)
        wobble[k] = float(np.linalg.norm(res - res.mean(0), axis=2).mean())
    assert wobble[1.0] < 0.85 * wobble[0.0], wobble


def test_models_are_shared_read_only(model):
    assert not model.stages[0].weights.flags.writeable
    assert not model.geom.mean.flags.writeable
    a, b = Tracker(model), Tracker(model)
    assert a.model is b.model


def test_calibration_round_trip(model):
    cal = Calibration(tuple(float(v) for v in model.su_mean + 0.1), 30, "x")
    again = Calibration.from_json(json.loads(json.dumps(cal.to_json())))
    assert again == cal
    tr = Tracker(model, calibration_in=cal.to_json())
    np.testing.assert_allclose(tr.shape_units, model.su_mean + 0.1)
    with pytest.raises(ValueError, match="14"):
        Calibration.from_json({"shape_units": [0.0] * 3})


def test_track_cli_end_to_end(tmp_path, short_clip, model):
    out = tmp_path / "t.jsonl"
    plot = tmp_path / "p.png"
    overlay = tmp_path / "o.mp4"
    cmd = [sys.executable, "-m", "service.cli", "track", str(short_clip), "--out", str(out),
           "--max-frames", "40", "--plot", str(plot), "--overlay", str(overlay)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == 40
    first = lines[-1]
    for key in ("frame", "status", "pose", "action_units", "error", "n_iters", "ms", "points"):
        assert key in first
    assert set(first["pose"]) == {"rx", "ry", "rz", "tx", "ty", "scale"}
    assert "jaw_drop" in first["action_units"]
    assert len(first["points"]) == 113
    assert sum(x["status"] == "tracking" for x in lines) >= 30
    assert plot.stat().st_size > 10_000
    assert overlay.stat().st_size > 10_000
