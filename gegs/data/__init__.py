"""Datasets: the npz pair format, RGB-D frames -> pairs, benchmark metadata, synthetic scans."""

from __future__ import annotations

import os
from pathlib import Path

_REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_data_dir() -> Path | None:
    """The shared real-data folder: ``$GEGS_SHARED_DATA``, else ``../shared/data`` beside the repo
    root. None when it does not exist (tests then skip, except in CI where it is always present)."""
    env = os.environ.get("GEGS_SHARED_DATA")
    p = Path(env) if env else _REPO_ROOT.parent / "shared" / "data"
    return p if p.is_dir() else None
