"""Losing the face and finding it again on a real clip (issue 3)."""

import json

import cv2
import numpy as np
import pytest

from service.core.synth import insert_gaps
from service.core.tracker import Tracker
from service.core.types import TrackStatus

REACQUIRE_FRAMES = 5  # 0.2 s at 25 fps


@pytest.fixture(scope="module")
def frames(short_clip):
    cap = cv2.VideoCapture(str(short_clip))
    out = []
    while len(out) < 130:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    return out


@pytest.mark.parametrize("kind", ["blank", "background"])
def test_gap_is_reported_and_face_reacquired(model, frames, kind):
    first = Tracker(model).track(frames[0], 0)
    x0, y0 = first.points.min(0).astype(int)
    x1, y1 = first.points.max(0).astype(int)
    seq = insert_gaps(frames, [50, 90], 25, kind, (x0, y0, x1 - x0, y1 - y0))
    tr = Tracker(model)
    states = [tr.track(f, i * 40).status for i, (f, _) in enumerate(seq)]
    labels = [lab for _, lab in seq]
    i = 0
    n_gaps = 0
    while i < len(seq):
        if labels[i] != "gap":
            i += 1
            continue
        j = i
        while j < len(seq) and labels[j] == "gap":
            j += 1
        n_gaps += 1
        gap_states = states[i:j]
        # at most max_bad_frames frames pass before the bad fit is flagged
        assert sum(s is not TrackStatus.TRACKING for s in gap_states) >= (j - i) - 2
        assert gap_states[-1] in (TrackStatus.LOST, TrackStatus.RECOVERING)
        back = [s is TrackStatus.TRACKING for s in states[j : j + REACQUIRE_FRAMES + 1]]
        assert any(back), f"not re-acquired within {REACQUIRE_FRAMES} frames"
        i = j
    assert n_gaps == 2


def test_saved_calibration_reloads_to_the_same_parameters(model, frames, tmp_path):
    tr = Tracker(model)
    for i, f in enumerate(frames[:60]):
        tr.track(f, i * 40)
    cal = tr.calibration()
    assert cal is not None and cal["n_frames"] >= 30
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(cal))
    again = Tracker(model, calibration_in=json.loads(path.read_text()))
    assert again.calibration() == cal
    np.testing.assert_allclose(again.shape_units, cal["shape_units"])
    np.testing.assert_allclose(again.neutral_vertices, tr.neutral_vertices)
    r1 = Tracker(model, calibration_in=cal).track(frames[70], 0)
    r2 = again.track(frames[70], 0)
    np.testing.assert_allclose(r1.points, r2.points)


def test_grey_frames_while_tracking_follow_the_face_like_colour(model, frames):
    """The service decodes frames to grey whenever ``Tracker.wants_colour`` is False: that
    tracker follows the face as the colour-fed one does, asks for colour only to find the
    face, and still flags and re-acquires it after a gap."""
    first = Tracker(model).track(frames[0], 0)
    x0, y0 = first.points.min(0).astype(int)
    x1, y1 = first.points.max(0).astype(int)
    seq = insert_gaps(frames, [60], 25, "blank", (x0, y0, x1 - x0, y1 - y0))
    colour, grey = Tracker(model), Tracker(model)
    n_colour = 0  # colour frames asked for while a face was in view
    diffs = []
    states = []
    for i, (f, label) in enumerate(seq):
        rc = colour.track(f, i * 40)
        want = grey.wants_colour
        n_colour += want and label != "gap"
        rg = grey.track(f if want else cv2.cvtColor(f, cv2.COLOR_BGR2GRAY), i * 40)
        states.append(rg.status)
        if rc.status is TrackStatus.TRACKING and rg.status is TrackStatus.TRACKING:
            diffs.append(np.abs(rc.points - rg.points).mean() / rc.pose.scale)
    assert n_colour <= 5, n_colour  # the first frame and the search after the gap
    assert len(diffs) > 80 and np.median(diffs) < 0.01, np.median(diffs)
    gap = [lab == "gap" for _, lab in seq]
    j = len(gap) - gap[::-1].index(True)  # first frame after the gap
    assert states[j - 1] in (TrackStatus.LOST, TrackStatus.RECOVERING)
    assert TrackStatus.TRACKING in states[j : j + REACQUIRE_FRAMES + 1]


def test_a_backlit_face_is_found_by_the_local_contrast_search(model, data_dir):
    """A held-out 300-W face in front of a bright wall: too dark for the global pass.

    The person (``indoor_018``, placed in a 640x480 frame as the synthetic sequences do)
    is found by no detector pass that normalises the whole frame at once; the tracker's
    harder search with local contrast (CLAHE) finds and fits her on the first frame.
    """
    from dataclasses import replace

    from service.core.adaptations import fit_dataset
    from service.core.annotations import iter_heldout
    from service.core.detect import DetectorOptions, box_iou, detect_cascade, landmark_box
    from service.core.synth import synthetic_sequence

    ann = next(a for a in iter_heldout(data_dir) if a.image_path.name == "indoor_018.jpg")
    (ad,), _ = fit_dataset(data_dir, data_dir / "candide3" / "candide3.wfm", n_workers=1,
                           anns=[ann])
    img = cv2.imread(str(ann.image_path))
    fr = next(iter(synthetic_sequence(img, ann.points, ad.theta, np.random.default_rng(1004),
                                      n_frames=2)))
    grey = cv2.cvtColor(fr.image, cv2.COLOR_BGR2GRAY)
    truth = landmark_box(fr.points)
    fine = DetectorOptions(cascade_max_side=640)
    assert not any(box_iou(b, truth) > 0.3 for b in detect_cascade(grey, fine))
    local = detect_cascade(grey, replace(fine, cascade_contrast="local"))
    assert any(box_iou(b, truth) > 0.5 for b in local)
    r = Tracker(model).track(fr.image, fr.timestamp_ms)
    assert r.status is TrackStatus.TRACKING
    iod = np.linalg.norm(fr.points[45] - fr.points[36])
    assert np.linalg.norm(r.landmarks - fr.points, axis=1).mean() / iod < 0.1
