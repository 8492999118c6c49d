import cv2
import numpy as np
import pytest

from service.core.features import FrameSpec, face_frame, orientation_maps, sample_descriptors

SPEC = FrameSpec()


def _reference_maps(frame, spec):
    """Per-pixel soft binning and explicit cell sums (slow oracle)."""
    gx = cv2.Sobel(frame, cv2.CV_32F, 1, 0, ksize=1).astype(np.float64)
    gy = cv2.Sobel(frame, cv2.CV_32F, 0, 1, ksize=1).astype(np.float64)
    mag = np.hypot(gx, gy)
    ang = np.mod(np.arctan2(gy, gx), 2 * np.pi)
    nb = spec.n_bins
    binned = np.zeros(frame.shape + (nb,))
    pos = ang * nb / (2 * np.pi)
    b0 = np.floor(pos).astype(int) % nb
    fr = pos - np.floor(pos)
    for y in range(frame.shape[0]):
        for x in range(frame.shape[1]):
            binned[y, x, b0[y, x]] += mag[y, x] * (1 - fr[y, x])
            binned[y, x, (b0[y, x] + 1) % nb] += mag[y, x] * fr[y, x]
    return binned


def _reference_descriptor(binned, spec, point, dilation=1):
    """Bilinear interpolation of cell-box sums at each cell centre (slow oracle); the cell
    centres ``dilation`` cells apart, each box ``spec.cell`` pixels wide."""
    c = spec.cell
    out = []
    for oy, ox in [(oy, ox) for oy in range(spec.grid) for ox in range(spec.grid)]:
        cx = point[0] + (ox - (spec.grid - 1) / 2) * c * dilation
        cy = point[1] + (oy - (spec.grid - 1) / 2) * c * dilation

        def box(x0, y0):  # sum over the c x c box with top-left pixel (x0, y0)
            return binned[y0 : y0 + c, x0 : x0 + c].sum((0, 1))

        # box centres lie at x0 + c/2 - 0.5 on even x0
        gx = (cx - (c / 2 - 0.5)) / 2
        gy = (cy - (c / 2 - 0.5)) / 2
        ix, iy = int(np.floor(gx)), int(np.floor(gy))
        fx, fy = gx - ix, gy - iy
        v = ((box(2 * ix, 2 * iy) * (1 - fx) + box(2 * ix + 2, 2 * iy) * fx) * (1 - fy)
             + (box(2 * ix, 2 * iy + 2) * (1 - fx) + box(2 * ix + 2, 2 * iy + 2) * fx) * fy)
        out.append(v)
    d = np.concatenate(out)
    d = d / (np.linalg.norm(d) + 1e-6)
    d = np.minimum(d, spec.clip)
    return d / (np.linalg.norm(d) + 1e-6)


@pytest.mark.parametrize("dilation", [1, 2, 3])
def test_descriptors_match_slow_reference(dilation):
    rng = np.random.default_rng(0)
    frame = cv2.GaussianBlur(rng.uniform(0, 255, (SPEC.size, SPEC.size)), (0, 0), 1.5)
    frame = frame.astype(np.float32)
    maps = orientation_maps(frame, SPEC)
    binned = _reference_maps(frame, SPEC)
    margin = 2 + SPEC.cell * (1 + (SPEC.grid - 1) / 2 * dilation)  # every cell inside
    pts = rng.uniform(margin, SPEC.size - margin, (6, 2))
    fast = sample_descriptors(maps, SPEC, pts, dilation)
    for k, p in enumerate(pts):
        np.testing.assert_allclose(fast[k], _reference_descriptor(binned, SPEC, p, dilation),
                                   atol=2e-4)


def test_a_dilated_descriptor_reads_further_for_as_many_numbers():
    """Before normalisation, the cells of a dilation-2 descriptor at ``p`` nearest its
    top-left corner are every other cell of a plain one at ``p`` - (grid-1)/2 cells."""
    from service.core.features import interpolate_point

    rng = np.random.default_rng(4)
    frame = cv2.GaussianBlur(rng.uniform(0, 255, (SPEC.size, SPEC.size)), (0, 0), 1.5)
    maps = orientation_maps(frame.astype(np.float32), SPEC)
    g, nb, c = SPEC.grid, SPEC.n_bins, SPEC.cell
    px, py = 48.3, 47.6
    wide = np.empty(g * g * nb, np.float32)
    interpolate_point(maps, px, py, SPEC.cell_offsets_first, c, g, wide, 2)
    shift = (g - 1) / 2 * c
    plain = np.empty(g * g * nb, np.float32)
    interpolate_point(maps, px - shift, py - shift, SPEC.cell_offsets_first, c, g, plain, 1)
    wide, plain = wide.reshape(g, g, nb), plain.reshape(g, g, nb)
    np.testing.assert_allclose(wide[:2, :2], plain[::2, ::2], rtol=1e-5, atol=1e-5)
    assert sample_descriptors(maps, SPEC, np.array([[px, py]]), 2).shape == (1, g * g * nb)


def test_face_frame_matches_direct_warp_without_pyramid():
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (300, 400, 3), dtype=np.uint8), (0, 0), 2)
    pose = np.array([0.0, 0.0, 0.2, 210.0, 160.0, 55.0])  # k = 50/55: no pyrDown
    frame, aff = face_frame(img, SPEC, pose)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    direct = cv2.warpAffine(grey, aff, (SPEC.size, SPEC.size), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
    assert np.abs(frame - direct).max() <= 1.0


def test_face_frame_pyramid_keeps_geometry():
    # a bright dot must land at the same frame position with and without the pyramid path
    img = np.zeros((600, 800), np.uint8)
    cv2.circle(img, (430, 310), 6, 255, -1)
    img = cv2.GaussianBlur(img, (0, 0), 3)
    pose = np.array([0.0, 0.0, 0.1, 400.0, 300.0, 150.0])  # k = 1/3: two pyrDowns
    frame, aff = face_frame(img, SPEC, pose)
    expect = aff[:, :2] @ [430, 310] + aff[:, 2]
    ys, xs = np.mgrid[0 : SPEC.size, 0 : SPEC.size]
    wsum = frame.sum()
    got = np.array([(xs * frame).sum() / wsum, (ys * frame).sum() / wsum])
    assert np.linalg.norm(got - expect) < 0.5


def test_kernel_cache_is_seeded_from_a_prebuilt_folder(tmp_path):
    """The image ships kernels compiled at build time: the first process copies them into
    the (empty, writable) numba cache, and the kernels load from it."""
    import os
    import subprocess
    import sys

    seed, cache = tmp_path / "seed", tmp_path / "cache"
    code = "from service.core.features import warm_up; warm_up()"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(seed))
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    built = sorted(p.name for p in seed.rglob("*.nbi"))
    assert built
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), FACETRACK_NUMBA_CACHE_SEED=str(seed))
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    assert sorted(p.name for p in cache.rglob("*.nbi")) == built
