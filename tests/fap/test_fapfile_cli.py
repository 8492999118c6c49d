"""ASCII .fap and JSON-lines files, and the ``facetrack fba`` commands."""

import json

import pytest

from service.cli import main
from service.fap.fapfile import (
    FapFileError,
    FapFrame,
    FapSequence,
    format_fap,
    parse_fap,
    read_jsonl,
    write_jsonl,
)
from service.fap.faps import Fap
from service.fap.fba import Expression, Viseme, decode, format_frames

SEQ = FapSequence(
    (
        FapFrame(0, {Fap.OPEN_JAW: 120, Fap.HEAD_YAW: -3400}, Viseme(3, 5, 40, 1),
                 Expression(2, 60, 4, 10, 1, 0)),
        FapFrame(1, {Fap.OPEN_JAW: 80}, None, Expression(2, 50, 4, 20, 0, 0)),
        FapFrame(2, {}, Viseme(0, 0, 0, 0), None),
    ),
    frame_rate=25.0,
    name="test",
)


def test_fap_text_layout():
    text = format_fap(SEQ)
    lines = text.splitlines()
    assert lines[0] == "2.1 test 25 3"
    mask = lines[1].split()
    assert len(mask) == 68 and mask[:3] == ["1", "1", "1"] and mask[48] == "1"
    # FAP 1 takes 4 values, FAP 2 six, then FAPs in order; a trailing space like Xface
    assert lines[2] == "0 3 5 40 1 2 60 4 10 1 0 120 -3400 "
    assert lines[1].endswith(" ")


def test_fap_round_trip():
    assert parse_fap(format_fap(SEQ)) == SEQ


def test_fap_reader_accepts_comments_and_rejects_bad_lines():
    text = "# made by hand\n\n" + format_fap(SEQ)
    assert parse_fap(text).frames == SEQ.frames
    with pytest.raises(FapFileError, match="header"):
        parse_fap("2.1 x\n")
    with pytest.raises(FapFileError, match="68"):
        parse_fap("2.1 x 25 1\n1 0 1\n0 1 2 3 4\n")
    bad = format_fap(SEQ).splitlines()
    bad[2] = "0 1 2"
    with pytest.raises(FapFileError, match="line 3"):
        parse_fap("\n".join(bad))


def test_jsonl_round_trip(tmp_path):
    path = tmp_path / "f.jsonl"
    write_jsonl(path, SEQ.frames)
    assert tuple(read_jsonl(path)) == SEQ.frames
    assert json.loads(path.read_text().splitlines()[0])["faps"] == {"3": 120, "49": -3400}


def test_cli_decode_prints_expected_format(vectors_dir, capsys):
    name = "synth_viseme_expr_jaw_q1"
    assert main(["fba", "decode", str(vectors_dir / f"{name}.fba")]) == 0
    assert capsys.readouterr().out == (vectors_dir / f"{name}.expected.txt").read_text()


def test_cli_decode_reports_damage(tmp_path, vectors_dir, capsys):
    data = (vectors_dir / "synth_ll_q3_intra7.fba").read_bytes()
    bad = tmp_path / "cut.fba"
    bad.write_bytes(data[: len(data) // 2])
    assert main(["fba", "decode", str(bad)]) == 1
    out = capsys.readouterr()
    assert out.out.count("\n") > 10 and "damaged" in out.err


def test_cli_convert_chain(tmp_path, vectors_dir):
    src = vectors_dir / "synth_ll_q3_intra7.fba"
    fap, jsonl, fba = tmp_path / "a.fap", tmp_path / "a.jsonl", tmp_path / "a.fba"
    assert main(["fba", "convert", str(src), str(fap)]) == 0
    assert main(["fba", "convert", str(fap), str(jsonl)]) == 0
    assert main(["fba", "convert", str(jsonl), str(fba), "--fap-quant", "3"]) == 0
    before, after = decode(src.read_bytes()), decode(fba.read_bytes())
    assert [f.faps for f in after] == [f.faps for f in before]  # lossless at the same quant
    assert format_frames(after).count("\n") == 120


def test_cli_convert_tracker_jsonl_and_render(tmp_path):
    track = tmp_path / "track.jsonl"
    with track.open("w") as fh:
        for k in range(6):
            fh.write(json.dumps({
                "frame": k, "status": "tracking" if k != 3 else "lost", "timestamp_ms": 40 * k,
                "pose": {"rx": 0.0, "ry": 0.05 * k, "rz": 0.0, "tx": 0, "ty": 0, "scale": 1},
                "action_units": {"jaw_drop": 0.1 * k, "outer_brow_raiser": 0.2},
            }) + "\n")
    fba = tmp_path / "t.fba"
    assert main(["fba", "convert", str(track), str(fba), "--mask", "default"]) == 0
    frames = decode(fba.read_bytes())
    assert len(frames) == 6
    assert frames[5].faps[Fap.OPEN_JAW] > frames[1].faps[Fap.OPEN_JAW] > 0
    assert frames[3].faps == frames[2].faps  # no face: the last values are held
    out = tmp_path / "png"
    assert main(["fba", "render", str(fba), "--out", str(out), "--size", "96"]) == 0
    assert len(list(out.glob("*.png"))) == 6


def test_cli_unknown_format(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("hello")
    assert main(["fba", "convert", str(p), str(tmp_path / "y.fap")]) == 2
