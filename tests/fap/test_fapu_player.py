"""FAPU, FAP signs on known CANDIDE-3 deformations, and the player closing the loop."""

import numpy as np
import pytest

from service.core.candide import ActionUnit, load_wfm
from service.fap.faps import FAP_INFO, Fap
from service.fap.fapu import MODEL_FAPS, FapUnits, faps_from_model, fapu_from_neutral
from service.fap.fba import DEFAULT_MASK, SYMMETRIC_MASK, EncoderOptions, FbaEncoder, decode
from service.fap.player import FapPlayer, feature_error, render_mesh, side_by_side, write_frames
from service.settings import candide_path

#: Closed-loop tolerance: fraction of the inter-ocular distance.
TOL_IOD = 0.01


@pytest.fixture(scope="module")
def wfm():
    path = candide_path()
    if not path.is_file():
        pytest.skip(f"CANDIDE-3 model not found at {path}")
    return load_wfm(path)


@pytest.fixture(scope="module")
def player(wfm):
    return FapPlayer(wfm)


def _au(wfm, au, amount=1.0):
    alpha = np.zeros(len(ActionUnit))
    alpha[au] = amount
    return wfm.vertices + wfm.animation_basis() @ alpha


def test_fapu_of_neutral_candide(wfm):
    fu = fapu_from_neutral(wfm.vertices)
    # ISO-style neutral distances of mpeg4/fapu.csv, divided by 1024
    for got, dist in [(fu.irisd, 0.082), (fu.es, 0.613), (fu.ens, 0.4225), (fu.mns, 0.196),
                      (fu.mw, 0.492)]:
        assert got == pytest.approx(dist / 1024, abs=5e-4 / 1024)
    assert fu.au == 1e-5
    assert fu.of_fap(Fap.OPEN_JAW) == fu.mns
    assert fu.of_fap(Fap.SHIFT_JAW) == fu.mw  # standard unit (the .wfm comment says MNS)
    with pytest.raises(ValueError):
        FapUnits(irisd=0, es=1, ens=1, mns=1, mw=1)


def test_neutral_face_has_zero_faps(wfm):
    fu = fapu_from_neutral(wfm.vertices)
    faps = faps_from_model(wfm.vertices, wfm.vertices, 0, 0, 0, fu)
    assert set(faps) == set(MODEL_FAPS)
    assert all(v == 0 for v in faps.values())


def test_jaw_drop_gives_positive_open_jaw(wfm):
    fu = fapu_from_neutral(wfm.vertices)
    f = faps_from_model(wfm.vertices, _au(wfm, ActionUnit.JAW_DROP), 0, 0, 0, fu)
    assert f[Fap.OPEN_JAW] > 0
    assert f[Fap.RAISE_B_MIDLIP] < 0 and f[Fap.RAISE_B_MIDLIP_O] < 0  # the lower lip goes down
    assert f[Fap.DEPRESS_CHIN] < 0  # standard: positive is up; the chin boss goes down


def test_brow_raiser_and_lowerer_signs(wfm):
    fu = fapu_from_neutral(wfm.vertices)
    up = faps_from_model(wfm.vertices, _au(wfm, ActionUnit.OUTER_BROW_RAISER), 0, 0, 0, fu)
    for f in (Fap.RAISE_L_O_EYEBROW, Fap.RAISE_R_O_EYEBROW, Fap.RAISE_L_M_EYEBROW,
              Fap.RAISE_R_M_EYEBROW, Fap.RAISE_L_I_EYEBROW, Fap.RAISE_R_I_EYEBROW):
        assert up[f] > 0
    down = faps_from_model(wfm.vertices, _au(wfm, ActionUnit.BROW_LOWERER), 0, 0, 0, fu)
    assert down[Fap.RAISE_L_I_EYEBROW] < 0 and down[Fap.RAISE_R_I_EYEBROW] < 0
    # both inner brows move towards the nose: squeeze_l is "right", squeeze_r is "left"
    assert down[Fap.SQUEEZE_L_EYEBROW] > 0 and down[Fap.SQUEEZE_R_EYEBROW] > 0


def test_eyes_closed_and_lip_signs(wfm):
    fu = fapu_from_neutral(wfm.vertices)
    shut = faps_from_model(wfm.vertices, _au(wfm, ActionUnit.EYES_CLOSED), 0, 0, 0, fu)
    for f in (Fap.CLOSE_T_L_EYELID, Fap.CLOSE_T_R_EYELID, Fap.CLOSE_B_L_EYELID,
              Fap.CLOSE_B_R_EYELID):
        assert shut[f] > 0
    wide = faps_from_model(wfm.vertices, _au(wfm, ActionUnit.LIP_STRETCHER), 0, 0, 0, fu)
    assert wide[Fap.STRETCH_L_CORNERLIP] > 0 and wide[Fap.STRETCH_R_CORNERLIP] > 0
    assert wide[Fap.STRETCH_L_CORNERLIP_O] > 0 and wide[Fap.STRETCH_R_CORNERLIP_O] > 0
    sad = faps_from_model(wfm.vertices, _au(wfm, ActionUnit.LIP_CORNER_DEPRESSOR), 0, 0, 0, fu)
    assert sad[Fap.RAISE_L_CORNERLIP] < 0 and sad[Fap.RAISE_R_CORNERLIP_O] < 0
    lift = faps_from_model(wfm.vertices, _au(wfm, ActionUnit.UPPER_LIP_RAISER), 0, 0, 0, fu)
    assert lift[Fap.LOWER_T_MIDLIP] < 0 and lift[Fap.LOWER_T_MIDLIP_O] < 0


def test_head_rotation_faps(wfm):
    fu = fapu_from_neutral(wfm.vertices)
    f = faps_from_model(wfm.vertices, wfm.vertices, 0.1, -0.2, 0.05, fu)
    assert (f[Fap.HEAD_PITCH], f[Fap.HEAD_YAW], f[Fap.HEAD_ROLL]) == (10000, -20000, 5000)


def test_player_corrects_wfm_sign_errors(player):
    assert player.flipped == (Fap.DEPRESS_CHIN,)
    v = player.animate({Fap.DEPRESS_CHIN: 100})
    assert v[9, 1] > player.neutral[9, 1]  # positive depress_chin raises 2.10
    for f in player.supported:
        info = FAP_INFO[f]
        assert info.fapu is not None


def test_player_plays_single_faps_exactly(player):
    fu = player.fapu
    for f in (Fap.OPEN_JAW, Fap.STRETCH_L_CORNERLIP, Fap.CLOSE_T_R_EYELID, Fap.RAISE_L_O_EYEBROW,
              Fap.SHIFT_JAW, Fap.RAISE_B_MIDLIP_O):
        v = player.animate({f: 300})
        back = faps_from_model(player.neutral, v, 0, 0, 0, fu, faps=[f])
        assert back[f] == 300


@pytest.mark.parametrize("seed", range(3))
def test_closed_loop_au_deformation(wfm, player, seed):
    rng = np.random.default_rng(seed)
    alpha = rng.uniform(-0.2, 0.8, len(ActionUnit))
    target = wfm.vertices + wfm.animation_basis() @ alpha
    pose = rng.uniform(-0.3, 0.3, 3)
    faps = faps_from_model(wfm.vertices, target, *pose, player.fapu)
    enc = FbaEncoder(EncoderOptions())  # default quantisation and mask
    data = enc.header() + enc.encode_frame(faps) + enc.end()
    frame = decode(data)[0]
    assert set(frame.faps) == SYMMETRIC_MASK  # the default: left side, interpolated
    decoded = frame.interpolated()
    assert set(decoded) == DEFAULT_MASK
    played = player.animate(decoded)
    errors = feature_error(played, target, list(decoded))
    assert errors.max() < TOL_IOD * player.fapu.inter_ocular
    rot = player.rotation(decoded)
    assert np.allclose(rot, pose, atol=170 * EncoderOptions().fap_quant * 1e-5)  # one step


def test_render_and_write(tmp_path, player):
    img = player.render({Fap.OPEN_JAW: 400, Fap.HEAD_YAW: 20000}, size=(160, 120))
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img.max() > 100  # lines were drawn
    both = side_by_side(np.zeros((60, 80), np.uint8), img)
    assert both.shape == (60, 80 + 80, 3)
    assert write_frames([img, img], tmp_path / "png") == 2
    assert len(list((tmp_path / "png").glob("*.png"))) == 2
    assert write_frames([img] * 3, tmp_path / "v.mp4") == 3
    assert (tmp_path / "v.mp4").stat().st_size > 0
    bg = render_mesh(player.neutral, player.wireframe.faces, background=np.zeros((50, 50, 3),
                                                                               np.uint8))
    assert bg.shape == (50, 50, 3)


def test_faps_match_the_per_fap_definition(wfm):
    """The vectorised mapping equals the definition FAP by FAP: the displacement of the
    feature point (mean of its vertices) along the FAP's axis, signed, in its FAPU."""
    from service.fap.fapu import load_feature_map

    fm = load_feature_map()
    n0 = np.asarray(wfm.vertices, dtype=np.float64)
    fu = fapu_from_neutral(n0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        n1 = n0 + rng.normal(0, 0.02, n0.shape)
        rx, ry, rz = rng.normal(0, 0.2, 3)
        got = faps_from_model(n0, n1, rx, ry, rz, fu)
        assert list(got) == list(MODEL_FAPS)
        for f, value in got.items():
            info = FAP_INFO[f]
            if f in (Fap.HEAD_PITCH, Fap.HEAD_YAW, Fap.HEAD_ROLL):
                angle = {Fap.HEAD_PITCH: rx, Fap.HEAD_YAW: ry, Fap.HEAD_ROLL: rz}[f]
                want = angle / fu.au
            else:
                idx = list(fm.points[info.feature_point])
                d = (n1[idx].mean(0) - n0[idx].mean(0))[info.axis]
                want = info.sign * d / fu.of_fap(f)
            assert abs(value - want) <= 0.5 + 1e-6, (f, value, want)
    with pytest.raises(ValueError, match="not finite"):
        faps_from_model(n0, n0 * np.nan, 0, 0, 0, fu)


def test_fap_meter_measures_each_fap_as_defined(wfm):
    """The session's FapMeter (gathers once, then one weighted sum a frame) against the
    definition FAP by FAP: the feature point's displacement along the FAP's axis, signed, in
    its FAPU; head rotations in AU; for random faces, twice on one meter."""
    from service.fap.fapu import _ROTATION_FAPS, FapMeter, load_feature_map

    fm = load_feature_map()
    rng = np.random.default_rng(7)
    neutral = wfm.vertices + rng.normal(0, 0.01, wfm.vertices.shape)
    fu = fapu_from_neutral(neutral, fm)
    meter = FapMeter(neutral, fu, feature_map=fm)
    assert meter.keys == tuple(int(f) for f in MODEL_FAPS)
    for _ in range(2):
        animated = neutral + rng.normal(0, 0.02, neutral.shape)
        rot = rng.uniform(-0.5, 0.5, 3)
        got = dict(zip(meter.keys, meter.measure(animated, *rot), strict=True))
        for f in MODEL_FAPS:
            info = FAP_INFO[f]
            if f in _ROTATION_FAPS:
                want = rot[_ROTATION_FAPS.index(f)] / fu.au
            else:
                d = fm.position(animated, info.feature_point) - fm.position(neutral,
                                                                            info.feature_point)
                want = info.sign * d[info.axis] / fu.of(info.fapu)
            assert got[int(f)] == int(np.rint(want)), f
    with pytest.raises(ValueError):
        meter.measure(animated[:10], 0, 0, 0)
