"""MPEG-4 FBA (face and body animation) bitstream: predictive-mode encoder and decoder.

The syntax follows ``docs/mpeg4_fba.md`` (the ISO/IEC 14496-2 reference-software lineage):

- stream: ``00 00 01 BA``, then ``fba_object_plane()`` frames back to back (not byte aligned,
  each optionally preceded by stuffing and the plane start code ``00 00 01 BB``), then
  stuffing and the end code ``00 00 01 B1``;
- plane header: ``is_intra``, ``fba_object_mask``, frame rate and time code (intra FAP
  frames), ``skip_frames``;
- intra FAP data: ``fap_quant``, 10 group masks, gender, coding type, the four new min/max
  tables, then the arithmetic-coded segments (viseme, expression, low-level FAPs);
- inter FAP data: the segments only, coded as differences with adaptive models.

The decoder follows the decoder-side rules bit for bit (16-bit look-ahead through the 22-zero
stuffing filter, 14-bit rewind after each segment, optional plane start codes, the default
min/max tables and their quirks) and parses and skips BAP data. The encoder writes only what
that decoder reads back exactly, and checks every frame for the look-ahead/stuffing edge case
of section 5 before it emits it.

Values are integers in FAPU (``fapu.py``); visemes and expressions are :class:`Viseme` and
:class:`Expression`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .arith import AdaptiveModel, ArithDecoder, ArithEncoder, BitReader, StreamError
from .faps import FAP_GROUPS, FAP_INFO, LR_PAIRS, N_FAPS, Fap, partner

__all__ = [
    "FBA_OBJECT_START_CODE",
    "FBA_OBJECT_PLANE_START_CODE",
    "FBA_OBJECT_END_CODE",
    "DEFAULT_MASK",
    "SYMMETRIC_MASK",
    "EncoderOptions",
    "Expression",
    "FbaDecoder",
    "FbaEncoder",
    "FbaError",
    "FapValues",
    "FbaFrame",
    "Viseme",
    "decode",
    "decode_partial",
    "format_frame",
    "format_frames",
]

FBA_OBJECT_START_CODE = 0x000001BA
FBA_OBJECT_PLANE_START_CODE = 0x000001BB
FBA_OBJECT_END_CODE = 0x000001B1
_OLD_START_CODE = 0x00000101  # legacy draft codes, accepted when decoding only
_OLD_PLANE_START_CODE = 0x00000103

RANGE_DELTA = 60
_DEFAULT_FRAME_RATE = 25.0
_FAP_MASK = 1
_BAP_MASK = 2

#: Quantiser step QP per FAP, index 0..67 (FAP 1..68; entries 0-1 unused).
_QP: tuple[int, ...] = tuple(FAP_INFO[Fap(i + 1)].quant_step for i in range(N_FAPS))
#: First 0-based FAP index of each group, plus the end (68).
_GROUP_START: tuple[int, ...] = tuple(first - 1 for first, _ in FAP_GROUPS) + (N_FAPS,)

# Default intra / inter range tables of the reference decoder, as 5-bit new_max values
# (range = value * 60 / fap_quant), FAP 3..68 (standard data; a test checks them against
# mpeg4/fba_fap_coding_tables.csv).
_DEFAULT_I_V: tuple[int, ...] = (
    18, 10, 31, 10, 10, 10, 10, 31, 31, 10, 10, 10, 18, 18, 18, 7,
    18, 18, 10, 10, 20, 20, 15, 15, 10, 10, 7, 7,
    15, 15, 15, 15, 15, 15, 15, 15,
    15, 15, 10, 10,
    18, 18, 18, 18, 18,
    31, 31, 31,
    10, 31, 10, 10, 10, 10, 31, 31, 10, 10,
    9, 9, 12, 15,
    15, 15, 15, 15,
)  # fmt: skip
_DEFAULT_P_V: tuple[int, ...] = (
    6, 3, 10, 3, 3, 3, 3, 10, 10, 3, 3, 3, 6, 6, 6, 3,
    10, 10, 4, 4, 7, 7, 5, 5, 3, 3, 2, 2,
    6, 6, 6, 6, 6, 6, 5, 5,
    5, 5, 3, 3,
    7, 7, 7, 7, 7,
    10, 10, 10,
    3, 10, 3, 3, 3, 3, 10, 10, 3, 3,
    2, 2, 3, 3,
    4, 4, 5, 5,
)  # fmt: skip

# Viseme (0-2) and expression (3-6) parameters: select1, select2, blend, select1,
# intensity1, select2, intensity2. Ranges before fap_quant scaling.
_VE_MAX: tuple[int, ...] = (14, 14, 63, 6, 63, 6, 63)
_VE_SCALED = (2, 4, 6)  # blend and intensities: quantised by fap_quant

# BAP groups (1-based BAP numbers), the BAP quantiser scale, as the reference decoder has them.
N_BAPS = 296
_BAP_GROUPS: tuple[tuple[int, ...], ...] = (
    (1, 2, 3),
    (4, 6, 10, 14),
    (5, 7, 11, 15),
    (8, 12, 16, 18, 20, 22),
    (9, 13, 17, 19, 21, 23),
    (32, 34, 36, 38, 42),
    (33, 35, 37, 39, 43),
    (24, 26, 28, 30, 40, 44, 46),
    (25, 27, 29, 31, 41, 45, 47),
    (48, 49, 50, 60, 61, 62, 87, 88, 89, 114, 115, 116),
    (54, 55, 56, 72, 73, 74, 99, 100, 101, 108, 109, 110, 120, 121, 122),
    (57, 58, 59, 66, 67, 68, 81, 82, 83, 93, 94, 95, 105, 106, 107, 117, 118, 119),
    (63, 64, 65, 69, 70, 71, 75, 76, 77, 90, 91, 92, 102, 103, 104, 111, 112, 113),
    (51, 52, 53, 78, 79, 80, 84, 85, 86, 96, 97, 98),
    (125, 131, 133, 137, 143, 145, 149, 155, 157, 161, 167, 169, 171, 173, 177, 179),
    (126, 132, 134, 138, 144, 146, 150, 156, 158, 162, 168, 170, 172, 174, 178, 180),
    (123, 127, 129, 135, 139, 141, 147, 151, 153, 159, 163, 165, 175),
    (124, 128, 130, 136, 140, 142, 148, 152, 154, 160, 164, 166, 176),
    tuple(range(181, 187)),
    tuple(range(187, 209)),
    tuple(range(209, 231)),
    tuple(range(231, 253)),
    tuple(range(253, 275)),
    tuple(range(275, 297)),
)
_BAP_PRED_SCALE: tuple[int, ...] = (
    0, 1, 2, 3, 5, 7, 9, 11, 14, 17, 20, 23, 27, 31, 35, 39,
    43, 47, 52, 57, 62, 67, 72, 77, 82, 88, 94, 100, 106, 113, 120, 127,
)  # fmt: skip


class FbaError(ValueError):
    """An FBA stream is truncated, corrupt or uses an unsupported feature.

    Attributes
    ----------
    frames : list of FbaFrame
        The frames decoded before the damage.
    bit_offset : int
        Bit position (from the start of the data) where decoding failed, -1 if unknown.
    """

    def __init__(self, message: str, frames: Sequence[FbaFrame] = (), bit_offset: int = -1) -> None:
        super().__init__(message)
        self.frames: list[FbaFrame] = list(frames)
        self.bit_offset = bit_offset


@dataclass(frozen=True)
class Viseme:
    """FAP 1: two visemes (0..14) blended with ``blend`` (0..63), plus ``viseme_def``."""

    select1: int = 0
    select2: int = 0
    blend: int = 0
    defbit: int = 0


@dataclass(frozen=True)
class Expression:
    """FAP 2: two expressions (0..6) with intensities (0..63), ``init_face``, ``expression_def``."""

    select1: int = 0
    intensity1: int = 0
    select2: int = 0
    intensity2: int = 0
    init_face: int = 0
    defbit: int = 0


@dataclass(frozen=True)
class FbaFrame:
    """One decoded (or reconstructed) FBA frame.

    Attributes
    ----------
    index : int
        Frame number in the stream, from 0.
    pts_ms : int
        Presentation time, reference-decoder convention (the skip count sent in frame k
        delays frame k + 1).
    is_intra : bool
    fap_quant : int
        Quantiser of the last intra frame, 0..31.
    frame_rate : int
        Integer part of the last frame rate sent.
    mask_types : tuple of int
        ``fap_mask_type`` of groups 1..10 (0 none, 1/2 group mask, 3 all).
    faps : dict of Fap to int
        Low-level FAPs 3..68 coded in this frame (the mask), in FAP order, in FAPU.
    viseme : Viseme or None
        Present when FAP 1 is in the mask.
    expression : Expression or None
        Present when FAP 2 is in the mask.
    n_baps : int
        Number of BAPs the frame carried (parsed and skipped).
    n_skip : int
        ``number_of_frames_to_skip`` sent with the frame.
    """

    index: int
    pts_ms: int
    is_intra: bool
    fap_quant: int
    frame_rate: int
    mask_types: tuple[int, ...]
    faps: dict[Fap, int] = field(default_factory=dict)
    viseme: Viseme | None = None
    expression: Expression | None = None
    n_baps: int = 0
    n_skip: int = 0

    def interpolated(self) -> dict[Fap, int]:
        """Return the FAPs with left/right interpolation applied.

        In a group of mask type 2 an uncoded partner of a coded FAP (``faps.LR_PAIRS``)
        takes its value, i.e. the mirror image of the coded side.
        """
        out = dict(self.faps)
        for f, v in self.faps.items():
            other = partner(f)
            if other is not None and other not in out and self.mask_types[
                FAP_INFO[other].group - 1
            ] == 2:
                out[other] = v
        return dict(sorted(out.items()))


def format_frame(frame: FbaFrame) -> str:
    """One line in the format of the test vectors' ``*.expected.txt`` (no newline)."""
    parts = [
        f"{frame.index} pts={frame.pts_ms} fap_quant={frame.fap_quant} "
        f"frame_rate={frame.frame_rate}"
    ]
    if frame.viseme is not None:
        v = frame.viseme
        parts.append(f"V({v.select1},{v.select2},{v.blend},{v.defbit})")
    if frame.expression is not None:
        e = frame.expression
        parts.append(
            f"E({e.select1},{e.intensity1},{e.select2},{e.intensity2},{e.init_face},{e.defbit})"
        )
    parts.append("mt=" + "".join(str(t) for t in frame.mask_types))
    parts.extend(f"{int(f)}={v}" for f, v in frame.faps.items())
    return " ".join(parts)


def format_frames(frames: Iterable[FbaFrame]) -> str:
    """All frames, one line each, newline-terminated (the ``expected.txt`` format)."""
    return "".join(format_frame(f) + "\n" for f in frames)


# --------------------------------------------------------------------------- shared state


def _scaler(fap_quant: int) -> int:
    return fap_quant if fap_quant != 0 else 1


def _range_from_v(v: int, fap_quant: int) -> int:
    """Quantised range ``v * 60 / fap_quant`` (C integer division, v >= 0)."""
    return v * RANGE_DELTA // _scaler(fap_quant)


def _dequant(q: int, qstep: int) -> int:
    return q * qstep if qstep != 0 else q


#: Fap member of each 0-based FAP index (1..68), so hot paths skip the enum lookup.
_FAPS: tuple[Fap, ...] = tuple(Fap(i + 1) for i in range(N_FAPS))


def _quant(x: int, qstep: int) -> int:
    """Quantise like the reference encoder: round half away from zero, dead zone at qstep/2."""
    if qstep == 0:
        return x
    a = abs(x)
    level = 0 if a <= qstep // 2 else (a + qstep // 2) // qstep
    return level if x >= 0 else -level


class _FapState:
    """Decoder-side FAP state, shared by the decoder and the encoder's mirror of it."""

    def __init__(self) -> None:
        self.fap_quant = 0
        self.mask = [False] * N_FAPS
        self.mask_types = [0] * 10
        self.i_max = [0] * N_FAPS
        self.i_min = [0] * N_FAPS
        self.p_max = [0] * N_FAPS
        self.p_min = [0] * N_FAPS
        self.ve_i_max = list(_VE_MAX)
        self.ve_i_min = [0] * 7
        self.ve_p_max = list(_VE_MAX)
        self.ve_p_min = [-m for m in _VE_MAX]
        self.prev = [0] * N_FAPS
        self.ve_prev = [0] * 7
        self.models: list[AdaptiveModel | None] = [None] * N_FAPS
        self.ve_models: list[AdaptiveModel | None] = [None] * 7
        self.frame_rate = 0
        self.seconds = 0
        self.real_frame_rate = _DEFAULT_FRAME_RATE
        self.is_time_code = 0
        self.time_code_ms = 0
        self.next_pts = 0.0
        self.coding_type = 0
        self.n_intra = 0
        self.init_face = 0
        self.viseme_def = 0
        self.expression_def = 0

    def set_frame_rate(self, frame_rate: int, seconds: int, frequency_offset: int) -> None:
        self.frame_rate = frame_rate
        self.seconds = seconds
        rate = frame_rate + seconds / 16
        # the reference computes 1000/1001 in integer arithmetic: the rate becomes 0
        self.real_frame_rate = rate * (1000 // 1001) if frequency_offset else rate

    def begin_intra_ranges(self, fap_quant: int) -> None:
        """Set fap_quant; load the default tables the first time (reference behaviour)."""
        self.fap_quant = fap_quant
        if self.i_max[3] == 0 and self.i_min[3] == 0:
            if fap_quant:
                b = (63 + fap_quant // 2) // fap_quant
                for k in _VE_SCALED:
                    self.ve_i_max[k] = b
                    self.ve_p_max[k] = b
                    self.ve_p_min[k] = -b
            for i in range(2, N_FAPS):
                self.i_max[i] = _range_from_v(_DEFAULT_I_V[i - 2], fap_quant)
                self.i_min[i] = -self.i_max[i]
                self.p_max[i] = _range_from_v(_DEFAULT_P_V[i - 2], fap_quant)
                self.p_min[i] = -self.p_max[i]

    def set_mask(self, mask_types: Sequence[int], group_masks: Sequence[Sequence[int]]) -> None:
        for g in range(10):
            t = mask_types[g]
            self.mask_types[g] = t
            lo, hi = _GROUP_START[g], _GROUP_START[g + 1]
            for j, i in enumerate(range(lo, hi)):
                self.mask[i] = bool(group_masks[g][j]) if t in (1, 2) else t == 3

    def end_intra_ranges(self) -> None:
        """After the tables: the blend/intensity ranges follow fap_quant; new P models."""
        q = self.fap_quant
        if q:
            b = (63 + q // 2) // q
            for k in _VE_SCALED:
                self.ve_i_max[k] = b
                self.ve_p_max[k] = b
                self.ve_p_min[k] = -b
        if self.mask[0]:
            for k in range(3):
                self.ve_models[k] = AdaptiveModel(self.ve_p_max[k] - self.ve_p_min[k] + 1)
        if self.mask[1]:
            for k in range(3, 7):
                self.ve_models[k] = AdaptiveModel(self.ve_p_max[k] - self.ve_p_min[k] + 1)
        for i in range(2, N_FAPS):
            if self.mask[i]:
                self.models[i] = AdaptiveModel(self.p_max[i] - self.p_min[i] + 1)

    def advance_pts(self, n_skip: int) -> int:
        if self.is_time_code:
            pts = self.time_code_ms
        else:
            pts = int(self.next_pts)
        rate = self.real_frame_rate
        if rate == 0:
            raise StreamError("frame rate is 0 (frequency_offset quirk); cannot time frames")
        self.next_pts += (n_skip + 1) * 1000.0 / rate
        return pts

    def viseme(self) -> Viseme:
        v = self.ve_prev
        return Viseme(v[0], v[1], v[2], self.viseme_def)

    def expression(self) -> Expression:
        v = self.ve_prev
        return Expression(v[3], v[4], v[5], v[6], self.init_face, self.expression_def)

    def frame(
        self, index: int, pts: int, is_intra: bool, n_baps: int = 0, n_skip: int = 0
    ) -> FbaFrame:
        faps = {_FAPS[i]: self.prev[i] for i in range(2, N_FAPS) if self.mask[i]}
        return FbaFrame(
            index=index,
            pts_ms=pts,
            is_intra=is_intra,
            fap_quant=self.fap_quant,
            frame_rate=self.frame_rate,
            mask_types=tuple(self.mask_types),
            faps=faps,
            viseme=self.viseme() if self.mask[0] else None,
            expression=self.expression() if self.mask[1] else None,
            n_baps=n_baps,
            n_skip=n_skip,
        )


class _BapState:
    """What the decoder keeps to parse (and skip) BAP data."""

    def __init__(self) -> None:
        self.mask = [False] * N_BAPS
        self.i_max: list[int | None] = [None] * N_BAPS
        self.i_min: list[int | None] = [None] * N_BAPS
        self.p_max: list[int | None] = [None] * N_BAPS
        self.p_min: list[int | None] = [None] * N_BAPS
        self.models: list[AdaptiveModel | None] = [None] * N_BAPS
        self.coding_type = 0
        self.bap_quant = 0
        self.frame_rate = 0
        self.real_frame_rate = _DEFAULT_FRAME_RATE
        self.is_time_code = 0
        self.time_code_ms = 0
        self.n_skip = 0
        self.seen_intra = False


# --------------------------------------------------------------------------- decoder


class FbaDecoder:
    """Decode an FBA elementary stream held in memory.

    Parameters
    ----------
    data : bytes
        The stream, starting with ``00 00 01 BA``.

    Notes
    -----
    Use :func:`decode` (raises) or :func:`decode_partial` (returns the error as a value).
    """

    def __init__(self, data: bytes) -> None:
        self.reader = BitReader(bytes(data))
        self.ac = ArithDecoder(self.reader)
        self.fap = _FapState()
        self.bap = _BapState()
        self.frames: list[FbaFrame] = []

    # -- helpers
    def _bits(self, n: int) -> int:
        return self.reader.read(n)

    def run(self) -> list[FbaFrame]:
        """Decode the whole stream; raises ``StreamError`` (wrapped by the callers)."""
        r = self.reader
        if r.n_bits < 32:
            raise StreamError("stream is shorter than its 32-bit start code")
        sc = r.read(32)
        if sc not in (FBA_OBJECT_START_CODE, _OLD_START_CODE):
            raise StreamError(f"not an FBA stream: starts with 0x{sc:08X}, expected 0x000001BA")
        while True:
            nxt = r.peek_aligned()
            if nxt == FBA_OBJECT_END_CODE:
                return self.frames
            if nxt is None and r.n_bits - r.pos < 4:
                raise StreamError(f"stream ends at bit {r.n_bits} without the end code 00 00 01 B1")
            self._frame()

    def _frame(self) -> None:
        r = self.reader
        nxt = r.peek_aligned()
        if nxt in (FBA_OBJECT_PLANE_START_CODE, _OLD_PLANE_START_CODE):
            r.skip_stuffing()
            r.read(32)
        elif nxt is not None and (nxt >> 8) == 1:
            raise StreamError(f"unexpected start code 0x{nxt:08X} at bit {r.pos}")
        st, bst = self.fap, self.bap
        is_intra = r.bit()
        mask = r.read(2)
        if mask == 0:
            raise StreamError(f"fba_object_mask is 0 (no FAPs, no BAPs) at bit {r.pos - 2}")
        n_skip = 0
        if mask & _FAP_MASK:
            if is_intra:
                if r.bit():
                    st.set_frame_rate(r.read(8), r.read(4), r.bit())
                st.is_time_code = r.bit()
                if st.is_time_code:
                    h, m, _marker, s = r.read(5), r.read(6), r.bit(), r.read(6)
                    st.time_code_ms = (3600 * h + 60 * m + s) * 1000
            n_skip = self._skip_frames()
        else:  # BAP-only temporal header
            if is_intra:
                if r.bit():
                    bst.frame_rate = r.read(8)
                    r.read(4)
                    r.bit()
                    bst.real_frame_rate = float(bst.frame_rate)
                bst.is_time_code = r.bit()
                if bst.is_time_code:
                    h, m, _marker, s = r.read(5), r.read(6), r.bit(), r.read(6)
                    bst.time_code_ms = (3600 * h + 60 * m + s) * 1000
            n_skip = self._skip_frames()
        pts = -1
        if mask & _FAP_MASK:
            if is_intra:
                self._intra_faps()
            else:
                if st.n_intra == 0:
                    raise StreamError("the first FAP frame of the stream is not intra")
                self._faps(intra=False)
            pts = st.advance_pts(n_skip)
        n_baps = 0
        if mask & _BAP_MASK:
            n_baps = self._baps(bool(is_intra))
            if not mask & _FAP_MASK:
                if bst.is_time_code:
                    pts = bst.time_code_ms
                else:
                    pts = int(st.next_pts)
                if bst.real_frame_rate == 0:
                    raise StreamError("BAP frame rate is 0")
                st.next_pts += (n_skip + 1) * 1000.0 / bst.real_frame_rate
        self.frames.append(st.frame(len(self.frames), pts, bool(is_intra), n_baps, n_skip))

    def _skip_frames(self) -> int:
        r = self.reader
        if not r.bit():
            return 0
        total = 0
        while True:
            v = r.read(4)
            total += v
            if v != 15:
                return total

    def _intra_faps(self) -> None:
        r, st = self.reader, self.fap
        st.begin_intra_ranges(r.read(5))
        mask_types, group_masks = [], []
        for g in range(10):
            r.bit()  # marker bit (the reference does not check it)
            t = r.read(2)
            n = _GROUP_START[g + 1] - _GROUP_START[g]
            mask_types.append(t)
            group_masks.append([r.bit() for _ in range(n)] if t in (1, 2) else [])
        st.set_mask(mask_types, group_masks)
        r.bit()  # suggested gender
        st.coding_type = r.bit()
        if st.coding_type != 0:
            raise StreamError("DCT-coded FAPs (fba_object_coding_type 1) are not supported")
        flags = [r.bit() for _ in range(4)]
        tables = (st.i_max, st.i_min, st.p_max, st.p_min)
        for flag, table, sign in zip(flags, tables, (1, -1, 1, -1), strict=True):
            if not flag:
                continue
            for g in range(1, 10):
                for j, i in enumerate(range(_GROUP_START[g], _GROUP_START[g + 1])):
                    if j % 4 == 0:
                        r.bit()  # marker
                    if st.mask[i]:
                        table[i] = sign * _range_from_v(r.read(5), st.fap_quant)
        st.end_intra_ranges()
        st.n_intra += 1
        self._faps(intra=True)

    def _faps(self, *, intra: bool) -> None:
        r, st, ac = self.reader, self.fap, self.ac
        q = st.fap_quant
        if st.mask[0]:
            ac.reset()
            self._ve(0, 3, intra)
            ac.end_segment()
            st.viseme_def = r.bit()
        if st.mask[1]:
            ac.reset()
            self._ve(3, 7, intra)
            ac.end_segment()
            st.init_face = r.bit()
            st.expression_def = r.bit()
        ac.reset()
        for i in range(2, N_FAPS):
            if not st.mask[i]:
                continue
            qstep = _QP[i] * q
            if intra:
                sym = ac.decode_uniform(st.i_max[i] - st.i_min[i] + 1)
                st.prev[i] = _dequant(sym + st.i_min[i], qstep)
            else:
                model = st.models[i]
                assert model is not None
                sym = ac.decode_adaptive(model)
                st.prev[i] += _dequant(sym + st.p_min[i], qstep)
        ac.end_segment()

    def _ve(self, lo: int, hi: int, intra: bool) -> None:
        st, ac = self.fap, self.ac
        for k in range(lo, hi):
            scale = st.fap_quant if k in _VE_SCALED else 1
            if intra:
                sym = ac.decode_uniform(st.ve_i_max[k] - st.ve_i_min[k] + 1)
                st.ve_prev[k] = _dequant(sym + st.ve_i_min[k], scale)
            else:
                model = st.ve_models[k]
                assert model is not None
                sym = ac.decode_adaptive(model)
                st.ve_prev[k] += _dequant(sym + st.ve_p_min[k], scale)

    def _baps(self, intra: bool) -> int:
        r, bst, ac = self.reader, self.bap, self.ac
        if intra:
            bst.bap_quant = r.read(5)
            for g, members in enumerate(_BAP_GROUPS):
                r.bit()  # marker
                t = r.read(2)
                if t == 1:
                    for b in members:
                        bst.mask[b - 1] = bool(r.bit())
                elif t in (0, 3):
                    for b in members:
                        bst.mask[b - 1] = t == 3
                else:
                    raise StreamError(f"BAP mask type 2 is not allowed (group {g + 1})")
            r.bit()  # gender
            bst.coding_type = r.bit()
            if bst.coding_type != 0:
                raise StreamError("DCT-coded BAPs are not supported")
            flags = [r.bit() for _ in range(4)]
            scaler = _BAP_PRED_SCALE[bst.bap_quant] if bst.bap_quant else 1
            tables = (bst.i_max, bst.i_min, bst.p_max, bst.p_min)
            for flag, table, sign in zip(flags, tables, (1, -1, 1, -1), strict=True):
                if not flag:
                    continue
                for members in _BAP_GROUPS:
                    for j, b in enumerate(members):
                        if j % 4 == 0:
                            r.bit()  # marker
                        if bst.mask[b - 1]:
                            table[b - 1] = sign * (r.read(5) * RANGE_DELTA // scaler)
            for i in range(N_BAPS):
                if bst.mask[i]:
                    lims = (bst.i_max[i], bst.i_min[i], bst.p_max[i], bst.p_min[i])
                    if any(v is None for v in lims):
                        raise StreamError(
                            f"BAP {i + 1} is coded but its range table was never "
                            "sent (default BAP tables are not supported)"
                        )
                    bst.models[i] = AdaptiveModel(bst.p_max[i] - bst.p_min[i] + 1)  # type: ignore[operator]
            bst.seen_intra = True
        elif not bst.seen_intra:
            raise StreamError("the first BAP frame of the stream is not intra")
        ac.reset()
        n = 0
        for members in _BAP_GROUPS:
            for b in members:
                i = b - 1
                if not bst.mask[i]:
                    continue
                if intra:
                    ac.decode_uniform(bst.i_max[i] - bst.i_min[i] + 1)  # type: ignore[operator]
                else:
                    model = bst.models[i]
                    assert model is not None
                    ac.decode_adaptive(model)
                n += 1
        ac.end_segment()
        return n


def decode_partial(data: bytes) -> tuple[list[FbaFrame], FbaError | None]:
    """Decode a stream, returning the good frames and the error (None when the stream is valid).

    Parameters
    ----------
    data : bytes

    Returns
    -------
    frames : list of FbaFrame
        Every frame decoded before the damage (all frames for a valid stream).
    error : FbaError or None
    """
    dec = FbaDecoder(data)
    try:
        return dec.run(), None
    except StreamError as exc:
        n = len(dec.frames)
        msg = f"FBA stream damaged in frame {n}: {exc}"
        return dec.frames, FbaError(msg, dec.frames, dec.reader.pos)
    except RecursionError:  # pragma: no cover - defensive, the decoder does not recurse
        return dec.frames, FbaError("FBA stream could not be decoded", dec.frames)


def decode(data: bytes) -> list[FbaFrame]:
    """Decode a complete FBA stream.

    Parameters
    ----------
    data : bytes

    Returns
    -------
    list of FbaFrame

    Raises
    ------
    FbaError
        When the stream is truncated or corrupt; ``exc.frames`` holds the frames decoded
        before the damage.
    """
    frames, err = decode_partial(data)
    if err is not None:
        raise err
    return frames


# --------------------------------------------------------------------------- encoder

#: FAPs the tracker drives (jaw, lips, eyelids, eyebrows, head rotation). Besides the
#: vertical jaw/lip FAPs it codes thrust_jaw (14) and push_b_lip / push_t_lip (16, 17): the
#: tracker's jaw-drop unit swings the chin back in z as it opens, and without FAP 14 that
#: motion is lost (up to 0.2 inter-ocular distances at the chin on a real clip).
DEFAULT_MASK: frozenset[Fap] = frozenset(
    Fap(i)
    for i in (*range(3, 15), 16, 17, *range(19, 23), *range(31, 39), 48, 49, 50, *range(51, 61))
)

#: The tracker's FAPs without the right-hand partners: with ``interpolate=True`` (mask type 2)
#: players copy each left value to its right partner, which loses nothing for a symmetric
#: face model and halves the bitrate.
SYMMETRIC_MASK: frozenset[Fap] = DEFAULT_MASK - {right for _left, right in LR_PAIRS}

_PSC_MODES = ("none", "intra", "all")

#: FAP values keyed by ``Fap`` or by FAP number.
FapValues = Mapping[Fap, int] | Mapping[int, int]
_MIN_P_FOR_ADAPT = 25  # inter frames seen before the inter ranges adapt


@dataclass(frozen=True)
class EncoderOptions:
    """Options of the FBA encoder (validated on construction).

    Attributes
    ----------
    intra_period : int
        An intra frame at least every ``intra_period`` frames (1 = all intra), 1..100000.
    fap_quant : int
        Frame quantiser 0..31: the step of FAP i is ``QP[i] * fap_quant`` FAPU (0: no
        quantisation, values are sent as they are).
    mask : frozenset of Fap
        The FAPs coded in every frame. Include ``Fap.VISEME`` / ``Fap.EXPRESSION`` to send
        visemes / expressions. Default :data:`SYMMETRIC_MASK` (the tracker's FAPs, left side
        only: its action units are symmetric); :data:`DEFAULT_MASK` codes both sides.
    interpolate : bool
        Mask type 2 (uncoded left/right partners are interpolated by the player, see
        ``FbaFrame.interpolated``) instead of 1 for groups that are only partly in the mask.
    frame_rate : float
        Frames per second, a multiple of 1/16 in (0, 256).
    plane_start_codes : str
        ``"none"``, ``"intra"`` (stuffing and ``00 00 01 BB`` before every intra frame) or
        ``"all"`` (before every frame; then every frame chunk ends byte aligned and any
        prefix of chunks can be closed by the 4-byte end code alone).
    mask_types : tuple of int or None
        Explicit ``fap_mask_type`` of the 10 groups: 0 (no FAP of the group may be in the
        mask), 3 (every FAP of the group must be), 1 or 2 (a group mask is sent). None: 3 for
        full groups, 0 for empty ones, 1 (2 with ``interpolate``) for the rest.
    i_range : int or None
        5-bit ``i_new_max``/``i_new_min`` of every coded FAP, 0..31; None = the smallest
        range that holds each intra frame's values (cheapest).
    p_range : int or None
        5-bit ``p_new_max``/``p_new_min`` of every coded FAP (inter differences up to
        ``p_range * 60 / fap_quant`` steps); None = the standard's default table. A frame
        whose difference does not fit is sent as an intra frame.
    adaptive_p_range : bool
        From the second table on, size each FAP's inter range to the largest difference
        seen since the last table (plus 25 %): narrow alphabets adapt faster. The first
        intra frame uses ``p_range``.
    gender : int
        ``fba_suggested_gender`` bit.
    """

    intra_period: int = 250
    fap_quant: int = 10
    mask: frozenset[Fap] = SYMMETRIC_MASK
    interpolate: bool = True
    frame_rate: float = 25.0
    plane_start_codes: str = "intra"
    mask_types: tuple[int, ...] | None = None
    i_range: int | None = None
    p_range: int | None = 3
    adaptive_p_range: bool = True
    gender: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.intra_period, int) or not 1 <= self.intra_period <= 100000:
            raise ValueError(f"intra_period must be an int in 1..100000, got {self.intra_period!r}")
        if not isinstance(self.fap_quant, int) or not 0 <= self.fap_quant <= 31:
            raise ValueError(f"fap_quant must be an int in 0..31, got {self.fap_quant!r}")
        try:
            mask = frozenset(Fap(int(f)) for f in self.mask)
        except (ValueError, TypeError):
            raise ValueError(f"mask must hold FAP numbers 1..68, got {self.mask!r}") from None
        object.__setattr__(self, "mask", mask)
        sixteenths = self.frame_rate * 16
        if not 0 < self.frame_rate < 256 or sixteenths != int(sixteenths):
            raise ValueError(
                f"frame_rate must be a multiple of 1/16 in (0, 256), got {self.frame_rate!r}"
            )
        if self.plane_start_codes not in _PSC_MODES:
            raise ValueError(
                f"plane_start_codes must be one of {_PSC_MODES}, got {self.plane_start_codes!r}"
            )
        if self.p_range is not None and (
            not isinstance(self.p_range, int) or not 1 <= self.p_range <= 31
        ):
            raise ValueError(f"p_range must be None or an int in 1..31, got {self.p_range!r}")
        if self.i_range is not None and (
            not isinstance(self.i_range, int) or not 0 <= self.i_range <= 31
        ):
            raise ValueError(f"i_range must be None or an int in 0..31, got {self.i_range!r}")
        if self.mask_types is not None:
            types = tuple(self.mask_types)
            if len(types) != 10 or any(t not in (0, 1, 2, 3) for t in types):
                raise ValueError(f"mask_types must be 10 values in 0..3, got {self.mask_types!r}")
            object.__setattr__(self, "mask_types", types)
            for g, ((first, last), t) in enumerate(zip(FAP_GROUPS, types, strict=True), 1):
                members = {Fap(f) for f in range(first, last + 1)}
                if t == 0 and members & mask:
                    raise ValueError(f"mask_types[{g - 1}] is 0 but the mask has FAPs of group {g}")
                if t == 3 and not members <= mask:
                    raise ValueError(
                        f"mask_types[{g - 1}] is 3 but the mask lacks FAPs of group {g}"
                    )
        if self.gender not in (0, 1):
            raise ValueError(f"gender must be 0 or 1, got {self.gender!r}")

    def mask_layout(self) -> tuple[list[int], list[list[int]]]:
        """``(mask_types (10,), group_masks)`` of the mask, as sent in intra frames."""
        types, masks = [], []
        for g, (first, last) in enumerate(FAP_GROUPS):
            bits = [int(Fap(f) in self.mask) for f in range(first, last + 1)]
            if self.mask_types is not None:
                t = self.mask_types[g]
                types.append(t)
                masks.append(bits if t in (1, 2) else [])
            elif all(bits):
                types.append(3)
                masks.append([])
            elif not any(bits):
                types.append(0)
                masks.append([])
            else:
                types.append(2 if self.interpolate else 1)
                masks.append(bits)
        return types, masks


class _BitWriter:
    """MSB-first bit accumulator that hands out completed bytes."""

    def __init__(self) -> None:
        self.pending: list[int] = []

    @property
    def n_acc(self) -> int:
        """Bits in the incomplete last byte."""
        return len(self.pending) % 8

    def write(self, value: int, n: int) -> None:
        self.pending.extend((value >> k) & 1 for k in range(n - 1, -1, -1))

    def bits(self, bits: Iterable[int]) -> None:
        self.pending.extend(bits)

    def stuffing(self) -> None:
        """``next_start_code()``: a 0 then 1s to the byte boundary (0x7F when aligned)."""
        self.pending.append(0)
        self.pending.extend([1] * (-len(self.pending) % 8))

    def take(self) -> bytes:
        """Return the completed bytes and keep the incomplete last byte."""
        n_full = len(self.pending) - len(self.pending) % 8
        data = np.packbits(np.array(self.pending[:n_full], dtype=np.uint8)).tobytes()
        del self.pending[:n_full]
        return data


#: The bits that may follow a frame: a P frame header ``0 01 ...`` has 2 zeros before its
#: first 1; or stuffing then a start code (an intra plane's ``00 00 01 BB``, the end code
#: ``00 00 01 B1``), whose 23 zeros follow the stuffing's ``0`` directly when the frame ends
#: one bit short of a byte boundary (see :func:`_continuations`).
_P_HEADER_CONTINUATION = (0, 0, 1) + (1,) * 11


def _continuations(end_bit: int) -> tuple[tuple[int, ...], ...]:
    """What the decoder's look-ahead may read after a frame ending at bit ``end_bit`` of a byte."""
    n = end_bit % 8
    start_code = (0,) + (1,) * (7 - n) + (0,) * 23 + (1,)
    return _P_HEADER_CONTINUATION, start_code[:14]


def _lookahead_safe(
    bits: Sequence[int], seg_ends: Sequence[tuple[int, int]], start_bit: int = 0
) -> bool:
    """Tell whether the decoder's 14-bit look-ahead after each segment meets no stuffing.

    Parameters
    ----------
    bits : sequence of int
        The frame's bits.
    seg_ends : sequence of (int, int)
        ``(end position in bits, zero run at the end)`` of each arithmetic segment.
    start_bit : int
        Position of the frame's first bit within its byte (0-7): where the frame ends
        decides how the stuffing before a following start code looks.
    """
    conts = _continuations(start_bit + len(bits))
    for end, run0 in seg_ends:
        tail = list(bits[end : end + 14])
        for cont in conts:
            run = run0
            for b in tail + list(cont[: 14 - len(tail)]):
                if run == 22:
                    return False
                run = run + 1 if b == 0 else 0
            if run == 22:  # the decoder then wants a stuffing '1' that is not there
                return False
    return True


class _FrameBits:
    """A frame under construction: raw bits and arithmetic segments."""

    def __init__(self) -> None:
        self.bits: list[int] = []
        self.seg_ends: list[tuple[int, int]] = []

    def write(self, value: int, n: int) -> None:
        self.bits.extend((value >> k) & 1 for k in range(n - 1, -1, -1))

    def segment(self, enc: ArithEncoder) -> None:
        self.bits.extend(enc.flush())
        self.seg_ends.append((len(self.bits), enc.zero_run))


class FbaEncoder:
    """Streaming FBA encoder (predictive mode); one object per stream / session.

    Parameters
    ----------
    options : EncoderOptions

    Notes
    -----
    ``header()`` returns the stream header chunk, ``encode_frame`` one chunk per frame and
    ``end()`` the end chunk; their concatenation is a valid stream, and ``end()`` may be
    called after any frame. Frames are not byte aligned: a chunk holds the bytes completed
    so far and the encoder keeps the last partial byte for the next chunk (with
    ``plane_start_codes="all"`` every frame chunk ends aligned). Calling ``header()`` again
    starts a new stream (e.g. to resume for a new client); its first frame is intra.
    """

    def __init__(self, options: EncoderOptions | None = None) -> None:
        self.options = options if options is not None else EncoderOptions()
        self._mask_numbers = frozenset(int(f) for f in self.options.mask)
        self._state = _FapState()
        self._writer = _BitWriter()
        self._open = False
        self._aligned_for_sc = False
        self._force = True
        self._since_intra = 0
        self._n_frames = 0
        self._n_bits = 0
        self._max_dq = [0] * N_FAPS  # largest inter difference per FAP since the last table
        self._n_p_seen = 0
        #: The decoder-side values of the last frame (None before the first frame).
        self.reconstruction: FbaFrame | None = None
        #: Whether the last :meth:`encode_frame` chunk starts with an intra plane.
        self.chunk_intra = False

    @property
    def n_frames(self) -> int:
        """Frames encoded in the current stream."""
        return self._n_frames

    @property
    def n_bits(self) -> int:
        """Bits written to the current stream so far (header and frames)."""
        return self._n_bits

    def header(self) -> bytes:
        """Start a stream; returns the ``fba_object_start_code`` chunk (4 bytes)."""
        self._state = _FapState()
        self._writer = _BitWriter()
        self._open = True
        self._aligned_for_sc = False
        self._force = True
        self._since_intra = 0
        self._n_frames = 0
        self._n_bits = 32
        self._max_dq = [0] * N_FAPS
        self._n_p_seen = 0
        self.reconstruction = None
        self._writer.write(FBA_OBJECT_START_CODE, 32)
        if self.options.plane_start_codes == "all":
            self._writer.stuffing()  # every chunk ends with the stuffing of the next code
            self._n_bits += 8
            self._aligned_for_sc = True
        return self._writer.take()

    def force_intra(self) -> None:
        """Make the next frame an intra frame (e.g. after a resumption or a seek)."""
        self._force = True

    def tail(self) -> bytes:
        """What :meth:`end` would write before the end code, leaving the stream open.

        The pending bits (under 8 after each frame) completed by stuffing, ``0x7F`` when
        aligned; empty when the stream already stands aligned for a start code. A receiver
        whose connection drops appends it to close its copy of the stream at this frame.
        """
        self._require_open()
        if self._aligned_for_sc:
            return b""
        bits = list(self._writer.pending)
        bits.append(0)
        bits.extend([1] * (-len(bits) % 8))
        return np.packbits(np.array(bits, dtype=np.uint8)).tobytes()

    def end(self) -> bytes:
        """Close the stream: the pending bits, stuffing and ``00 00 01 B1``."""
        self._require_open()
        w = self._writer
        if not self._aligned_for_sc:
            w.stuffing()
        w.write(FBA_OBJECT_END_CODE, 32)
        self._open = False
        return w.take()

    def _require_open(self) -> None:
        if not self._open:
            raise ValueError("no open stream: call header() first (and not after end())")

    @property
    def next_pts_ms(self) -> float:
        """Decoder time (ms, unrounded) the next frame gets unless it is delayed (skip)."""
        return self._state.next_pts

    def set_clock(self, next_pts_ms: float) -> None:
        """Continue the clock of a stream the receiver already holds (a resumed stream).

        Parameters
        ----------
        next_pts_ms : float
            The :attr:`next_pts_ms` of the encoder that coded the stream so far.
        """
        self._require_open()
        if not next_pts_ms >= 0:
            raise ValueError(f"next_pts_ms must be >= 0, got {next_pts_ms!r}")
        self._state.next_pts = float(next_pts_ms)

    def encode_frame(
        self,
        faps: FapValues,
        *,
        force_intra: bool = False,
        viseme: Viseme | None = None,
        expression: Expression | None = None,
        n_skip: int = 0,
        pts_ms: float | None = None,
    ) -> bytes:
        """Encode one frame and return the stream bytes completed by it.

        Parameters
        ----------
        faps : mapping of Fap or int to int
            Low-level FAP values (3..68) in FAPU. FAPs outside the mask are ignored; a
            masked FAP that is missing keeps its previous value (0 at the start).
        force_intra : bool
            Code this frame as an intra frame.
        viseme, expression : Viseme or Expression, optional
            FAP 1 / FAP 2 (they must be in the mask); None keeps the previous value.
        n_skip : int
            ``number_of_frames_to_skip`` sent with this frame (delays the next frame).
        pts_ms : float, optional
            When this frame should be shown, ms from the stream's start (the stream clock).
            When it lies ``g >= 2`` frame periods after :attr:`next_pts_ms` (dropped
            frames, a slow sender, a pause), a repeat plane (the previous values, or this
            frame's when there are none) carrying ``number_of_frames_to_skip = g - 2`` is
            coded first, so that this frame decodes within half a period of ``pts_ms``.
            Earlier than that: the frame takes the next slot (skips cannot be negative).

        Returns
        -------
        bytes
            One plane, or two (repeat + frame) when the clock asked for a repeat. When the
            frame is intra the repeat is intra too, so the chunk starts with an intra plane.
        """
        self._require_open()
        opts, st = self.options, self._state
        targets = list(st.prev)
        in_mask = self._mask_numbers
        for key, value in faps.items():
            f = int(key)
            if not 3 <= f <= N_FAPS:
                raise ValueError(
                    f"low-level FAP numbers are 3..68, got {key!r} "
                    "(pass FAP 1/2 as viseme=/expression=)"
                )
            if f in in_mask:
                targets[f - 1] = int(value)
        ve = list(st.ve_prev)
        if viseme is not None:
            if Fap.VISEME not in opts.mask:
                raise ValueError("viseme given but Fap.VISEME is not in the encoder mask")
            _check_ve(viseme, 0)
            ve[0:3] = [viseme.select1, viseme.select2, viseme.blend]
        if expression is not None:
            if Fap.EXPRESSION not in opts.mask:
                raise ValueError("expression given but Fap.EXPRESSION is not in the encoder mask")
            _check_ve(expression, 3)
            ve[3:7] = [
                expression.select1,
                expression.intensity1,
                expression.select2,
                expression.intensity2,
            ]
        if not isinstance(n_skip, int) or not 0 <= n_skip <= 100000:
            raise ValueError(f"n_skip must be an int in 0..100000, got {n_skip!r}")
        defbits = (
            viseme.defbit if viseme is not None else st.viseme_def,
            expression.init_face if expression is not None else st.init_face,
            expression.defbit if expression is not None else st.expression_def,
        )
        intra = force_intra or self._force or self._since_intra >= opts.intra_period
        repeat = b""
        starts_intra = False
        if pts_ms is not None:
            period = 1000.0 / opts.frame_rate
            gap = round((pts_ms - st.next_pts) / period)
            if gap >= 1:
                # the repeat plane takes one slot and skips gap - 1 more
                have_prev = st.n_intra > 0
                repeat = self._encode_plane(
                    list(st.prev) if have_prev else targets,
                    list(st.ve_prev) if have_prev else ve,
                    (st.viseme_def, st.init_face, st.expression_def) if have_prev else defbits,
                    min(gap - 1, 100000),
                    intra,
                )
                starts_intra = bool(self.reconstruction and self.reconstruction.is_intra)
        chunk = repeat + self._encode_plane(targets, ve, defbits, n_skip, intra)
        if not repeat:
            starts_intra = bool(self.reconstruction and self.reconstruction.is_intra)
        self.chunk_intra = starts_intra
        return chunk

    def _encode_plane(
        self,
        targets: list[int],
        ve: list[int],
        defbits: tuple[int, int, int],
        n_skip: int,
        intra: bool,
    ) -> bytes:
        """Code one ``fba_object_plane`` and return the stream bytes it completes."""
        opts = self.options
        frame: _FrameBits | None = None
        if not intra:
            frame = self._p_frame(targets, ve, defbits, n_skip)
        if frame is None:
            frame = self._i_frame(targets, ve, defbits, n_skip)
            intra = True
        st = self._state  # an intra frame replaces the state
        st.viseme_def, st.init_face, st.expression_def = defbits
        pts = st.advance_pts(n_skip)
        self.reconstruction = st.frame(self._n_frames, pts, intra, n_skip=n_skip)
        self._n_frames += 1
        self._since_intra = 1 if intra else self._since_intra + 1
        self._force = False
        w = self._writer
        if self._aligned_for_sc:
            w.write(FBA_OBJECT_PLANE_START_CODE, 32)
            self._n_bits += 32
        elif opts.plane_start_codes == "all" or (intra and opts.plane_start_codes == "intra"):
            n0 = w.n_acc
            w.stuffing()
            w.write(FBA_OBJECT_PLANE_START_CODE, 32)
            self._n_bits += (8 - n0) + 32
        w.bits(frame.bits)
        self._n_bits += len(frame.bits)
        self._aligned_for_sc = False
        if opts.plane_start_codes == "all":
            n0 = w.n_acc
            w.stuffing()
            self._n_bits += 8 - n0
            self._aligned_for_sc = True
        return w.take()

    # -- frame builders
    def _header(self, fb: _FrameBits, intra: bool, n_skip: int) -> None:
        fb.write(int(intra), 1)
        fb.write(_FAP_MASK, 2)
        if intra:
            rate16 = int(self.options.frame_rate * 16)
            fb.write(1, 1)  # is_frame_rate
            fb.write(rate16 // 16, 8)
            fb.write(rate16 % 16, 4)
            fb.write(0, 1)  # frequency_offset (1 breaks the reference decoder)
            fb.write(0, 1)  # is_time_code
        if n_skip:
            fb.write(1, 1)
            while n_skip >= 15:
                fb.write(15, 4)
                n_skip -= 15
            fb.write(n_skip, 4)
        else:
            fb.write(0, 1)

    def _p_frame(
        self, targets: list[int], ve: list[int], defbits: tuple[int, int, int], n_skip: int
    ) -> _FrameBits | None:
        st = self._state
        q = st.fap_quant
        ve_syms: list[int] = []
        for k in range(7):
            if not st.mask[0 if k < 3 else 1]:
                continue
            scale = q if k in _VE_SCALED else 1
            dq = _quant(ve[k] - st.ve_prev[k], scale)
            if not st.ve_p_min[k] <= dq <= st.ve_p_max[k]:
                return None
            ve_syms.append(dq)
        syms: list[tuple[int, int]] = []
        fits = True
        prev, p_min, p_max, max_dq = st.prev, st.p_min, st.p_max, self._max_dq
        for i in range(2, N_FAPS):
            if st.mask[i]:
                dq = _quant(targets[i] - prev[i], _QP[i] * q)
                a = dq if dq >= 0 else -dq
                if a > max_dq[i]:
                    max_dq[i] = a
                if not p_min[i] <= dq <= p_max[i]:
                    fits = False
                syms.append((i, dq))
        self._n_p_seen += 1
        if not fits:
            return None
        fb = _FrameBits()
        self._header(fb, False, n_skip)
        it = iter(ve_syms)
        if st.mask[0]:
            enc = ArithEncoder()
            for k in range(3):
                self._p_ve(enc, k, next(it))
            fb.segment(enc)
            fb.write(defbits[0], 1)
        if st.mask[1]:
            enc = ArithEncoder()
            for k in range(3, 7):
                self._p_ve(enc, k, next(it))
            fb.segment(enc)
            fb.write(defbits[1], 1)
            fb.write(defbits[2], 1)
        enc = ArithEncoder()
        models = st.models
        for i, dq in syms:
            model = models[i]
            assert model is not None
            enc.encode_adaptive(model, dq - p_min[i])
            prev[i] += _dequant(dq, _QP[i] * q)
        fb.segment(enc)
        start = 0 if self.options.plane_start_codes == "all" else self._writer.n_acc
        if not _lookahead_safe(fb.bits, fb.seg_ends, start):
            return None  # the intra frame that replaces it re-creates every model
        return fb

    def _p_ve(self, enc: ArithEncoder, k: int, dq: int) -> None:
        st = self._state
        model = st.ve_models[k]
        assert model is not None
        enc.encode_adaptive(model, dq - st.ve_p_min[k])
        st.ve_prev[k] += _dequant(dq, st.fap_quant if k in _VE_SCALED else 1)

    def _i_frame(
        self, targets: list[int], ve: list[int], defbits: tuple[int, int, int], n_skip: int
    ) -> _FrameBits:
        opts = self.options
        q = opts.fap_quant
        mask_types, group_masks = opts.mask_layout()
        saved = self._state
        for attempt in range(64):
            st = _copy_ranges(saved)
            st.begin_intra_ranges(q)
            rate16 = int(opts.frame_rate * 16)
            st.set_frame_rate(rate16 // 16, rate16 % 16, 0)
            st.is_time_code = 0
            st.set_mask(mask_types, group_masks)
            # tables: tight intra ranges for this frame's values, fixed inter ranges
            qvals: dict[int, int] = {}
            tables: dict[str, dict[int, int]] = {"imax": {}, "imin": {}, "pmax": {}, "pmin": {}}
            bumps = 0
            for i in range(2, N_FAPS):
                if not st.mask[i]:
                    continue
                qv = _quant(targets[i], _QP[i] * q)
                if opts.i_range is None:
                    vmax = _v_for(max(qv, 0), q)
                    vmin = _v_for(max(-qv, 0), q)
                else:
                    vmax = vmin = opts.i_range
                if attempt and bumps < attempt and vmax < 31:
                    # look-ahead retry: a different alphabet gives different bits
                    vmax += 1
                    bumps += 1
                hi, lo = _range_from_v(vmax, q), -_range_from_v(vmin, q)
                qvals[i] = min(max(qv, lo), hi)
                pv = opts.p_range if opts.p_range is not None else _DEFAULT_P_V[i - 2]
                if opts.adaptive_p_range and self._n_p_seen >= _MIN_P_FOR_ADAPT:
                    # the largest difference of the last period with a 25 % margin
                    pv = max(1, _v_for(self._max_dq[i] + self._max_dq[i] // 4 + 1, q))
                tables["imax"][i], tables["imin"][i] = vmax, vmin
                tables["pmax"][i], tables["pmin"][i] = pv, pv
            for i in qvals:
                st.i_max[i] = _range_from_v(tables["imax"][i], q)
                st.i_min[i] = -_range_from_v(tables["imin"][i], q)
                st.p_max[i] = _range_from_v(tables["pmax"][i], q)
                st.p_min[i] = -_range_from_v(tables["pmin"][i], q)
            st.end_intra_ranges()
            fb = _FrameBits()
            self._header(fb, True, n_skip)
            fb.write(q, 5)
            for g in range(10):
                fb.write(1, 1)  # marker
                fb.write(mask_types[g], 2)
                for b in group_masks[g]:
                    fb.write(b, 1)
            fb.write(opts.gender, 1)
            fb.write(0, 1)  # predictive coding
            fb.write(0b1111, 4)  # all four tables, always
            for name in ("imax", "imin", "pmax", "pmin"):
                for g in range(1, 10):
                    for j, i in enumerate(range(_GROUP_START[g], _GROUP_START[g + 1])):
                        if j % 4 == 0:
                            fb.write(1, 1)
                        if st.mask[i]:
                            fb.write(tables[name][i], 5)
            for k in range(7):
                scale = q if k in _VE_SCALED else 1
                qv = min(max(_quant(ve[k], scale), st.ve_i_min[k]), st.ve_i_max[k])
                st.ve_prev[k] = _dequant(qv, scale)
            if st.mask[0]:
                enc = ArithEncoder()
                for k in range(3):
                    self._i_ve(enc, st, k)
                fb.segment(enc)
                fb.write(defbits[0], 1)
            if st.mask[1]:
                enc = ArithEncoder()
                for k in range(3, 7):
                    self._i_ve(enc, st, k)
                fb.segment(enc)
                fb.write(defbits[1], 1)
                fb.write(defbits[2], 1)
            enc = ArithEncoder()
            for i, qv in qvals.items():
                enc.encode_uniform(qv - st.i_min[i], st.i_max[i] - st.i_min[i] + 1)
                st.prev[i] = _dequant(qv, _QP[i] * q)
            fb.segment(enc)
            start = 0 if opts.plane_start_codes != "none" else self._writer.n_acc
            if _lookahead_safe(fb.bits, fb.seg_ends, start):
                st.n_intra = saved.n_intra + 1
                self._state = st
                if self._n_p_seen >= _MIN_P_FOR_ADAPT:
                    self._max_dq = [0] * N_FAPS
                    self._n_p_seen = 0
                return fb
        raise FbaError(
            "could not code an intra frame that the reference decoder reads back "
            "(zero-run look-ahead); try another fap_quant"
        )

    @staticmethod
    def _i_ve(enc: ArithEncoder, st: _FapState, k: int) -> None:
        scale = st.fap_quant if k in _VE_SCALED else 1
        qv = _quant(st.ve_prev[k], scale) if scale else st.ve_prev[k]
        enc.encode_uniform(qv - st.ve_i_min[k], st.ve_i_max[k] - st.ve_i_min[k] + 1)


def _check_ve(value: Viseme | Expression, first: int) -> None:
    vals: tuple[int, ...]
    bits: tuple[int, ...]
    if isinstance(value, Viseme):
        vals = (value.select1, value.select2, value.blend)
        bits = (value.defbit,)
    else:
        vals = (value.select1, value.intensity1, value.select2, value.intensity2)
        bits = (value.init_face, value.defbit)
    for k, v in enumerate(vals, start=first):
        if not isinstance(v, int) or not 0 <= v <= _VE_MAX[k]:
            raise ValueError(
                f"{type(value).__name__} field {k - first} must be an int in "
                f"0..{_VE_MAX[k]}, got {v!r}"
            )
    if any(b not in (0, 1) for b in bits):
        raise ValueError(f"{type(value).__name__} flag bits must be 0 or 1, got {bits}")


def _v_for(q_abs: int, fap_quant: int) -> int:
    """Smallest 5-bit table value whose range holds ``q_abs`` quantised steps (max 31)."""
    # v * 60 // s >= q  <=>  v * 60 >= q * s
    return min(31, -(-q_abs * _scaler(fap_quant) // RANGE_DELTA))


def _copy_ranges(st: _FapState) -> _FapState:
    """Copy the persistent parts of ``st`` (ranges, timing), for an intra frame."""
    new = _FapState()
    for name in (
        "i_max",
        "i_min",
        "p_max",
        "p_min",
        "ve_i_max",
        "ve_i_min",
        "ve_p_max",
        "ve_p_min",
        "ve_prev",
        "prev",
    ):
        setattr(new, name, list(getattr(st, name)))
    for name in (
        "frame_rate",
        "seconds",
        "real_frame_rate",
        "is_time_code",
        "time_code_ms",
        "next_pts",
        "n_intra",
        "viseme_def",
        "init_face",
        "expression_def",
    ):
        setattr(new, name, getattr(st, name))
    return new
