"""Every real FBA test vector decodes exactly to its ``expected.txt``."""

import pytest

from service.fap.fba import decode, format_frames

from .conftest import vector_names


@pytest.mark.parametrize("name", vector_names())
def test_vector_decodes_exactly(vectors_dir, name):
    data = (vectors_dir / f"{name}.fba").read_bytes()
    expected = (vectors_dir / f"{name}.expected.txt").read_text()
    assert format_frames(decode(data)) == expected


def test_all_vectors_present(vectors_dir):
    # the two visage-made streams, the FAP+BAP stream and four synthetic streams
    assert len(vector_names()) >= 7
