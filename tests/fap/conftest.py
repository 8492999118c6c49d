from pathlib import Path

import pytest

from service.settings import data_dir


def _vectors_dir() -> Path:
    return data_dir() / "mpeg4" / "fba_test_vectors"


@pytest.fixture(scope="session")
def vectors_dir() -> Path:
    d = _vectors_dir()
    if not d.is_dir():
        pytest.skip(f"FBA test vectors not found at {d} (set FACETRACK_DATA_DIR)")
    return d


def vector_names() -> list[str]:
    d = _vectors_dir()
    return sorted(p.stem for p in d.glob("*.fba")) if d.is_dir() else []
