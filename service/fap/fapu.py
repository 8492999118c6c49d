"""FAPU from a neutral CANDIDE-3 face, and FAPs from a tracked (animated) CANDIDE-3 face.

Feature points are CANDIDE-3 vertices (``candide3/mpeg4_fdp_to_candide3.csv``, Ahlberg's
Appendix B; the pupils 3.5/3.6 are means of four iris vertices). The FAPU use the ISO
definitions measured on those vertices (``mpeg4/fapu.csv``), each distance / 1024:

- IRISD0 = 3.1.y - 3.3.y (eyelid gap; mean of both eyes), ES0 = 3.5.x - 3.6.x,
- ENS0 = 3.5.y - 9.15.y (pupil height above the nose bottom), MNS0 = 9.15.y - 2.2.y,
- MW0 = 8.3.x - 8.4.x, and AU = 1e-5 rad.

A translational FAP is the displacement of its feature point from the neutral face along the
FAP's axis, positive in the direction the standard gives (``faps.FAP_INFO``), in FAPU. Head
pitch/yaw/roll come from the tracker's rotation angles: with
``R = Rz(rz) Ry(ry) Rx(rx)`` in the CANDIDE-3 frame (y up, +x the subject's left, +z towards
the camera) a positive ``rx`` tips the top of the head towards the camera (head pitch *down*),
a positive ``ry`` turns the nose to the subject's left (yaw *left*) and a positive ``rz``
tilts the top of the head to the subject's right (roll *right*), so all three FAPs have the
sign of the angle.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from ..core.candide import Wireframe
from ..core.types import AU_NAMES
from ..settings import data_dir
from .faps import FAP_INFO, Fap, Fapu

__all__ = [
    "AU_RAD",
    "MODEL_FAPS",
    "FapUnits",
    "FeatureMap",
    "fapu_from_neutral",
    "faps_from_model",
    "faps_from_track_record",
    "load_feature_map",
]

#: The angle unit, radians.
AU_RAD = 1e-5
_ROTATION_FAPS = (Fap.HEAD_PITCH, Fap.HEAD_YAW, Fap.HEAD_ROLL)


@dataclass(frozen=True)
class FapUnits:
    """Facial animation parameter units of one face, in model units per FAP unit.

    Attributes
    ----------
    irisd, es, ens, mns, mw : float
        Neutral distances / 1024 (IRISD0, ES0, ENS0, MNS0, MW0).
    au : float
        Angle unit, radians (1e-5).
    """

    irisd: float
    es: float
    ens: float
    mns: float
    mw: float
    au: float = AU_RAD

    def __post_init__(self) -> None:
        for name in ("irisd", "es", "ens", "mns", "mw", "au"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"FAPU {name.upper()} must be positive and finite, got {v}")

    def of(self, unit: Fapu) -> float:
        """Size of one FAP unit of kind ``unit`` (model units, or radians for AU)."""
        return float(getattr(self, unit.value.lower()))

    def of_fap(self, fap: Fap | int) -> float:
        """Size of one unit of a FAP's value (standard FAPU, not the ``.wfm`` comment)."""
        unit = FAP_INFO[Fap(int(fap))].fapu
        if unit is None:
            raise ValueError(f"FAP {int(fap)} has no FAPU (visemes and expressions)")
        return self.of(unit)

    @property
    def inter_ocular(self) -> float:
        """Eye separation ES0 in model units (``es * 1024``)."""
        return self.es * 1024


@dataclass(frozen=True)
class FeatureMap:
    """MPEG-4 feature points on the CANDIDE-3 mesh.

    Attributes
    ----------
    points : mapping of str to tuple of int
        Feature point (``"2.1"``) to the vertices whose mean is that point.
    """

    points: Mapping[str, tuple[int, ...]]

    def position(self, vertices: NDArray[np.float64], point: str) -> NDArray[np.float64]:
        """Position ``(3,)`` of feature point ``point`` on ``vertices`` ``(N, 3)``."""
        return vertices[list(self.points[point])].mean(axis=0)

    def vertex_of(self, fap: Fap | int) -> tuple[int, ...]:
        """Vertices of the feature point a FAP moves."""
        return self.points[FAP_INFO[Fap(int(fap))].feature_point]


@lru_cache(maxsize=4)
def _load_feature_map(path: Path) -> FeatureMap:
    points: dict[str, tuple[int, ...]] = {}
    try:
        with path.open(newline="") as fh:
            for row in csv.DictReader(fh):
                cell = row["candide3_vertex_ahlberg"].strip()
                if cell and cell != "n/a":
                    points[row["fdp"].strip()] = tuple(int(v) for v in cell.split("/"))
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"cannot read the CANDIDE-3 feature-point table {path}: {exc}") from exc
    return FeatureMap(MappingProxyType(points))


def load_feature_map(path: str | Path | None = None) -> FeatureMap:
    """Load ``mpeg4_fdp_to_candide3.csv`` (default: from the data directory)."""
    p = Path(path) if path is not None else data_dir() / "candide3" / "mpeg4_fdp_to_candide3.csv"
    return _load_feature_map(p)


def _translational(fmap: FeatureMap) -> tuple[Fap, ...]:
    return tuple(
        f for f, info in FAP_INFO.items()
        if info.axis >= 0 and info.feature_point in fmap.points and f not in (27, 28)
    )


#: FAPs :func:`faps_from_model` computes: the translational FAPs whose feature point is a
#: CANDIDE-3 vertex (jaw, lips, eyelids, eyebrows, cheeks, nose) and head rotation 48-50.
MODEL_FAPS: tuple[Fap, ...] = tuple(
    Fap(i) for i in (*range(3, 23), *range(31, 43), 48, 49, 50, *range(51, 65))
)


def fapu_from_neutral(
    neutral_vertices: NDArray[np.float64], feature_map: FeatureMap | None = None
) -> FapUnits:
    """FAPU of a neutral CANDIDE-3 face.

    Parameters
    ----------
    neutral_vertices : ndarray of shape (113, 3), float64
        The neutral face ``s_bar + S sigma`` (model frame, before pose).
    feature_map : FeatureMap, optional
        Default: :func:`load_feature_map`.

    Returns
    -------
    FapUnits
    """
    fm = feature_map if feature_map is not None else load_feature_map()
    v = np.asarray(neutral_vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"neutral_vertices must have shape (N, 3), got {v.shape}")
    p = lambda name: fm.position(v, name)  # noqa: E731
    irisd = ((p("3.1") - p("3.3"))[1] + (p("3.2") - p("3.4"))[1]) / 2
    es = abs((p("3.5") - p("3.6"))[0])
    ens = (p("3.5")[1] + p("3.6")[1]) / 2 - p("9.15")[1]
    mns = (p("9.15") - p("2.2"))[1]
    mw = (p("8.3") - p("8.4"))[0]
    return FapUnits(irisd=irisd / 1024, es=es / 1024, ens=ens / 1024, mns=mns / 1024,
                    mw=mw / 1024)


def faps_from_model(
    neutral_vertices: NDArray[np.float64],
    animated_vertices: NDArray[np.float64],
    rx: float,
    ry: float,
    rz: float,
    fapu: FapUnits,
    *,
    faps: Iterable[Fap | int] = MODEL_FAPS,
    feature_map: FeatureMap | None = None,
) -> dict[Fap, int]:
    """FAP values of an animated CANDIDE-3 face.

    Parameters
    ----------
    neutral_vertices : ndarray of shape (113, 3), float64
        Neutral face ``s_bar + S sigma`` (model frame, before pose).
    animated_vertices : ndarray of shape (113, 3), float64
        Animated face ``s_bar + S sigma + A alpha`` (``TrackResult.vertices``).
    rx, ry, rz : float
        Head rotation, radians (``TrackResult.pose``).
    fapu : FapUnits
        From :func:`fapu_from_neutral` of the same neutral face.
    faps : iterable of Fap, optional
        The FAPs wanted (default :data:`MODEL_FAPS`).
    feature_map : FeatureMap, optional

    Returns
    -------
    dict of Fap to int
        Rounded FAP values in FAPU, in the order of ``faps``.
    """
    meter = FapMeter(neutral_vertices, fapu, feature_map=feature_map, faps=faps)
    values = meter.measure(animated_vertices, rx, ry, rz)
    return dict(zip(meter.plan.faps, values, strict=True))


class FapMeter:
    """:func:`faps_from_model` for one neutral face: what does not change per frame, once.

    A tracking session measures the same FAPs on the same neutral face, FAPU and feature
    map every frame (until its calibration changes); the meter gathers the neutral feature
    points and the units when it is made, so a frame costs a gather, a weighted sum and a
    rounding. The values are the same as :func:`faps_from_model`'s, bit for bit.

    Parameters
    ----------
    neutral_vertices, fapu, feature_map, faps
        As for :func:`faps_from_model`.
    """

    def __init__(
        self,
        neutral_vertices: NDArray[np.float64],
        fapu: FapUnits,
        *,
        feature_map: FeatureMap | None = None,
        faps: Iterable[Fap | int] = MODEL_FAPS,
    ) -> None:
        fm = feature_map if feature_map is not None else load_feature_map()
        n0 = np.asarray(neutral_vertices, dtype=np.float64)
        if n0.ndim != 2 or n0.shape[1] != 3:
            raise ValueError(f"vertex arrays must both be (N, 3), got {n0.shape}")
        plan = _fap_plan(fm, tuple(int(f) for f in faps))
        if plan.n_vertices > n0.shape[0]:
            raise ValueError(
                f"the feature points need {plan.n_vertices} vertices, got {n0.shape[0]}"
            )
        self.plan = plan
        self.keys = tuple(int(f) for f in plan.faps)
        self._shape = n0.shape
        self._neutral_points = n0[plan.vertex_idx, plan.axis_idx]
        self._unit = np.array([fapu.of(u) for u in plan.units]) if plan.units else np.zeros(0)
        self._au = fapu.au

    def measure(
        self, animated_vertices: NDArray[np.float64], rx: float, ry: float, rz: float
    ) -> list[int]:
        """Rounded FAP values (FAPU) of an animated face, in the order of :attr:`keys`.

        Raises
        ------
        ValueError
            The vertices are not of the neutral face's shape, or a value is not finite.
        """
        plan = self.plan
        n1 = np.asarray(animated_vertices, dtype=np.float64)
        if n1.shape != self._shape:
            raise ValueError(
                f"vertex arrays must both be (N, 3), got {self._shape} and {n1.shape}"
            )
        # displacement of every feature point along its FAP's axis: one gather, one weighted sum
        d = n1[plan.vertex_idx, plan.axis_idx] - self._neutral_points
        disp = (d * plan.weights).sum(axis=1)
        values = np.empty(len(plan.faps))
        values[plan.translational] = plan.signs * disp / self._unit
        values[plan.rotational] = np.array([rx, ry, rz])[plan.angle_idx] / self._au
        if not np.all(np.isfinite(values)):
            bad = plan.faps[int(np.flatnonzero(~np.isfinite(values))[0])]
            raise ValueError(f"FAP {int(bad)} is not finite; check the vertices")
        return np.rint(values).astype(np.int64).tolist()


@dataclass(frozen=True)
class _FapPlan:
    """Index arrays that measure a fixed list of FAPs on a fixed feature map at once."""

    faps: tuple[Fap, ...]
    translational: NDArray[np.intp]  # positions in ``faps`` of the translational FAPs
    rotational: NDArray[np.intp]  # positions of the head rotations
    angle_idx: NDArray[np.intp]  # 0/1/2 = rx/ry/rz for each rotational FAP
    vertex_idx: NDArray[np.intp]  # (T, W) vertices of each feature point, padded
    axis_idx: NDArray[np.intp]  # (T, W) the FAP's axis, broadcast
    weights: NDArray[np.float64]  # (T, W) 1 / (number of vertices), 0 on the padding
    signs: NDArray[np.float64]
    units: tuple[Fapu, ...]
    n_vertices: int


_PLANS: dict[tuple[int, tuple[int, ...]], tuple[FeatureMap, _FapPlan]] = {}


def _fap_plan(fm: FeatureMap, faps: tuple[int, ...]) -> _FapPlan:
    key = (id(fm), faps)
    hit = _PLANS.get(key)
    if hit is not None and hit[0] is fm:
        return hit[1]
    members = tuple(Fap(f) for f in faps)
    trans, rot, ang, vidx, axes, signs, units = [], [], [], [], [], [], []
    for pos, f in enumerate(members):
        info = FAP_INFO[f]
        if f in _ROTATION_FAPS:
            rot.append(pos)
            ang.append(_ROTATION_FAPS.index(f))  # 0/1/2 = rx/ry/rz
        elif info.axis >= 0 and info.feature_point in fm.points:
            trans.append(pos)
            vidx.append(list(fm.points[info.feature_point]))
            axes.append(info.axis)
            signs.append(info.sign)
            assert info.fapu is not None
            units.append(info.fapu)
        else:
            raise ValueError(f"FAP {int(f)} ({info.name}) cannot be measured on CANDIDE-3")
    width = max((len(v) for v in vidx), default=1)
    vi = np.array([v + v[:1] * (width - len(v)) for v in vidx], dtype=np.intp).reshape(-1, width)
    wt = np.array([[1 / len(v)] * len(v) + [0.0] * (width - len(v)) for v in vidx])
    plan = _FapPlan(
        faps=members,
        translational=np.array(trans, dtype=np.intp),
        rotational=np.array(rot, dtype=np.intp),
        angle_idx=np.array(ang, dtype=np.intp),
        vertex_idx=vi,
        axis_idx=np.repeat(np.array(axes, dtype=np.intp)[:, None], width, axis=1),
        weights=wt.reshape(-1, width),
        signs=np.array(signs, dtype=np.float64),
        units=tuple(units),
        n_vertices=int(vi.max()) + 1 if vi.size else 0,
    )
    if len(_PLANS) > 64:
        _PLANS.clear()
    _PLANS[key] = (fm, plan)
    return plan


def faps_from_track_record(
    record: Mapping[str, object],
    wireframe: Wireframe,
    fapu: FapUnits | None = None,
    *,
    faps: Iterable[Fap | int] = MODEL_FAPS,
    feature_map: FeatureMap | None = None,
) -> dict[Fap, int]:
    """FAPs of one line of the tracker's JSON-lines output.

    Parameters
    ----------
    record : mapping
        ``TrackResult.to_json()``: ``pose`` (``rx``, ``ry``, ``rz``), ``action_units``
        (names of ``service.core.types.AU_NAMES``) and, when present, ``shape_units``
        (14 values; otherwise the mean shape is the neutral face).
    wireframe : Wireframe
    fapu : FapUnits, optional
        Default: measured on the neutral face of the record.
    faps : iterable of Fap, optional
    feature_map : FeatureMap, optional

    Returns
    -------
    dict of Fap to int
    """
    fm = feature_map if feature_map is not None else load_feature_map()
    pose = record.get("pose", {})
    aus = record.get("action_units", {})
    if not isinstance(pose, Mapping) or not isinstance(aus, Mapping):
        raise ValueError("a track record needs 'pose' and 'action_units' objects")
    alpha = np.array([float(aus.get(name, 0.0)) for name in AU_NAMES])  # type: ignore[arg-type]
    neutral = wireframe.vertices
    sigma = record.get("shape_units")
    if isinstance(sigma, Sequence) and len(sigma) == len(wireframe.shape_units):
        neutral = neutral + wireframe.shape_basis() @ np.asarray(sigma, dtype=np.float64)
    animated = neutral + wireframe.animation_basis() @ alpha
    fu = fapu if fapu is not None else fapu_from_neutral(neutral, fm)
    rx, ry, rz = (float(pose.get(k, 0.0)) for k in ("rx", "ry", "rz"))  # type: ignore[arg-type]
    return faps_from_model(neutral, animated, rx, ry, rz, fu, faps=faps, feature_map=fm)
