"""How much pitch the fit reads from expression alone, measured on renders.

A 2D fit of CANDIDE-3 can explain a smile partly by the head nodding: the upper lip raiser and
the lip corners move the mouth's points up and down as a pitch does. On renders of a still with
its head fixed and its action units changing (``synth.expression_sequence``) the true pitch
never moves, so whatever the tracked pitch does there is expression read as pose. Regressing
that deviation on the tracked action units' change from the neutral face (within each
sequence, so each person's constant pitch bias does not count) gives one coefficient per unit:
``ActiveModel.pitch_au``, which the tracker takes off the pitch it reports
(``TrackerOptions.decouple_pitch``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from .face import AU, N_AU

__all__ = ["learn_pitch_coupling", "random_schedule"]


def random_schedule(rng: np.random.Generator, au_lo: NDArray, au_hi: NDArray, *,
                    n_frames: int = 160, n_events: int = 5, length: int = 26
                    ) -> tuple[tuple[str, int, int, tuple[float, ...]], ...]:
    """Random expression events for :func:`synth.expression_sequence`.

    Each moves one to three units (normal steps of 0.45, within ``au_lo``..``au_hi``) and
    back over ``length`` frames, with neutral frames between the events.
    """
    starts = np.linspace(8, n_frames - length - 2, n_events).astype(int)
    events = []
    for k, s in enumerate(starts):
        delta = np.zeros(N_AU)
        units = rng.choice(N_AU, size=int(rng.integers(1, 4)), replace=False)
        delta[units] = rng.normal(0.0, 0.45, len(units))
        delta = np.clip(delta, au_lo, au_hi)
        events.append((f"event{k}", int(s), length, tuple(float(v) for v in delta)))
    return tuple(events)


def learn_pitch_coupling(model, stills: Sequence, *, rng: np.random.Generator,
                         n_frames: int = 160, alpha: float = 1.0,
                         progress: Callable[[str], None] | None = None
                         ) -> tuple[NDArray[np.float64], dict]:
    """The per-unit pitch ``(7,)`` (radians per unit) the model's fit reads on renders.

    ``stills`` are training adaptations (``Adaptation``: an image path and its fit),
    near-frontal; each is rendered with a random expression schedule, its head fixed, and
    tracked (without any decoupling). The tracked pitch minus the true one, and the tracked
    units minus the tracker's neutral ones, are centred per sequence and regressed on each
    other (ridge ``alpha`` on the normal equations' scale).
    """
    from .synth import expression_sequence
    from .tracker import Tracker, TrackerOptions
    from .types import TrackStatus

    devs, aus = [], []
    for si, ad in enumerate(stills):
        img = cv2.imread(str(ad.ann.image_path), cv2.IMREAD_COLOR)
        if img is None:
            continue
        sched = random_schedule(rng, model.au_lo - ad.theta[AU], model.au_hi - ad.theta[AU],
                                n_frames=n_frames)
        tr = Tracker(model, TrackerOptions(decouple_pitch=False))
        d, a = [], []
        for f in expression_sequence(img, ad.theta, model.geom, rng, n_frames=n_frames,
                                     schedule=sched):
            r = tr.track(f.image, f.timestamp_ms)
            if r.status is TrackStatus.TRACKING:
                d.append(r.pose.rx - f.theta[0])
                a.append(r.action_units)
        if len(d) < n_frames // 2:
            continue
        d_arr, a_arr = np.array(d[10:]), np.array(a[10:])  # after detection and first fits
        devs.append(d_arr - d_arr.mean())
        aus.append(a_arr - a_arr.mean(0))
        if progress and (si + 1) % 10 == 0:
            progress(f"pitch coupling: {si + 1}/{len(stills)} renders")
    if not devs:
        return np.zeros(N_AU), {"n_sequences": 0}
    y = np.concatenate(devs)
    x = np.concatenate(aus)
    g = x.T @ x
    lam = alpha * np.trace(g) / len(g) * 1e-2
    c = np.linalg.solve(g + lam * np.eye(len(g)), x.T @ y)
    resid = y - x @ c
    report = {"n_sequences": len(devs), "n_frames": int(len(y)),
              "pitch_dev_sd_deg_before": float(np.degrees(y.std())),
              "pitch_dev_sd_deg_after": float(np.degrees(resid.std())),
              "coefficients_deg_per_unit": [float(v) for v in np.degrees(c)]}
    return c, report
