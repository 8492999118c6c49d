"""Play FAPs on the neutral CANDIDE-3 model and render the animated mesh.

The ``.wfm`` file implements FAPs 3-42 and 51-64 as animation units (``Wireframe.fap_units``).
Amplitude of a unit = FAP value x FAPU, with the standard FAPU of the FAP (``faps.FAP_INFO``,
not the file's FAPU comment: FAP 15 is MW, the file says MNS). A unit whose motion of its own
feature point has the opposite sign of the standard's positive direction is flipped (FAP 18
depress_chin: the file moves vertex 9 down, the standard's positive motion is up). Head
pitch/yaw/roll (48-50) become the model rotation.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from ..core.candide import Wireframe
from ..core.face import project_points
from .faps import FAP_INFO, Fap
from .fapu import FapUnits, FeatureMap, fapu_from_neutral, load_feature_map
from .fba import FapValues

__all__ = ["FapPlayer", "feature_error", "render_mesh", "side_by_side", "write_frames"]


class FapPlayer:
    """Apply FAPs to a neutral CANDIDE-3 face.

    Parameters
    ----------
    wireframe : Wireframe
        The CANDIDE-3 model (its FAP units and faces).
    neutral_vertices : ndarray of shape (N, 3), float64, optional
        Neutral face ``s_bar + S sigma``; default the model's ``s_bar``.
    fapu : FapUnits, optional
        Default: measured on ``neutral_vertices``.
    feature_map : FeatureMap, optional

    Attributes
    ----------
    flipped : tuple of Fap
        FAP units whose sign was corrected to the standard.
    """

    def __init__(
        self,
        wireframe: Wireframe,
        neutral_vertices: NDArray[np.float64] | None = None,
        fapu: FapUnits | None = None,
        feature_map: FeatureMap | None = None,
    ) -> None:
        fm = feature_map if feature_map is not None else load_feature_map()
        neutral = wireframe.vertices if neutral_vertices is None else neutral_vertices
        self.wireframe = wireframe
        self.neutral = np.array(neutral, dtype=np.float64)
        self.neutral.setflags(write=False)
        self.fapu = fapu if fapu is not None else fapu_from_neutral(self.neutral, fm)
        n = wireframe.n_vertices
        units: dict[Fap, NDArray[np.float64]] = {}
        flipped = []
        for number, unit in sorted(wireframe.fap_units().items()):
            f = Fap(number)
            info = FAP_INFO[f]
            dense = unit.dense(n)
            if info.axis >= 0 and info.feature_point in fm.points:
                own = dense[list(fm.points[info.feature_point]), info.axis].mean()
                if own * info.sign < 0:
                    dense = -dense
                    flipped.append(f)
            dense *= self.fapu.of_fap(f)  # displacement per FAP unit value
            dense.setflags(write=False)
            units[f] = dense
        self._units = units
        self.flipped = tuple(flipped)

    @property
    def supported(self) -> tuple[Fap, ...]:
        """FAPs the model can play (its FAP units and head rotation)."""
        return (*self._units, Fap.HEAD_PITCH, Fap.HEAD_YAW, Fap.HEAD_ROLL)

    def animate(self, faps: FapValues) -> NDArray[np.float64]:
        """Animated vertices ``(N, 3)`` in the model frame (before head rotation).

        FAPs the model does not implement (tongue, ears, visemes...) are ignored.
        """
        out = self.neutral.copy()
        for key, value in faps.items():
            unit = self._units.get(Fap(int(key)))
            if unit is not None and value:
                out += value * unit
        return out

    def rotation(self, faps: FapValues) -> tuple[float, float, float]:
        """Head rotation ``(rx, ry, rz)`` in radians from FAPs 48-50 (0 when absent)."""
        get = {int(k): v for k, v in faps.items()}.get
        au = self.fapu.au
        return (get(48, 0) * au, get(49, 0) * au, get(50, 0) * au)

    def render(
        self, faps: FapValues, size: tuple[int, int] = (480, 480),
        *, background: NDArray[np.uint8] | None = None,
    ) -> NDArray[np.uint8]:
        """Render the animated, rotated mesh as a BGR image ``(H, W, 3)`` uint8."""
        return render_mesh(self.animate(faps), self.wireframe.faces, self.rotation(faps),
                           size=size, background=background)


def render_mesh(
    vertices: NDArray[np.float64],
    faces: NDArray[np.int64],
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    size: tuple[int, int] = (480, 480),
    scale: float | None = None,
    center: tuple[float, float] | None = None,
    background: NDArray[np.uint8] | None = None,
    color: tuple[int, int, int] = (80, 230, 80),
) -> NDArray[np.uint8]:
    """Draw a wireframe.

    Parameters
    ----------
    vertices : ndarray of shape (N, 3), float64
        Model-frame vertices.
    faces : ndarray of shape (F, 3), int64
    rotation : tuple of float
        ``(rx, ry, rz)`` radians.
    size : tuple of int
        ``(width, height)`` of the image when no background is given.
    scale : float, optional
        Pixels per model unit (default: the face fills ~80 % of the height).
    center : tuple of float, optional
        Image position of the model origin (default: the image centre).
    background : ndarray of shape (H, W, 3), uint8, optional
        Image to draw on (copied).
    color : tuple of int
        BGR line colour.

    Returns
    -------
    image : ndarray of shape (H, W, 3), uint8
    """
    img: NDArray[np.uint8]
    if background is not None:
        img = np.array(background, dtype=np.uint8, copy=True)
        if img.ndim == 2:
            img = np.asarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    else:
        img = np.full((size[1], size[0], 3), 24, dtype=np.uint8)
    h, w = img.shape[:2]
    s = scale if scale is not None else 0.4 * h
    cx, cy = center if center is not None else (w / 2, h / 2)
    pose = np.array([*rotation, cx, cy, s], dtype=np.float64)
    pts = project_points(np.asarray(vertices, dtype=np.float64), pose)  # the tracker's projection
    tri = np.round(pts[np.asarray(faces)] * 16).astype(np.int32)  # 4 fractional bits
    cv2.polylines(img, list(tri), True, color, 1, cv2.LINE_AA, shift=4)
    return img


def side_by_side(left: NDArray[np.uint8], right: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Two BGR images next to each other, the right one resized to the left one's height."""
    if left.ndim == 2:
        left = np.asarray(cv2.cvtColor(left, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    if right.ndim == 2:
        right = np.asarray(cv2.cvtColor(right, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    h = left.shape[0]
    if right.shape[0] != h:
        w = max(1, round(right.shape[1] * h / right.shape[0]))
        right = np.asarray(cv2.resize(right, (w, h), interpolation=cv2.INTER_AREA),
                           dtype=np.uint8)
    return np.hstack([left, right])


def write_frames(
    images: Iterable[NDArray[np.uint8]], out: str | Path, fps: float = 25.0
) -> int:
    """Write BGR images to an ``.mp4``/``.avi`` video or, otherwise, PNGs in a directory.

    Returns
    -------
    int
        Number of frames written.
    """
    out = Path(out)
    n = 0
    if out.suffix.lower() in (".mp4", ".avi", ".mkv"):
        writer: cv2.VideoWriter | None = None
        try:
            for img in images:
                if writer is None:
                    code = "mp4v" if out.suffix.lower() == ".mp4" else "MJPG"
                    fourcc = cv2.VideoWriter_fourcc(*code)  # type: ignore[attr-defined]
                    writer = cv2.VideoWriter(str(out), fourcc, fps, (img.shape[1], img.shape[0]))
                    if not writer.isOpened():
                        raise OSError(f"cannot open video writer for {out}")
                writer.write(img)
                n += 1
        finally:
            if writer is not None:
                writer.release()
        return n
    out.mkdir(parents=True, exist_ok=True)
    for img in images:
        path = out / f"frame_{n:05d}.png"
        if not cv2.imwrite(str(path), img):
            raise OSError(f"cannot write {path}")
        n += 1
    return n


def feature_error(
    player_vertices: NDArray[np.float64],
    target_vertices: NDArray[np.float64],
    faps: Sequence[Fap | int],
    feature_map: FeatureMap | None = None,
) -> NDArray[np.float64]:
    """Per feature point error of the FAP-driven coordinates.

    For each feature point moved by a translational FAP in ``faps``, the Euclidean error
    over the axes those FAPs drive.

    Returns
    -------
    errors : ndarray of shape (K,), float64
        Model units, one per feature point.
    """
    fm = feature_map if feature_map is not None else load_feature_map()
    axes: dict[str, set[int]] = {}
    for key in faps:
        info = FAP_INFO[Fap(int(key))]
        if info.axis >= 0 and info.feature_point in fm.points:
            axes.setdefault(info.feature_point, set()).add(info.axis)
    errs = []
    for point, ax in axes.items():
        d = fm.position(player_vertices, point) - fm.position(target_vertices, point)
        errs.append(float(np.linalg.norm(d[sorted(ax)])))
    return np.array(errs)
