"""Encoder -> decoder round trips: decoded frames equal the encoder's own reconstruction."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.fap.faps import FAP_GROUPS, Fap
from service.fap.fba import (
    FBA_OBJECT_END_CODE,
    EncoderOptions,
    Expression,
    FbaEncoder,
    Viseme,
    decode,
)

SETTINGS = settings(
    max_examples=25, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


@st.composite
def masks(draw):
    """A mask and per-group mask types covering all four types."""
    mask: set[Fap] = set()
    types = []
    for first, last in FAP_GROUPS:
        members = [Fap(f) for f in range(first, last + 1)]
        t = draw(st.sampled_from([0, 1, 2, 3]))
        if t == 3:
            chosen = members
        elif t == 0:
            chosen = []
        else:
            chosen = draw(st.lists(st.sampled_from(members), unique=True, max_size=len(members)))
        mask.update(chosen)
        types.append(t)
    return frozenset(mask), tuple(types)


def _random_inputs(rng, n_frames, step, with_ve, jump_p=0.05):
    values = np.zeros(69, dtype=np.int64)
    out = []
    for _ in range(n_frames):
        values[3:] += rng.integers(-step, step + 1, 66)
        if rng.random() < jump_p:
            values[3:] = rng.integers(-2000, 2001, 66)  # a jump: forces an intra frame
        faps = {f: int(values[f]) for f in range(3, 69)}
        vis = expr = None
        if with_ve:
            vis = Viseme(int(rng.integers(15)), int(rng.integers(15)), int(rng.integers(64)),
                         int(rng.integers(2)))
            expr = Expression(int(rng.integers(7)), int(rng.integers(64)), int(rng.integers(7)),
                              int(rng.integers(64)), int(rng.integers(2)), int(rng.integers(2)))
        out.append((faps, vis, expr, int(rng.integers(0, 3)) if rng.random() < 0.1 else 0))
    return out


def _encode(options, inputs, force=()):
    enc = FbaEncoder(options)
    chunks = [enc.header()]
    recs = []
    for k, (faps, vis, expr, n_skip) in enumerate(inputs):
        if k in force:
            enc.force_intra()
        chunks.append(enc.encode_frame(
            faps,
            viseme=vis if Fap.VISEME in options.mask else None,
            expression=expr if Fap.EXPRESSION in options.mask else None,
            n_skip=n_skip,
        ))
        recs.append(enc.reconstruction)
    chunks.append(enc.end())
    return chunks, recs


@SETTINGS
@given(
    fap_quant=st.integers(0, 31),
    mask_and_types=masks(),
    intra_period=st.integers(1, 1000),
    psc=st.sampled_from(["none", "intra", "all"]),
    p_range=st.one_of(st.none(), st.integers(1, 31)),
    adaptive=st.booleans(),
    i_range=st.one_of(st.none(), st.integers(0, 31)),
    step=st.sampled_from([0, 3, 40, 400]),
    seed=st.integers(0, 2**32 - 1),
)
def test_roundtrip_property(fap_quant, mask_and_types, intra_period, psc, p_range, adaptive,
                            i_range, step, seed):
    mask, types = mask_and_types
    options = EncoderOptions(
        fap_quant=fap_quant, mask=mask, mask_types=types, intra_period=intra_period,
        plane_start_codes=psc, p_range=p_range, i_range=i_range, adaptive_p_range=adaptive,
    )
    rng = np.random.default_rng(seed)
    inputs = _random_inputs(rng, 60, step, with_ve=True)
    chunks, recs = _encode(options, inputs, force={17})
    decoded = decode(b"".join(chunks))
    assert decoded == recs
    assert decoded[17].is_intra
    if fap_quant == 0 and i_range is None and step <= 40:
        # no quantisation: small values come back exactly
        for rec, (faps, *_rest) in zip(recs, inputs, strict=True):
            assert all(rec.faps[f] == faps[int(f)] for f in rec.faps if abs(faps[int(f)]) < 1800)


@pytest.mark.parametrize("fap_quant", range(32))
def test_every_fap_quant_all_faps_visemes_expressions(fap_quant):
    options = EncoderOptions(fap_quant=fap_quant, mask=frozenset(Fap), intra_period=10)
    inputs = _random_inputs(np.random.default_rng(fap_quant), 12, 25, with_ve=True)
    chunks, recs = _encode(options, inputs)
    assert decode(b"".join(chunks)) == recs


@pytest.mark.parametrize("intra_period", [1, 2, 7, 25, 250, 1000])
def test_intra_period(intra_period):
    options = EncoderOptions(intra_period=intra_period, fap_quant=4)
    inputs = _random_inputs(np.random.default_rng(1), 40, 5, with_ve=False, jump_p=0)
    chunks, recs = _encode(options, inputs)
    decoded = decode(b"".join(chunks))
    assert decoded == recs
    assert [f.index for f in decoded if f.is_intra] == list(range(0, 40, intra_period))


def test_long_p_run_triggers_model_rescale():
    # 3-symbol inter alphabets (fap_quant 31, p_range 1) reach the 16383 total after
    # 16380 inter symbols; run past it for FAP 3, the viseme and the expression models.
    options = EncoderOptions(
        fap_quant=31, p_range=1, intra_period=100000,
        mask=frozenset({Fap.VISEME, Fap.EXPRESSION, Fap.OPEN_JAW}),
    )
    rng = np.random.default_rng(7)
    n = 16600
    jaw = np.cumsum(rng.integers(-1, 2, n) * 124)
    enc = FbaEncoder(options)
    chunks = [enc.header()]
    recs = []
    for k in range(n):
        vis = Viseme(int(rng.integers(15)), 0, 31 * int(rng.integers(3)), 0) if k % 50 == 0 \
            else None
        chunks.append(enc.encode_frame({3: int(jaw[k])}, viseme=vis))
        recs.append(enc.reconstruction)
    chunks.append(enc.end())
    assert sum(r.is_intra for r in recs) == 1
    model = enc._state.models[2]
    assert model is not None and sum(model.freq) < n  # the counts were halved
    assert decode(b"".join(chunks)) == recs


@pytest.mark.parametrize("psc", ["none", "intra", "all"])
def test_cut_after_any_chunk_then_end(psc):
    options = EncoderOptions(intra_period=4, fap_quant=3, plane_start_codes=psc,
                             mask=frozenset(Fap) - {Fap.EXPRESSION})
    inputs = _random_inputs(np.random.default_rng(3), 10, 30, with_ve=True)
    full_chunks, recs = _encode(options, inputs)
    for k in range(len(inputs) + 1):
        enc = FbaEncoder(options)
        chunks = [enc.header()]
        for faps, vis, _expr, n_skip in inputs[:k]:
            chunks.append(enc.encode_frame(faps, viseme=vis, n_skip=n_skip))
        assert chunks == full_chunks[: k + 1]  # the chunks do not depend on what follows
        data = b"".join(chunks) + enc.end()
        assert decode(data) == recs[:k]
        if psc == "all":  # every chunk ends aligned: the bare end code closes any prefix
            assert decode(b"".join(full_chunks[: k + 1]) + FBA_OBJECT_END_CODE.to_bytes(4)) \
                == recs[:k]


def test_resume_starts_new_stream_with_intra():
    options = EncoderOptions(intra_period=100)
    enc = FbaEncoder(options)
    first = [enc.header(), enc.encode_frame({3: 10}), enc.encode_frame({3: 20}), enc.end()]
    second = [enc.header(), enc.encode_frame({3: 30}), enc.encode_frame({3: 40})]
    enc.force_intra()
    second += [enc.encode_frame({3: 50}), enc.end()]
    a, b = decode(b"".join(first)), decode(b"".join(second))
    assert [f.is_intra for f in a] == [True, False]
    assert [f.is_intra for f in b] == [True, False, True]
    assert [f.pts_ms for f in b] == [0, 40, 80]


def test_encoder_rejects_bad_use():
    enc = FbaEncoder()
    with pytest.raises(ValueError, match="header"):
        enc.encode_frame({3: 1})
    enc.header()
    with pytest.raises(ValueError, match="3..68"):
        enc.encode_frame({1: 1})
    with pytest.raises(ValueError, match="VISEME"):
        enc.encode_frame({}, viseme=Viseme(1, 2, 3))
    enc.end()
    with pytest.raises(ValueError, match="header"):
        enc.end()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fap_quant": 32}, {"fap_quant": -1}, {"intra_period": 0}, {"frame_rate": 29.97},
        {"plane_start_codes": "sometimes"}, {"p_range": 0}, {"i_range": 32},
        {"mask": frozenset({99})}, {"mask_types": (3,) * 10},
        {"mask": frozenset({Fap.OPEN_JAW}), "mask_types": (0,) * 10},
    ],
)
def test_options_validated(kwargs):
    with pytest.raises(ValueError):
        EncoderOptions(**kwargs)


def test_options_frozen():
    with pytest.raises(AttributeError):
        EncoderOptions().fap_quant = 3  # type: ignore[misc]


def test_adaptive_inter_ranges_shrink_and_round_trip():
    inputs = _random_inputs(np.random.default_rng(5), 120, 3, with_ve=False, jump_p=0)
    sizes = {}
    for adaptive in (False, True):
        options = EncoderOptions(intra_period=30, fap_quant=4, p_range=6,
                                 adaptive_p_range=adaptive)
        chunks, recs = _encode(options, inputs)
        assert decode(b"".join(chunks)) == recs
        assert [r.index for r in recs if r.is_intra] == [0, 30, 60, 90]
        sizes[adaptive] = len(b"".join(chunks))
    assert sizes[True] < sizes[False]
