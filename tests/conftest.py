"""Shared pytest fixtures."""

from pathlib import Path

import pytest

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Root of the real stereo samples shipped beside the project (``../shared/realdata``)."""
    if not REALDATA.is_dir():
        pytest.skip(f"real stereo samples not found at {REALDATA}")
    return REALDATA
