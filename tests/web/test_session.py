"""TrackingSession without any web library."""

from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest

from service.fap.fba import EncoderOptions, FbaEncoder, decode
from service.session import SessionOptions, TrackingSession


@pytest.mark.parametrize("starts", ["intra", "all"])
def test_tail_matches_encoder_end_oracle(starts):
    rng = np.random.default_rng(0)
    enc = FbaEncoder(EncoderOptions(fap_quant=1, plane_start_codes=starts))
    enc.header()
    for _ in range(40):
        enc.encode_frame({3: int(rng.integers(-200, 200)), 48: int(rng.integers(-9000, 9000))})
        assert enc.tail() == copy.deepcopy(enc).end()[:-4]


def test_session_stream_and_counters(model, clip_frames):
    s = TrackingSession(model, SessionOptions(fps=25, intra_period=10))
    data = s.header()
    for i, img in enumerate(clip_frames[:12]):
        out = s.track(img, i * 40)
        data += out.chunk
    data += s.end()
    assert s.n_frames == 12
    frames = decode(data)
    assert len(frames) == 12 and frames[0].is_intra and frames[10].is_intra


def test_session_imports_no_web_library():
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in {'fastapi', 'starlette', 'pydantic', 'uvicorn'}:\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import service.session\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_warm_up_runs_on_the_model(model):
    """The compute processes' warm-up (every per-frame path on synthetic frames) runs."""
    TrackingSession.warm_up(model)
