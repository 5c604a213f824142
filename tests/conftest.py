"""Shared fixtures.

``shared_data`` is the real-data folder (``$GEGS_SHARED_DATA`` or ``../shared/data``). Tests that need
it skip with a reason when it is absent, except under CI (``CI=true``), where it is always present and
its absence is a failure.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from gegs.data import shared_data_dir


@pytest.fixture(scope="session")
def shared_data() -> Path:
    p = shared_data_dir()
    if p is None:
        msg = "shared data not found: set GEGS_SHARED_DATA or place it at ../shared/data beside the repo"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + " (CI=true: it must be present in CI)")
        pytest.skip(msg)
    return p
