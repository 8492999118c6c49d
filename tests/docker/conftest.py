"""Tests of the container stack (``docker/``).

Tests marked ``docker`` need a running dockerd and the built image; they are deselected unless
the run asks for them (``pytest -m docker tests/docker`` or ``FACETRACK_DOCKER_TESTS=1``), which
``tests/docker/run_stack_test.sh`` does after it has started dockerd and built the image.
"""

from __future__ import annotations

import os

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if "docker" in (config.option.markexpr or "") or os.environ.get("FACETRACK_DOCKER_TESTS"):
        return
    deselected = [i for i in items if i.get_closest_marker("docker") is not None]
    if deselected:
        config.hook.pytest_deselected(items=deselected)
        items[:] = [i for i in items if i.get_closest_marker("docker") is None]
