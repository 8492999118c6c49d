"""ASCII ``.fap`` files (Xface / Greta format) and JSON-lines FAP files.

``.fap`` layout (``docs/mpeg4_fba.md`` section 7)::

    # comments
    2.1 <name> <frame_rate> <n_frames>
    <68 mask values 0/1, FAP 1..68>          ┐ once per frame
    <frame_no> <values of the masked FAPs>   ┘

FAP 1 (viseme) takes 4 values: select1 select2 blend viseme_def. FAP 2 (expression) takes
6: select1 intensity1 select2 intensity2 init_face expression_def. Other values are FAPU
integers. Lines end with a space, as the reference writers do.

JSON lines: one object per frame,
``{"index": 0, "pts_ms": 0, "faps": {"3": 120, ...}, "viseme": [s1, s2, blend, def] | null,
"expression": [s1, i1, s2, i2, init, def] | null}``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from .faps import N_FAPS, Fap
from .fba import Expression, FbaFrame, Viseme

__all__ = [
    "FapFileError",
    "FapFrame",
    "FapSequence",
    "format_fap",
    "frame_from_json",
    "parse_fap",
    "read_fap",
    "read_jsonl",
    "write_fap",
    "write_jsonl",
]


class FapFileError(ValueError):
    """A ``.fap`` or JSON-lines file could not be parsed; the message names the line."""


@dataclass(frozen=True)
class FapFrame:
    """One frame of FAP values.

    Attributes
    ----------
    index : int
        Frame number.
    faps : dict of Fap to int
        Low-level FAPs 3..68 present in the frame, in FAPU.
    viseme : Viseme or None
    expression : Expression or None
    pts_ms : int or None
        Presentation time when known.
    """

    index: int
    faps: dict[Fap, int] = field(default_factory=dict)
    viseme: Viseme | None = None
    expression: Expression | None = None
    pts_ms: int | None = None

    @classmethod
    def from_fba(cls, frame: FbaFrame) -> FapFrame:
        """Take the values of a decoded FBA frame (left/right interpolation applied)."""
        return cls(frame.index, frame.interpolated(), frame.viseme, frame.expression,
                   frame.pts_ms)


@dataclass(frozen=True)
class FapSequence:
    """A FAP file: a name, a frame rate and frames."""

    frames: tuple[FapFrame, ...]
    frame_rate: float = 25.0
    name: str = "facetrack"
    version: str = "2.1"


def _num(v: float) -> str:
    return str(int(v)) if float(v) == int(v) else repr(float(v))


def format_fap(seq: FapSequence) -> str:
    """Format a sequence as ``.fap`` text."""
    name = seq.name.replace(" ", "_") or "facetrack"
    lines = [f"{seq.version} {name} {_num(seq.frame_rate)} {len(seq.frames)}"]
    for k, fr in enumerate(seq.frames):
        mask = [0] * N_FAPS
        values: list[int] = []
        if fr.viseme is not None:
            mask[0] = 1
            v = fr.viseme
            values += [v.select1, v.select2, v.blend, v.defbit]
        if fr.expression is not None:
            mask[1] = 1
            e = fr.expression
            values += [e.select1, e.intensity1, e.select2, e.intensity2, e.init_face, e.defbit]
        for f in sorted(fr.faps):
            mask[int(f) - 1] = 1
            values.append(int(fr.faps[f]))
        lines.append(" ".join(str(m) for m in mask) + " ")
        lines.append(" ".join(str(x) for x in [k, *values]) + " ")
    return "\n".join(lines) + "\n"


def parse_fap(text: str) -> FapSequence:
    """Parse ``.fap`` text.

    Raises
    ------
    FapFileError
        On a malformed header, mask or values line (the message names the line).
    """
    rows = [(no, line.split()) for no, line in enumerate(text.splitlines(), start=1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise FapFileError("empty .fap file (no header line)")
    no, head = rows[0]
    if len(head) < 4:
        raise FapFileError(f"line {no}: header must be 'version name frame_rate n_frames', "
                           f"got {' '.join(head)!r}")
    try:
        version, name, rate, n_frames = head[0], head[1], float(head[2]), int(float(head[3]))
    except ValueError:
        raise FapFileError(f"line {no}: bad number in header {' '.join(head)!r}") from None
    body = rows[1:]
    if len(body) % 2:
        raise FapFileError(f"line {body[-1][0]}: mask line without a values line")
    frames = []
    for k in range(0, len(body), 2):
        (mno, mtok), (vno, vtok) = body[k], body[k + 1]
        if len(mtok) != N_FAPS or any(t not in ("0", "1") for t in mtok):
            raise FapFileError(f"line {mno}: a mask line must have {N_FAPS} values 0/1, "
                               f"got {len(mtok)}")
        mask = [t == "1" for t in mtok]
        try:
            vals = [int(round(float(t))) for t in vtok]
        except ValueError:
            raise FapFileError(f"line {vno}: values must be numbers") from None
        need = 1 + 4 * mask[0] + 6 * mask[1] + sum(mask[2:])
        if len(vals) != need:
            raise FapFileError(f"line {vno}: the mask asks for {need} numbers "
                               f"(frame number first), got {len(vals)}")
        index, pos = vals[0], 1
        vis = expr = None
        if mask[0]:
            vis = Viseme(*vals[pos : pos + 4])
            pos += 4
        if mask[1]:
            expr = Expression(*vals[pos : pos + 6])
            pos += 6
        faps = {}
        for i in range(2, N_FAPS):
            if mask[i]:
                faps[Fap(i + 1)] = vals[pos]
                pos += 1
        frames.append(FapFrame(index, faps, vis, expr))
    del n_frames  # readers differ on it; the frames present are what counts
    return FapSequence(tuple(frames), rate, name, version)


def read_fap(path: str | Path) -> FapSequence:
    """Read a ``.fap`` file."""
    path = Path(path)
    try:
        return parse_fap(path.read_text(encoding="utf-8", errors="replace"))
    except FapFileError as exc:
        raise FapFileError(f"{path}: {exc}") from None


def write_fap(path: str | Path, seq: FapSequence) -> None:
    """Write a ``.fap`` file."""
    Path(path).write_text(format_fap(seq), encoding="ascii")


def _frame_json(fr: FapFrame) -> dict[str, object]:
    v, e = fr.viseme, fr.expression
    return {
        "index": fr.index,
        "pts_ms": fr.pts_ms,
        "faps": {str(int(f)): int(x) for f, x in sorted(fr.faps.items())},
        "viseme": None if v is None else [v.select1, v.select2, v.blend, v.defbit],
        "expression": None if e is None else [e.select1, e.intensity1, e.select2,
                                              e.intensity2, e.init_face, e.defbit],
    }


def write_jsonl(path: str | Path, frames: Iterable[FapFrame]) -> None:
    """Write frames as JSON lines."""
    with Path(path).open("w", encoding="utf-8") as fh:
        for fr in frames:
            fh.write(json.dumps(_frame_json(fr), separators=(",", ":")) + "\n")


def frame_from_json(obj: Mapping[str, object], index: int) -> FapFrame:
    """Build a frame from one JSON object (see the module docstring)."""
    raw = obj.get("faps", {})
    if not isinstance(raw, Mapping):
        raise FapFileError("'faps' must be an object of FAP number to value")
    faps = {Fap(int(k)): int(v) for k, v in raw.items()}
    vis, expr = obj.get("viseme"), obj.get("expression")
    pts = obj.get("pts_ms")
    idx = obj.get("index", index)
    return FapFrame(
        int(idx) if isinstance(idx, int | float | str) else index,
        faps,
        Viseme(*(int(x) for x in vis)) if isinstance(vis, list) else None,
        Expression(*(int(x) for x in expr)) if isinstance(expr, list) else None,
        int(pts) if isinstance(pts, int | float) else None,
    )


def read_jsonl(path: str | Path) -> list[FapFrame]:
    """Read JSON-lines FAP frames."""
    path = Path(path)
    frames: list[FapFrame] = []
    with path.open(encoding="utf-8") as fh:
        for no, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
                if not isinstance(obj, dict):
                    raise FapFileError("a line must hold a JSON object")
                frames.append(frame_from_json(obj, len(frames)))
            except (ValueError, TypeError) as exc:
                raise FapFileError(f"{path}: line {no}: {exc}") from None
    return frames
