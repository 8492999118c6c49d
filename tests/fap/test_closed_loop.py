"""Closed loop on real tracking: track -> FAPs -> FBA -> decode -> player == tracked mesh."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.core.tracker import Tracker
from service.core.types import TrackStatus
from service.fap.closed_loop import TrackedFrame, closed_loop
from service.fap.fba import EncoderOptions

#: Target of issue 4: mean error of the FAP-driven feature coordinates at the default
#: quantisation, as a fraction of the inter-ocular distance.
MAX_MEAN_IOD = 0.01
N_FRAMES = 60


@pytest.fixture(scope="module")
def tracked(model, short_clip):
    tracker = Tracker(model)
    cap = cv2.VideoCapture(str(short_clip))
    results = []
    try:
        while len(results) < N_FRAMES:
            ok, bgr = cap.read()
            if not ok:
                break
            results.append(tracker.track(bgr, len(results) * 40))
    finally:
        cap.release()
    assert len(results) == N_FRAMES
    neutral = tracker.neutral_vertices
    if neutral is None:
        neutral = model.geom.vertices(model.su_mean, np.zeros(model.geom.au_basis.shape[-1]))
    # each frame's own neutral: the mesh minus its (resting-relative) action units
    frames = [
        TrackedFrame(r.vertices, (r.pose.rx, r.pose.ry, r.pose.rz),
                     r.vertices - model.geom.au_basis @ r.action_units)
        for r in results if r.status in (TrackStatus.TRACKING, TrackStatus.RECOVERING)
    ]
    assert len(frames) >= N_FRAMES // 2, "the tracker lost the face on the test clip"
    return neutral, frames


def test_closed_loop_default_quantisation(wireframe, tracked):
    neutral, frames = tracked
    loop = closed_loop(wireframe, neutral, frames, EncoderOptions())
    assert len(loop.faps) == len(frames)
    assert loop.axis_error.mean() < MAX_MEAN_IOD
    # the stream is the bottleneck only through quantisation: one step of the coarsest FAP
    assert loop.axis_error.max() < 3 * MAX_MEAN_IOD
    # head rotation survives within one quantisation step (QP 170 x fap_quant AU)
    step = 170 * EncoderOptions().fap_quant * 1e-5
    assert np.abs(loop.rotation_error).max() <= step / 2 + 1e-9


def test_closed_loop_expression_is_reproduced(wireframe, tracked):
    """The loop reproduces the tracked motion, not only the neutral face."""
    neutral, frames = tracked
    loop = closed_loop(wireframe, neutral, frames, EncoderOptions(fap_quant=1))
    moved = max(float(np.abs(t - neutral).max()) for t in loop.targets)
    assert moved > 0.02 * loop.fapu.inter_ocular  # the tracked face does move
    assert loop.axis_error.mean() < MAX_MEAN_IOD / 5  # finer quantiser, smaller error
