"""Golden bytes both ways: encode(values) == GOLDEN and decode(GOLDEN) == values.

Besides a small self-contained stream, every FAP-only test vector (the two visage-made
streams included) is re-encoded from its ``expected.txt`` values with the vector's coding
parameters and must come out byte for byte identical.
"""

import pytest

from service.fap.faps import Fap
from service.fap.fba import (
    EncoderOptions,
    Expression,
    FbaEncoder,
    Viseme,
    decode,
    format_frames,
)

from .conftest import vector_names

GOLDEN_OPTIONS = EncoderOptions(
    fap_quant=2,
    intra_period=3,
    mask=frozenset({Fap.VISEME, Fap.OPEN_JAW, Fap.RAISE_L_I_EYEBROW, Fap.HEAD_YAW}),
    plane_start_codes="intra",
    interpolate=False,
    p_range=2,
    adaptive_p_range=False,
)
GOLDEN_INPUT = [
    ({3: 100, 31: -20, 49: 3400}, Viseme(3, 7, 40, 1)),
    ({3: 160, 31: -10, 49: 3060}, Viseme(3, 7, 20, 1)),
    ({3: 200, 31: 0, 49: 2720}, Viseme(7, 7, 0, 0)),
    ({3: 120, 31: 12, 49: 2380}, Viseme(1, 0, 62, 0)),
]
GOLDEN = bytes.fromhex(
    "000001ba7f000001bbb19002b5800096024aa487c3fc1f0fe0fe1f83f17f17c5f8bf8be2fe20f8de45"
    "0017712294966b9da1fa000001bbb19002b5800096024aa487c3fc3f0fe0fe0f83f17f17c5f8bf8be2"
    "ff6ea83437000001b1"
)
GOLDEN_TEXT = """\
0 pts=0 fap_quant=2 frame_rate=25 V(3,7,40,1) mt=1101001000 3=104 31=-20 49=3400
1 pts=40 fap_quant=2 frame_rate=25 V(3,7,20,1) mt=1101001000 3=160 31=-8 49=3060
2 pts=80 fap_quant=2 frame_rate=25 V(7,7,0,0) mt=1101001000 3=200 31=0 49=2720
3 pts=120 fap_quant=2 frame_rate=25 V(1,0,62,0) mt=1101001000 3=120 31=12 49=2380
"""


def test_encode_golden():
    enc = FbaEncoder(GOLDEN_OPTIONS)
    out = [enc.header()]
    for faps, vis in GOLDEN_INPUT:
        out.append(enc.encode_frame(faps, viseme=vis))
    out.append(enc.end())
    assert b"".join(out) == GOLDEN


def test_decode_golden():
    assert format_frames(decode(GOLDEN)) == GOLDEN_TEXT


def _parse_expected(line):
    toks = line.split()
    frame = {"faps": {}}
    for t in toks[1:]:
        key, _, val = t.partition("=")
        if t.startswith("V("):
            frame["V"] = Viseme(*map(int, t[2:-1].split(",")))
        elif t.startswith("E("):
            frame["E"] = Expression(*map(int, t[2:-1].split(",")))
        elif key in ("pts", "fap_quant", "frame_rate"):
            frame[key] = int(val)
        elif key == "mt":
            frame["mt"] = tuple(int(c) for c in val)
        else:
            frame["faps"][int(key)] = int(val)
    return frame


@pytest.mark.parametrize("name", [n for n in vector_names() if "bap" not in n])
def test_reencode_vector_byte_exact(vectors_dir, name):
    data = (vectors_dir / f"{name}.fba").read_bytes()
    expected = [
        _parse_expected(line)
        for line in (vectors_dir / f"{name}.expected.txt").read_text().splitlines()
    ]
    decoded = decode(data)
    intra = [f.index for f in decoded if f.is_intra]
    first = expected[0]
    mask = set(first["faps"]) | ({1} if "V" in first else set()) | ({2} if "E" in first else set())
    options = EncoderOptions(
        fap_quant=first["fap_quant"],
        intra_period=intra[1] - intra[0] if len(intra) > 1 else 100000,
        mask=frozenset(mask),
        mask_types=first["mt"],
        i_range=31,  # these encoders sent 31 in every min/max table entry
        p_range=31,
        adaptive_p_range=False,
        plane_start_codes="intra" if b"\x00\x00\x01\xbb" in data else "none",
        frame_rate=float(first["frame_rate"]),
    )
    enc = FbaEncoder(options)
    out = [enc.header()]
    for frame, dec in zip(expected, decoded, strict=True):
        out.append(
            enc.encode_frame(
                frame["faps"], viseme=frame.get("V"), expression=frame.get("E"),
                n_skip=dec.n_skip,
            )
        )
    out.append(enc.end())
    assert b"".join(out) == data
