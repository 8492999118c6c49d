import cv2
import numpy as np

from service.core.aam import make_warp_table, normalise, pca, warp_fast, warp_reference
from service.core.face import N_PARAMS, SU

TOL_U8_WARP = 0.02  # cv2.remap uses 5-bit fixed-point interpolation weights (1/32 of a level)


def test_identity_warp_is_exact(geom):
    table = make_warp_table(geom, np.zeros(14))
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (42, 40), dtype=np.uint8)
    tex = warp_fast(img, table, table.ref_points)[:, 0]
    np.testing.assert_array_equal(tex, img[table.pixels[:, 1], table.pixels[:, 0]])


def test_fast_warp_matches_slow_reference(geom):
    rng = np.random.default_rng(1)
    table = make_warp_table(geom, np.zeros(14))
    img = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 2.0)  # image-like: neighbouring pixels correlate
    th = np.zeros(N_PARAMS)
    th[:6] = [0.1, 0.3, 0.2, 200.0, 150.0, 70.0]
    th[SU] = rng.normal(0, 0.1, 14)
    pts = geom.project(th)
    fast = warp_fast(img, table, pts)
    slow = warp_reference(img, table, pts)
    assert fast.shape == slow.shape == (len(table.pixels), 3)
    # remap rounds to uint8 and quantises the weights: within one grey level + 1/32 per step
    assert np.abs(fast - slow).max() <= 1.0 + 255 * TOL_U8_WARP
    assert np.abs(fast - slow).mean() < 0.5


def test_table_covers_the_lower_face(geom):
    table = make_warp_table(geom, np.zeros(14))
    assert 900 < len(table.pixels) <= 40 * 42
    assert np.allclose(table.bary.sum(1), 1.0)
    assert (table.bary >= -1e-9).all()


def test_pca_matches_svd_up_to_sign():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(60, 500)) @ np.diag(np.linspace(3, 0.1, 500))
    mean, basis, expl = pca(x, 10)
    u, s, _ = np.linalg.svd((x - x.mean(0)).T, full_matrices=False)
    for k in range(10):
        c = float(basis[:, k] @ u[:, k])
        assert abs(abs(c) - 1.0) < 1e-4
    np.testing.assert_allclose(expl, (s[:10] ** 2).sum() / (s**2).sum(), rtol=1e-6)
    np.testing.assert_allclose(basis.T @ basis, np.eye(10), atol=1e-4)


def test_normalise_removes_dc_and_gain():
    rng = np.random.default_rng(3)
    t = rng.normal(5, 2, (100, 3))
    n = normalise(t * 7 + 40)
    np.testing.assert_allclose(n.reshape(100, 3).mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(np.sqrt((n**2).mean()), 1, atol=1e-4)
    np.testing.assert_allclose(n, normalise(t), atol=1e-5)
