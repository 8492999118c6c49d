"""The benchmarks' own arithmetic: the MediaPipe pose and the three-cornered hat.

``bench/mediapipe68.py`` turns a FaceMesh into a head pose by a 3-D similarity fit and reads
the angles in CANDIDE-3's convention; ``bench/eval_agreement.py`` estimates each tracker's own
error from the disagreements of three methods. Both feed BENCHMARKS.md, so both are checked
on cases with a known answer (no peer venv needed).
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from eval_agreement import compare, three_cornered_hat  # noqa: E402
from mediapipe68 import _fit_point, _model_frame, _similarity, euler, pose3d  # noqa: E402

from service.core.candide import rotation_matrix  # noqa: E402


def test_euler_inverts_the_rotation_matrix():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-0.8, 0.8, 3)
        np.testing.assert_allclose(euler(rotation_matrix(*a)), a, atol=1e-12)


def test_similarity_recovers_scale_rotation_and_shift():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(40, 3))
    rot = rotation_matrix(0.3, -0.2, 0.1)
    dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 3.0])
    s, r, t = _similarity(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-12)


def test_pose3d_reads_a_turned_mesh_in_candide_angles():
    """A canonical mesh turned by a known pose, written as FaceMesh writes it (y down, z
    away), reads back that pose; the canonical's own pose is composed in."""
    rng = np.random.default_rng(2)
    canon = rng.normal(size=(468, 3))
    own = np.array([0.05, -0.02, 0.01])
    c = {"mesh": canon.tolist(), "rigid": list(range(0, 468, 3)),
         "rotation": rotation_matrix(*own).tolist()}
    turn = np.array([0.2, -0.3, 0.15])
    frame = 40.0 * canon @ rotation_matrix(*turn).T + 300.0
    mesh = frame * np.array([1.0, -1.0, -1.0])  # back to FaceMesh's axes
    np.testing.assert_allclose(_model_frame(mesh), frame)
    want = euler(rotation_matrix(*turn) @ rotation_matrix(*own))
    np.testing.assert_allclose(pose3d(mesh, c), want, atol=1e-9)


def test_fit_point_weights_sum_to_one_and_reproduce_an_affine_point():
    rng = np.random.default_rng(3)
    cand = rng.normal(size=(200, 4, 2)) * 10
    w = np.array([0.5, 0.3, 0.4, -0.2])
    target = np.einsum("k,nkd->nd", w, cand)
    got = _fit_point(cand, target, np.ones(200))
    assert got.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(got, w, atol=1e-9)


def test_three_cornered_hat_recovers_independent_errors():
    """Three methods tracking one trajectory with independent errors of known size: the
    disagreements of the pairs give each method's own error back."""
    rng = np.random.default_rng(4)
    n = 4000
    truth = np.zeros((n, 68, 2))
    truth[:, 36] = [100.0, 100.0]
    truth[:, 45] = [200.0, 100.0]  # IOD 100 px
    truth += rng.normal(size=(1, 68, 2)) * 5 + np.linspace(0, 20, n)[:, None, None]
    sizes = {"ours": 1.0, "mediapipe": 1.5, "dlib": 0.7}  # px, per coordinate
    pts = {}
    for k, s in sizes.items():
        off = rng.normal(size=(1, 68, 2)) * 3  # a constant offset: it must not count
        off[:, [36, 45]] = 0.0  # (but would scale the IOD)
        pts[k] = truth + off + rng.normal(size=truth.shape) * s
    res = compare(pts)
    for k, s in sizes.items():
        want = s * np.sqrt(2) / 100.0  # RMS of the 2-D error over the IOD
        assert res["own"][k] == pytest.approx(want, rel=0.05), k
    assert three_cornered_hat(res["pairs"], list(pts)) == res["own"]
