"""Shared pytest fixtures."""

from pathlib import Path

import pytest

#: The real stereo samples shipped in the repository (see data_scripts/samples/SOURCES.md).
SAMPLES = Path(__file__).resolve().parents[1] / "data_scripts" / "samples"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Root of the real stereo samples shipped in the repository (``data_scripts/samples``)."""
    assert SAMPLES.is_dir(), f"the shipped samples are missing: {SAMPLES} (a partial checkout?)"
    return SAMPLES
