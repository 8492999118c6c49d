"""Learn the model's pitch/expression coupling on renders of training people (issue 10).

Renders near-frontal training stills with their heads fixed and random expression events
(``coupling.random_schedule``), tracks them, and regresses the tracked pitch's deviation on the
tracked action units (``coupling.learn_pitch_coupling``); writes a copy of the model with the
coefficients (``ActiveModel.pitch_au``), for ``bench/eval_pose.py`` to compare with the model
itself (held-out renders and real clips)::

    .venv/bin/python bench/eval_pitch_coupling.py --model models/default.npz \\
        --out models/default_pc.npz --n-stills 40
    .venv/bin/python bench/eval_pose.py --models plain=models/default.npz \\
        decoupled=models/default_pc.npz:decouple --max-frames 300
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service import settings  # noqa: E402
from service.core.annotations import iter_dataset  # noqa: E402
from service.core.coupling import learn_pitch_coupling  # noqa: E402
from service.core.model import _cached_fits, load_model, save_model  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=settings.default_model_path())
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--n-stills", type=int, default=40)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args(argv)
    m = load_model(args.model, accept_older=True)
    data = settings.data_dir()
    acc, _ = _cached_fits(data, data / "candide3" / "candide3.wfm", list(iter_dataset(data)), 2,
                          None)
    rng = np.random.default_rng(args.seed)
    front = [a for a in acc if abs(a.theta[0]) < 0.3 and abs(a.theta[1]) < 0.35
             and a.ann.points.shape[0] == 68]
    pick = [front[i] for i in rng.choice(len(front), args.n_stills, replace=False)]
    t0 = time.perf_counter()
    c, report = learn_pitch_coupling(m, pick, rng=rng, progress=print)
    report["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(report, indent=1))
    save_model(replace(m, pitch_au=c), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
