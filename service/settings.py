"""Process-wide settings, read from ``FACETRACK_*`` environment variables on request.

Nothing here is read at import time: call :func:`data_dir` / :func:`model_dir` (or build a
``Settings`` for the web app) when the value is needed.
"""

from __future__ import annotations

import os
from pathlib import Path

_REPO_ROOT = Path(__file__).resolve().parent.parent


def data_dir() -> Path:
    """Directory of the research data (``FACETRACK_DATA_DIR``, default ``../shared/data``)."""
    env = os.environ.get("FACETRACK_DATA_DIR")
    return Path(env) if env else (_REPO_ROOT.parent / "shared" / "data")


def model_dir() -> Path:
    """Directory of trained models (``FACETRACK_MODEL_DIR``, default ``./models``, git-ignored)."""
    env = os.environ.get("FACETRACK_MODEL_DIR")
    return Path(env) if env else (_REPO_ROOT / "models")


#: File name of the default trained model inside :func:`model_dir`.
DEFAULT_MODEL_NAME = "default.npz"


def default_model_path(directory: Path | None = None) -> Path:
    """Where the default model lives (``model_dir() / default.npz``)."""
    return Path(directory or model_dir()) / DEFAULT_MODEL_NAME


def candide_path() -> Path:
    """Path of the CANDIDE-3 ``.wfm`` model file inside the data directory."""
    return data_dir() / "candide3" / "candide3.wfm"
