"""The in-code FAP table and default coding tables agree with the research data files."""

import csv

import pytest

from service.fap import fba
from service.fap.faps import FAP_GROUPS, FAP_INFO, Fap, fap_group
from service.settings import data_dir


def _rows(name):
    path = data_dir() / "mpeg4" / name
    if not path.is_file():
        pytest.skip(f"{path} not found (set FACETRACK_DATA_DIR)")
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_fap_table_matches_faps_csv():
    rows = _rows("faps.csv")
    assert len(rows) == 68 == len(FAP_INFO)
    for row in rows:
        info = FAP_INFO[Fap(int(row["fap"]))]
        assert info.name == row["name"]
        assert info.fap.name == row["name"].upper()
        assert (info.fapu or "na") == row["fapu"]
        assert {"U": True, "B": False, "na": False}[row["direction"]] == info.unidirectional
        assert (info.direction or "na") == row["positive_motion"]
        assert info.group == int(row["group"])
        if row["subgroup"] != "na":
            assert info.feature_point == f"{row['group']}.{row['subgroup'].split(';')[0]}"
        assert info.quant_step == int(row["quant_step"])


def test_default_coding_tables_match_csv():
    rows = _rows("fba_fap_coding_tables.csv")[2:]  # FAP 3..68
    assert [int(r["default_i_new_max_5bit"]) for r in rows] == list(fba._DEFAULT_I_V)
    assert [int(r["default_p_new_max_5bit"]) for r in rows] == list(fba._DEFAULT_P_V)
    assert [int(r["quant_step_QP"]) for r in rows] == list(fba._QP[2:])


def test_groups():
    rows = _rows("fba_fap_groups.csv")
    assert [(int(r["first_fap"]), int(r["last_fap"])) for r in rows] == list(FAP_GROUPS)
    assert fap_group(3) == 2 and fap_group(68) == 10
    with pytest.raises(ValueError):
        fap_group(69)


def test_axes_and_signs():
    assert FAP_INFO[Fap.OPEN_JAW].axis == 1 and FAP_INFO[Fap.OPEN_JAW].sign == -1
    stretch = FAP_INFO[Fap.STRETCH_L_CORNERLIP]
    assert stretch.axis == 0 and stretch.sign == 1
    assert FAP_INFO[Fap.STRETCH_R_CORNERLIP].sign == -1
    assert FAP_INFO[Fap.RAISE_L_I_EYEBROW].sign == 1
    assert FAP_INFO[Fap.HEAD_PITCH].axis == -1
