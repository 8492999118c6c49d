"""The arithmetic coder's run of adaptive symbols equals one call per symbol, bit for bit."""

import copy

import numpy as np

from service.fap.arith import MAX_FREQ, AdaptiveModel, ArithEncoder


def _models(rng: np.random.Generator, n_models: int) -> list[AdaptiveModel]:
    models = []
    for _ in range(n_models):
        m = AdaptiveModel(int(rng.integers(1, 60)))
        for _ in range(int(rng.integers(0, 200))):  # a history, so the frequencies differ
            m.update(int(rng.integers(0, m.n)))
        models.append(m)
    return models


def test_encode_adaptive_run_equals_single_calls():
    rng = np.random.default_rng(7)
    stuffed = 0
    for trial in range(300):
        models = _models(rng, int(rng.integers(1, 40)))
        if trial % 10 == 0:  # a model about to halve its counts
            m = models[0]
            while m.total() < MAX_FREQ:
                m.update(0)
        # skewed symbols: long runs of the likeliest one make pending bits and zero runs
        r = rng.random(len(models))
        symbols = [0 if x < 0.25 else m.n - 1 if x < 0.6 else int(rng.integers(0, m.n))
                   for m, x in zip(models, r, strict=True)]
        a, b = ArithEncoder(), ArithEncoder()
        ma, mb = copy.deepcopy(models), copy.deepcopy(models)
        for m, s in zip(ma, symbols, strict=True):
            a.encode_adaptive(m, s)
        b.encode_adaptive_run(mb, symbols)
        assert (a.low, a.high, a.pending, a.zero_run, a.bits) == (
            b.low, b.high, b.pending, b.zero_run, b.bits)
        assert a.flush() == b.flush()
        stuffed += "0" * 22 + "1" in "".join(map(str, a.bits))
        for x, y in zip(ma, mb, strict=True):
            assert x.freq == y.freq and x.neg_cumul == y.neg_cumul
    assert stuffed > 0  # some run reached the stuffing bit
