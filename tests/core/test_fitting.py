import numpy as np

from service.core.adaptations import mirror_permutation, mirror_theta
from service.core.face import AU, N_PARAMS, SU
from service.core.fitting import fit_landmarks, similarity_init

VERTS = np.array([53, 56, 23, 20, 54, 55, 21, 22, 48, 49, 50, 17, 16, 15, 5, 6, 64, 31, 7, 8,
                  87, 40, 10, 65, 32, 61, 28])


def _theta(rng):
    th = np.zeros(N_PARAMS)
    th[:6] = [0.1, -0.2, 0.15, 320.0, 240.0, 120.0]
    th[SU] = rng.normal(0, 0.15, 14)
    th[AU] = [0.1, 0.4, 0.1, 0.0, 0.1, 0.2, 0.0]
    return th


def test_similarity_init_recovers_roll_scale_translation(geom):
    th = np.zeros(N_PARAMS)
    th[2:6] = [0.3, 100.0, 50.0, 80.0]
    tgt = geom.project(th, VERTS)
    est = similarity_init(geom, tgt, VERTS)
    np.testing.assert_allclose(est[2:6], th[2:6], rtol=1e-9, atol=1e-9)


def test_fit_recovers_synthetic_landmarks(geom):
    rng = np.random.default_rng(1)
    th = _theta(rng)
    tgt = geom.project(th, VERTS) + rng.normal(0, 0.3, (len(VERTS), 2))
    iod = 0.94 * th[5]
    fit = fit_landmarks(geom, tgt, VERTS, np.ones(len(VERTS)), iod)
    assert fit.success
    err = np.linalg.norm(geom.project(fit.theta, VERTS) - geom.project(th, VERTS), axis=1)
    assert err.mean() / iod < 0.01
    assert abs(fit.theta[AU.start + 1] - th[AU.start + 1]) < 0.1  # jaw drop


def test_robust_fit_ignores_an_outlier(geom):
    rng = np.random.default_rng(2)
    th = _theta(rng)
    tgt = geom.project(th, VERTS)
    tgt[3] += [60.0, -40.0]  # one wildly wrong point
    fit = fit_landmarks(geom, tgt, VERTS, np.ones(len(VERTS)), 0.94 * th[5])
    others = np.delete(np.arange(len(VERTS)), 3)
    err = np.linalg.norm(geom.project(fit.theta, VERTS)[others] - tgt[others], axis=1)
    assert np.median(err) / (0.94 * th[5]) < 0.02


def test_mirror_theta_matches_flipped_projection(geom):
    rng = np.random.default_rng(3)
    th = _theta(rng)
    width = 640
    perm = mirror_permutation(geom)
    p = geom.project(th)
    flipped = p.copy()
    flipped[:, 0] = width - 1 - p[:, 0]
    np.testing.assert_allclose(geom.project(mirror_theta(th, width)), flipped[perm], atol=1e-9)
