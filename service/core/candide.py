"""CANDIDE-3 wireframe: ``.wfm`` loader and the parameterised geometry.

The geometry follows Ahlberg (2001, 2002)::

    g(sigma, alpha) = s_bar + S sigma + A alpha                   (model frame, y up)
    x_img = scale * (R g)_x + tx,   y_img = -scale * (R g)_y + ty  (weak perspective)

with ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``. CANDIDE-3 is y-up with +x on the subject's *left*
and +z towards the camera, so a frontal face at identity rotation appears upright and
unmirrored in the image.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ActionUnit",
    "Unit",
    "WfmError",
    "Wireframe",
    "load_wfm",
    "parse_wfm",
    "rotation_matrix",
]


class WfmError(ValueError):
    """A ``.wfm`` file could not be parsed; the message names the line."""


class ActionUnit(IntEnum):
    """The tracked action units, in parameter order (index into ``TRACKED_AU_ROWS``)."""

    UPPER_LIP_RAISER = 0
    JAW_DROP = 1
    LIP_STRETCHER = 2
    BROW_LOWERER = 3
    LIP_CORNER_DEPRESSOR = 4
    OUTER_BROW_RAISER = 5
    EYES_CLOSED = 6


#: Row in the file's ANIMATION UNITS LIST of each tracked action unit (AUV0, AUV11, AUV2,
#: AUV3, AUV14, AUV5, AUV6).
TRACKED_AU_ROWS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)


@dataclass(frozen=True)
class Unit:
    """One animation or shape unit of the wireframe.

    Attributes
    ----------
    name : str
        The unit's comment text, e.g. ``"AUV11 Jaw drop (AU26/27)"`` or ``"Eyes, width"``.
    indices : ndarray of shape (K,), int64
        Vertices the unit moves, in file order.
    displacements : ndarray of shape (K, 3), float64
        Displacement of each listed vertex per unit of the parameter.
    fap : int or None
        MPEG-4 FAP number when the unit is a FAP unit (``# FAPnn ...``).
    fapu : str or None
        The FAPU comment line that follows a FAP unit's name (e.g. ``"MNS"``), if any.
    """

    name: str
    indices: NDArray[np.int64]
    displacements: NDArray[np.float64]
    fap: int | None = None
    fapu: str | None = None

    def dense(self, n_vertices: int) -> NDArray[np.float64]:
        """Return the unit as a dense ``(n_vertices, 3)`` displacement field."""
        out = np.zeros((n_vertices, 3))
        np.add.at(out, self.indices, self.displacements)
        return out


@dataclass(frozen=True)
class Wireframe:
    """A parsed CANDIDE-3 model.

    Attributes
    ----------
    vertices : ndarray of shape (N, 3), float64
        Neutral vertex positions ``s_bar``.
    faces : ndarray of shape (F, 3), int64
        Triangles as vertex indices.
    animation_units, shape_units : tuple of Unit
        Units in file order.
    animation_params, shape_params : dict of int to float
        The file's parameter sections (``index -> value``).
    texture : tuple
        ``(coords (V, 3) float64 as (vertex, u, v), filename or None)``.
    global_rotation, global_scale, global_translation : ndarray of shape (3,)
        The GLOBAL MOTION section.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    animation_units: tuple[Unit, ...]
    shape_units: tuple[Unit, ...]
    animation_params: dict[int, float] = field(default_factory=dict)
    shape_params: dict[int, float] = field(default_factory=dict)
    texture: tuple[NDArray[np.float64], str | None] = (np.zeros((0, 3)), None)
    global_rotation: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    global_scale: NDArray[np.float64] = field(default_factory=lambda: np.ones(3))
    global_translation: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    @property
    def n_vertices(self) -> int:
        """Number of vertices ``N``."""
        return int(self.vertices.shape[0])

    def shape_basis(self) -> NDArray[np.float64]:
        """Dense shape-unit basis ``S``, shape ``(N, 3, n_shape_units)``."""
        return np.stack([u.dense(self.n_vertices) for u in self.shape_units], axis=-1)

    def animation_basis(self, rows: tuple[int, ...] = TRACKED_AU_ROWS) -> NDArray[np.float64]:
        """Dense basis of the given animation units, shape ``(N, 3, len(rows))``."""
        return np.stack([self.animation_units[r].dense(self.n_vertices) for r in rows], axis=-1)

    def fap_units(self) -> dict[int, Unit]:
        """Animation units that implement an MPEG-4 FAP, keyed by FAP number."""
        return {u.fap: u for u in self.animation_units if u.fap is not None}


_SECTION_RE = re.compile(r"^#\s*([A-Z][A-Z ]+[A-Z]:|END OF FILE)\s*$")
_FAP_RE = re.compile(r"^FAP\s*(\d+)\b")


def _is_number_line(s: str) -> bool:
    return bool(s) and not s.startswith("#")


class _Lines:
    """Cursor over the file's lines, keeping 1-based numbers for error messages."""

    def __init__(self, text: str) -> None:
        self.lines = text.splitlines()
        self.i = 0

    def peek(self) -> str | None:
        while self.i < len(self.lines) and not self.lines[self.i].strip():
            self.i += 1
        return self.lines[self.i].strip() if self.i < len(self.lines) else None

    def next(self) -> tuple[int, str]:
        s = self.peek()
        if s is None:
            raise WfmError("unexpected end of file")
        self.i += 1
        return self.i, s

    def expect_int(self, what: str) -> int:
        no, s = self.next()
        try:
            value = int(s.split()[0])
        except ValueError:
            raise WfmError(f"line {no}: expected {what} (an integer), got {s!r}") from None
        if value < 0:
            raise WfmError(f"line {no}: {what} must not be negative, got {value}")
        return value

    def expect_floats(self, n: int, what: str) -> tuple[int, list[float]]:
        no, s = self.next()
        parts = s.split()
        if s.startswith("#") or len(parts) < n:
            raise WfmError(f"line {no}: expected {what} ({n} numbers), got {s!r}")
        try:
            return no, [float(v) for v in parts[:n]]
        except ValueError:
            raise WfmError(f"line {no}: expected {what} ({n} numbers), got {s!r}") from None


def _read_units(cur: _Lines, n_units: int, n_vertices: int, section: str) -> tuple[Unit, ...]:
    units = []
    for k in range(n_units):
        comments: list[str] = []
        while (s := cur.peek()) is not None and s.startswith("#"):
            if _SECTION_RE.match(s):
                raise WfmError(
                    f"line {cur.i + 1}: {section} declares {n_units} units but only {k} found"
                )
            comments.append(s.lstrip("#").strip())
            cur.next()
        if not comments:
            no = cur.i + 1
            raise WfmError(f"line {no}: {section} unit {k} has no name comment")
        name = comments[0]
        fap_m = _FAP_RE.match(name)
        fap = int(fap_m.group(1)) if fap_m else None
        fapu = comments[1] if fap is not None and len(comments) > 1 else None
        count = cur.expect_int(f"vertex count of unit {name!r}")
        idx = np.empty(count, dtype=np.int64)
        disp = np.empty((count, 3))
        for j in range(count):
            no, vals = cur.expect_floats(4, f"'vertex dx dy dz' of unit {name!r}")
            v = vals[0]
            if v != int(v) or not 0 <= int(v) < n_vertices:
                raise WfmError(f"line {no}: vertex index {v} out of range 0..{n_vertices - 1}")
            idx[j] = int(v)
            disp[j] = vals[1:]
        idx.setflags(write=False)
        disp.setflags(write=False)
        units.append(Unit(name=name, indices=idx, displacements=disp, fap=fap, fapu=fapu))
    return tuple(units)


def _read_params(cur: _Lines, n: int, what: str) -> dict[int, float]:
    out: dict[int, float] = {}
    for _ in range(n):
        no, vals = cur.expect_floats(2, f"'index value' in {what}")
        out[int(vals[0])] = vals[1]
    return out


def parse_wfm(text: str) -> Wireframe:
    """Parse the text of a CANDIDE ``.wfm`` file.

    Parameters
    ----------
    text : str
        File contents (comment lines may hold any characters).

    Returns
    -------
    Wireframe

    Raises
    ------
    WfmError
        When a section is missing, a count does not match, a number is malformed or an
        index is out of range. The message names the line.
    """
    cur = _Lines(text)
    sections: dict[str, object] = {}
    vertices: NDArray[np.float64] | None = None
    while (s := cur.peek()) is not None:
        m = _SECTION_RE.match(s)
        cur.next()
        if not m:
            if not s.startswith("#"):
                raise WfmError(f"line {cur.i}: data outside any section: {s!r}")
            continue
        name = m.group(1).rstrip(":").strip()
        if name == "END OF FILE":
            break
        if name in sections:
            raise WfmError(f"line {cur.i}: section {name} appears twice")
        if name == "VERTEX LIST":
            n = cur.expect_int("vertex count")
            vertices = np.array([cur.expect_floats(3, "vertex 'x y z'")[1] for _ in range(n)])
            vertices = vertices.reshape(n, 3)
            sections[name] = vertices
        elif name == "FACE LIST":
            if vertices is None:
                raise WfmError(f"line {cur.i}: FACE LIST before VERTEX LIST")
            n = cur.expect_int("face count")
            faces = np.empty((n, 3), dtype=np.int64)
            for j in range(n):
                no, vals = cur.expect_floats(3, "face 'v0 v1 v2'")
                if any(v != int(v) or not 0 <= v < len(vertices) for v in vals):
                    raise WfmError(f"line {no}: face {vals} refers to a vertex out of range")
                faces[j] = [int(v) for v in vals]
            sections[name] = faces
        elif name in ("ANIMATION UNITS LIST", "SHAPE UNITS LIST"):
            if vertices is None:
                raise WfmError(f"line {cur.i}: {name} before VERTEX LIST")
            n = cur.expect_int("unit count")
            sections[name] = _read_units(cur, n, len(vertices), name)
        elif name in ("ANIMATION PARAMETERS", "SHAPE PARAMETERS"):
            sections[name] = _read_params(cur, cur.expect_int("parameter count"), name)
        elif name == "TEXTURE":
            n = cur.expect_int("texture coordinate count")
            coords = np.array([cur.expect_floats(3, "'vertex u v'")[1] for _ in range(n)])
            tex_file = cur.next()[1] if n > 0 else None
            sections[name] = (coords.reshape(n, 3), tex_file)
        elif name == "GLOBAL MOTION":
            rot = np.array(cur.expect_floats(3, "global rotation")[1])
            scl = np.array(cur.expect_floats(3, "global scale")[1])
            trn = np.array(cur.expect_floats(3, "global translation")[1])
            sections[name] = (rot, scl, trn)
        # other titled comment blocks (e.g. "FAPs not implemented:") are not sections
    for required in ("VERTEX LIST", "FACE LIST", "ANIMATION UNITS LIST", "SHAPE UNITS LIST"):
        if required not in sections:
            raise WfmError(f"missing section '# {required}:'")
    verts = np.asarray(sections["VERTEX LIST"], dtype=np.float64)
    faces_arr = np.asarray(sections["FACE LIST"], dtype=np.int64)
    for a in (verts, faces_arr):
        a.setflags(write=False)
    kwargs: dict[str, object] = {}
    if "GLOBAL MOTION" in sections:
        rot, scl, trn = sections["GLOBAL MOTION"]  # type: ignore[misc]
        kwargs.update(global_rotation=rot, global_scale=scl, global_translation=trn)
    if "TEXTURE" in sections:
        kwargs["texture"] = sections["TEXTURE"]
    return Wireframe(
        vertices=verts,
        faces=faces_arr,
        animation_units=sections["ANIMATION UNITS LIST"],  # type: ignore[arg-type]
        shape_units=sections["SHAPE UNITS LIST"],  # type: ignore[arg-type]
        animation_params=sections.get("ANIMATION PARAMETERS", {}),  # type: ignore[arg-type]
        shape_params=sections.get("SHAPE PARAMETERS", {}),  # type: ignore[arg-type]
        **kwargs,  # type: ignore[arg-type]
    )


def load_wfm(path: str | Path) -> Wireframe:
    """Load a ``.wfm`` file (UTF-8, undecodable comment bytes replaced)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise WfmError(f"cannot read CANDIDE model {path}: {exc.strerror}") from exc
    try:
        return parse_wfm(text)
    except WfmError as exc:
        raise WfmError(f"{path}: {exc}") from None


def rotation_matrix(rx: float, ry: float, rz: float) -> NDArray[np.float64]:
    """Rotation ``Rz(rz) @ Ry(ry) @ Rx(rx)``, angles in radians, shape ``(3, 3)``.

    ``rx`` is pitch (positive: chin towards the camera... i.e. head tilts down in the
    image), ``ry`` yaw, ``rz`` roll (positive: counter-clockwise in the model frame, which
    is clockwise-looking in the y-down image).
    """
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    # Rz @ Ry @ Rx written out
    return np.array([
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ])
