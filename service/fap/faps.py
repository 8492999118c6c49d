"""The 68 MPEG-4 facial animation parameters (FAPs) and their metadata.

The table is standard data (ISO/IEC 14496-2, FAP table and the FBA quantiser steps); it is
kept in code so that the codec works without the research data directory. A test checks it
against ``mpeg4/faps.csv`` and ``mpeg4/fba_fap_coding_tables.csv`` in the data directory.

Directions follow the MPEG-4 axes, which are CANDIDE-3's: +x is the subject's *left*, +y up,
+z towards the viewer. ``"left"`` therefore means +x, ``"right"`` -x, ``"up"`` +y,
``"down"`` -y and ``"forward"`` +z.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from types import MappingProxyType

__all__ = [
    "Fap",
    "Fapu",
    "FapInfo",
    "FAP_INFO",
    "FAP_GROUPS",
    "N_FAPS",
    "LR_PAIRS",
    "fap_group",
    "partner",
]

N_FAPS = 68


class Fap(IntEnum):
    """MPEG-4 FAP numbers (1-based, as in the standard)."""

    VISEME = 1
    EXPRESSION = 2
    OPEN_JAW = 3
    LOWER_T_MIDLIP = 4
    RAISE_B_MIDLIP = 5
    STRETCH_L_CORNERLIP = 6
    STRETCH_R_CORNERLIP = 7
    LOWER_T_LIP_LM = 8
    LOWER_T_LIP_RM = 9
    RAISE_B_LIP_LM = 10
    RAISE_B_LIP_RM = 11
    RAISE_L_CORNERLIP = 12
    RAISE_R_CORNERLIP = 13
    THRUST_JAW = 14
    SHIFT_JAW = 15
    PUSH_B_LIP = 16
    PUSH_T_LIP = 17
    DEPRESS_CHIN = 18
    CLOSE_T_L_EYELID = 19
    CLOSE_T_R_EYELID = 20
    CLOSE_B_L_EYELID = 21
    CLOSE_B_R_EYELID = 22
    YAW_L_EYEBALL = 23
    YAW_R_EYEBALL = 24
    PITCH_L_EYEBALL = 25
    PITCH_R_EYEBALL = 26
    THRUST_L_EYEBALL = 27
    THRUST_R_EYEBALL = 28
    DILATE_L_PUPIL = 29
    DILATE_R_PUPIL = 30
    RAISE_L_I_EYEBROW = 31
    RAISE_R_I_EYEBROW = 32
    RAISE_L_M_EYEBROW = 33
    RAISE_R_M_EYEBROW = 34
    RAISE_L_O_EYEBROW = 35
    RAISE_R_O_EYEBROW = 36
    SQUEEZE_L_EYEBROW = 37
    SQUEEZE_R_EYEBROW = 38
    PUFF_L_CHEEK = 39
    PUFF_R_CHEEK = 40
    LIFT_L_CHEEK = 41
    LIFT_R_CHEEK = 42
    SHIFT_TONGUE_TIP = 43
    RAISE_TONGUE_TIP = 44
    THRUST_TONGUE_TIP = 45
    RAISE_TONGUE = 46
    TONGUE_ROLL = 47
    HEAD_PITCH = 48
    HEAD_YAW = 49
    HEAD_ROLL = 50
    LOWER_T_MIDLIP_O = 51
    RAISE_B_MIDLIP_O = 52
    STRETCH_L_CORNERLIP_O = 53
    STRETCH_R_CORNERLIP_O = 54
    LOWER_T_LIP_LM_O = 55
    LOWER_T_LIP_RM_O = 56
    RAISE_B_LIP_LM_O = 57
    RAISE_B_LIP_RM_O = 58
    RAISE_L_CORNERLIP_O = 59
    RAISE_R_CORNERLIP_O = 60
    STRETCH_L_NOSE = 61
    STRETCH_R_NOSE = 62
    RAISE_NOSE = 63
    BEND_NOSE = 64
    RAISE_L_EAR = 65
    RAISE_R_EAR = 66
    PULL_L_EAR = 67
    PULL_R_EAR = 68


class Fapu(StrEnum):
    """Facial animation parameter units."""

    IRISD = "IRISD"  # iris diameter (eyelid gap of the neutral face) / 1024
    ES = "ES"  # eye separation / 1024
    ENS = "ENS"  # eye-nose separation / 1024
    MNS = "MNS"  # mouth-nose separation / 1024
    MW = "MW"  # mouth width / 1024
    AU = "AU"  # angle unit, 1e-5 rad


@dataclass(frozen=True)
class FapInfo:
    """Metadata of one FAP.

    Attributes
    ----------
    fap : Fap
    name : str
        Standard name, e.g. ``"open_jaw"``.
    fapu : Fapu or None
        Unit of the FAP value (None for the high-level FAPs 1 and 2).
    unidirectional : bool
        True for the FAPs the standard marks U (3, 14, 41, 42, 47).
    direction : str
        Positive motion: ``"up"``, ``"down"``, ``"left"``, ``"right"``, ``"forward"``,
        ``"growing"``, ``"concave upward"`` or ``""`` for FAPs 1-2.
    group : int
        FAP group 1..10 (the bitstream's mask groups).
    feature_point : str
        MPEG-4 feature point the FAP moves (``"2.1"``), ``""`` for FAPs 1-2. FAP 47 acts on
        ``"6.3"`` and ``"6.4"``; the first is given.
    quant_step : int
        Quantiser step ``QP`` of the FBA predictive coder (bitstream step ``QP * fap_quant``).
    """

    fap: Fap
    name: str
    fapu: Fapu | None
    unidirectional: bool
    direction: str
    group: int
    feature_point: str
    quant_step: int

    @property
    def axis(self) -> int:
        """Model axis of a translational FAP: 0 = x, 1 = y, 2 = z; -1 if not translational."""
        if self.fapu in (None, Fapu.AU):
            return -1
        return {"up": 1, "down": 1, "left": 0, "right": 0, "forward": 2}.get(self.direction, -1)

    @property
    def sign(self) -> int:
        """+1 when positive motion is along +axis (up, left, forward), -1 for down/right."""
        return -1 if self.direction in ("down", "right") else 1


# fap name fapu U/B direction feature_point QP   (standard FAP table, FBA quantiser steps)
_TABLE = """\
1 viseme - - - - 1
2 expression - - - - 1
3 open_jaw MNS U down 2.1 4
4 lower_t_midlip MNS B down 2.2 2
5 raise_b_midlip MNS B up 2.3 2
6 stretch_l_cornerlip MW B left 2.4 2
7 stretch_r_cornerlip MW B right 2.5 2
8 lower_t_lip_lm MNS B down 2.6 2
9 lower_t_lip_rm MNS B down 2.7 2
10 raise_b_lip_lm MNS B up 2.8 2
11 raise_b_lip_rm MNS B up 2.9 2
12 raise_l_cornerlip MNS B up 2.4 2
13 raise_r_cornerlip MNS B up 2.5 2
14 thrust_jaw MNS U forward 2.1 1
15 shift_jaw MW B right 2.1 1
16 push_b_lip MNS B forward 2.3 1
17 push_t_lip MNS B forward 2.2 1
18 depress_chin MNS B up 2.10 1
19 close_t_l_eyelid IRISD B down 3.1 1
20 close_t_r_eyelid IRISD B down 3.2 1
21 close_b_l_eyelid IRISD B up 3.3 1
22 close_b_r_eyelid IRISD B up 3.4 1
23 yaw_l_eyeball AU B left 3.5 128
24 yaw_r_eyeball AU B left 3.6 128
25 pitch_l_eyeball AU B down 3.5 128
26 pitch_r_eyeball AU B down 3.6 128
27 thrust_l_eyeball ES B forward 3.5 1
28 thrust_r_eyeball ES B forward 3.6 1
29 dilate_l_pupil IRISD B growing 3.5 1
30 dilate_r_pupil IRISD B growing 3.6 1
31 raise_l_i_eyebrow ENS B up 4.1 2
32 raise_r_i_eyebrow ENS B up 4.2 2
33 raise_l_m_eyebrow ENS B up 4.3 2
34 raise_r_m_eyebrow ENS B up 4.4 2
35 raise_l_o_eyebrow ENS B up 4.5 2
36 raise_r_o_eyebrow ENS B up 4.6 2
37 squeeze_l_eyebrow ES B right 4.1 1
38 squeeze_r_eyebrow ES B left 4.2 1
39 puff_l_cheek ES B left 5.1 2
40 puff_r_cheek ES B right 5.2 2
41 lift_l_cheek ENS U up 5.3 2
42 lift_r_cheek ENS U up 5.4 2
43 shift_tongue_tip MW B right 6.1 1
44 raise_tongue_tip MNS B up 6.1 1
45 thrust_tongue_tip MW B forward 6.1 1
46 raise_tongue MNS B up 6.2 1
47 tongue_roll AU U concave_upward 6.3 512
48 head_pitch AU B down 7.1 170
49 head_yaw AU B left 7.1 170
50 head_roll AU B right 7.1 170
51 lower_t_midlip_o MNS B down 8.1 2
52 raise_b_midlip_o MNS B up 8.2 2
53 stretch_l_cornerlip_o MW B left 8.3 2
54 stretch_r_cornerlip_o MW B right 8.4 2
55 lower_t_lip_lm_o MNS B down 8.5 2
56 lower_t_lip_rm_o MNS B down 8.6 2
57 raise_b_lip_lm_o MNS B up 8.7 2
58 raise_b_lip_rm_o MNS B up 8.8 2
59 raise_l_cornerlip_o MNS B up 8.3 2
60 raise_r_cornerlip_o MNS B up 8.4 2
61 stretch_l_nose ENS B left 9.1 1
62 stretch_r_nose ENS B right 9.2 1
63 raise_nose ENS B up 9.3 1
64 bend_nose ENS B right 9.3 1
65 raise_l_ear ENS B up 10.1 1
66 raise_r_ear ENS B up 10.2 1
67 pull_l_ear ENS B left 10.3 1
68 pull_r_ear ENS B right 10.4 1
"""

#: First and last FAP of each of the 10 FAP groups (group 1 first).
FAP_GROUPS: tuple[tuple[int, int], ...] = (
    (1, 2), (3, 18), (19, 30), (31, 38), (39, 42), (43, 47), (48, 50), (51, 60), (61, 64),
    (65, 68),
)


def fap_group(fap: int) -> int:
    """Group number 1..10 of a FAP number 1..68."""
    for g, (first, last) in enumerate(FAP_GROUPS, start=1):
        if first <= fap <= last:
            return g
    raise ValueError(f"FAP number must be in 1..68, got {fap}")


def _parse_table() -> dict[Fap, FapInfo]:
    out: dict[Fap, FapInfo] = {}
    for line in _TABLE.splitlines():
        num, name, fapu, ub, direction, point, qp = line.split()
        fap = Fap(int(num))
        out[fap] = FapInfo(
            fap=fap,
            name=name,
            fapu=None if fapu == "-" else Fapu(fapu),
            unidirectional=ub == "U",
            direction="" if direction == "-" else direction.replace("_", " "),
            group=fap_group(int(num)),
            feature_point="" if point == "-" else point,
            quant_step=int(qp),
        )
    return out


#: Metadata of every FAP, keyed by ``Fap``.
FAP_INFO: Mapping[Fap, FapInfo] = MappingProxyType(_parse_table())


def _pairs() -> tuple[tuple[Fap, Fap], ...]:
    out = []
    for f in Fap:
        name = f.name
        for left, right in (("_L_", "_R_"), ("_LM", "_RM")):
            if left in name:
                out.append((f, Fap[name.replace(left, right)]))
    return tuple(out)


#: Left/right partner FAPs ``(left, right)``: mirror images, so equal values mean a
#: symmetric face (FAPU and directions are mirrored, e.g. stretch_l "left", stretch_r
#: "right").
LR_PAIRS: tuple[tuple[Fap, Fap], ...] = _pairs()
_PARTNER: Mapping[Fap, Fap] = MappingProxyType(
    {a: b for a, b in LR_PAIRS} | {b: a for a, b in LR_PAIRS}
)


def partner(fap: Fap | int) -> Fap | None:
    """Return the left/right partner of a FAP, or None."""
    return _PARTNER.get(Fap(int(fap)))
