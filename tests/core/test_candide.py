import numpy as np
import pytest

from service.core.candide import ActionUnit, WfmError, load_wfm, parse_wfm, rotation_matrix
from service.core.face import AU, N_PARAMS, SU, FaceGeometry

TOL = 1e-12

MINIMAL = """# tiny model
# VERTEX LIST:
3
0 0 0
1 0 0
0 1 0
# FACE LIST:
1
0 1 2
# ANIMATION UNITS LIST:
1
# AUV0 Test unit
2
1 0.0 0.5 0.0
2 0.1 0.0 0.0
# SHAPE UNITS LIST:
1
# Width
1
1 0.2 0.0 0.0
# ANIMATION PARAMETERS:
1
0 0.5
# SHAPE PARAMETERS:
0
# TEXTURE:
0
# GLOBAL MOTION:
0 0 0
1 1 1
0 0 0
# END OF FILE
"""


def test_real_file_every_section(wireframe):
    w = wireframe
    assert w.vertices.shape == (113, 3)
    assert w.faces.shape == (184, 3)
    assert len(w.animation_units) == 65
    assert len(w.shape_units) == 14
    assert w.animation_units[1].name.startswith("AUV11 Jaw drop")
    assert w.animation_units[6].name.startswith("AUV6")
    faps = w.fap_units()
    assert faps[3].name.startswith("FAP 3 open_jaw") and faps[3].fapu == "MNS"
    assert w.shape_units[12].name == "Eyes vertical difference"
    np.testing.assert_array_equal(w.global_scale, [1, 1, 1])
    assert not w.vertices.flags.writeable


def test_minimal_file_parses_all_sections():
    w = parse_wfm(MINIMAL)
    assert w.animation_params == {0: 0.5}
    assert w.shape_params == {}
    d = w.animation_units[0].dense(3)
    np.testing.assert_allclose(d[1], [0, 0.5, 0])
    np.testing.assert_allclose(d[2], [0.1, 0, 0])


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda s: s.replace("3\n0 0 0\n1 0 0", "3\n0 0 0\n1 zero 0"), "vertex"),
        (lambda s: s.replace("1\n0 1 2", "1\n0 1 7"), "out of range"),
        (lambda s: s.replace("# FACE LIST:\n1\n0 1 2\n", ""), "FACE LIST"),
        (lambda s: s.replace("# ANIMATION UNITS LIST:\n1\n", "# ANIMATION UNITS LIST:\n2\n"),
         "declares 2 units"),
        (lambda s: s.replace("1 0.2 0.0 0.0", "9 0.2 0.0 0.0"), "out of range"),
        (lambda s: s[: s.index("# SHAPE UNITS")] + "# SHAPE UNITS LIST:\n1\n# Width\n3\n1 0 0 0\n",
         "end of file"),
        (lambda s: s.replace("# VERTEX LIST:\n3", "# VERTEX LIST:\n-3"), "negative"),
    ],
)
def test_malformed_files_give_clear_errors(mutate, message):
    with pytest.raises(WfmError, match=message):
        parse_wfm(mutate(MINIMAL))


def test_missing_file_error(tmp_path):
    with pytest.raises(WfmError, match="cannot read"):
        load_wfm(tmp_path / "nope.wfm")


def test_identity_pose_reproduces_model(geom):
    th = np.zeros(N_PARAMS)
    th[5] = 1.0
    p = geom.project(th)
    np.testing.assert_allclose(p[:, 0], geom.mean[:, 0], atol=TOL)
    np.testing.assert_allclose(p[:, 1], -geom.mean[:, 1], atol=TOL)


def test_known_rotations(geom):
    # a yaw of +90 degrees brings +z (towards the camera) to +x
    r = rotation_matrix(0, np.pi / 2, 0)
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=TOL)
    # pitch +90: +y (up) goes to +z
    np.testing.assert_allclose(rotation_matrix(np.pi / 2, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=TOL)
    # roll +90: +x goes to +y
    np.testing.assert_allclose(rotation_matrix(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=TOL)
    th = np.zeros(N_PARAMS)
    th[2], th[3], th[4], th[5] = np.pi / 2, 10.0, 20.0, 2.0
    p = geom.project(th)
    # in the image (y down) model x becomes image -y
    np.testing.assert_allclose(p[:, 0], 10 - 2 * geom.mean[:, 1], atol=1e-9)
    np.testing.assert_allclose(p[:, 1], 20 - 2 * geom.mean[:, 0], atol=1e-9)


def test_units_move_the_expected_vertices(geom, wireframe):
    th = np.zeros(N_PARAMS)
    th[5] = 1.0
    th[AU.start + ActionUnit.JAW_DROP] = 1.0
    v = geom.vertices(th[SU], th[AU])
    moved = np.flatnonzero(np.abs(v - geom.mean).sum(1) > 0)
    np.testing.assert_array_equal(np.sort(moved), np.sort(wireframe.animation_units[1].indices))
    assert v[10, 1] < geom.mean[10, 1]  # chin goes down


def test_geometry_arrays_read_only(wireframe):
    g = FaceGeometry.from_wireframe(wireframe)
    with pytest.raises(ValueError):
        g.mean[0, 0] = 1.0


def test_a_depth_scaled_geometry_moves_only_depths(wireframe, data_dir):
    """``depth_scaled`` multiplies every z (mean and units) and leaves x and y; the fits'
    geometry (``adaptations._geometry``) is the same scaled one."""
    from service.core.adaptations import _geometry

    g = FaceGeometry.from_wireframe(wireframe)
    d = g.depth_scaled(1.3)
    np.testing.assert_array_equal(d.mean[:, :2], g.mean[:, :2])
    np.testing.assert_allclose(d.mean[:, 2], 1.3 * g.mean[:, 2])
    for a, b in ((d.shape_basis, g.shape_basis), (d.au_basis, g.au_basis)):
        np.testing.assert_array_equal(a[:, :2], b[:, :2])
        np.testing.assert_allclose(a[:, 2], 1.3 * b[:, 2])
    rng = np.random.default_rng(0)
    su, au = rng.normal(0, 0.1, 14), rng.normal(0, 0.2, 7)
    np.testing.assert_allclose(d.vertices(su, au), g.vertices(su, au) * [1.0, 1.0, 1.3])
    wfm = str(data_dir / "candide3" / "candide3.wfm")
    np.testing.assert_allclose(_geometry(wfm, 1.3).mean, d.mean)
    np.testing.assert_array_equal(_geometry(wfm).mean, g.mean)
    with pytest.raises(ValueError):
        d.mean[0, 2] = 1.0
