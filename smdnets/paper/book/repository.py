"""The source repository around the package, for the parts of the companion that need it.

A library user (``pip install smdnets``) never needs the repository: models, losses, metrics,
datasets, training, evaluation, prediction and the shipped weights all live in the package.
Three things do need the source checkout, and say so when it is missing:

- the book build (``book/``, ``notebooks/``, ``_config.yml``);
- the real stereo samples that the real-data tables and the tests read by default
  (``data_scripts/samples/``, 27 MiB, not part of the wheel);
- the committed benchmark measurements that the book's performance page renders.

The repository is recognised by its marker files next to the package folder; nothing outside
the repository is ever looked at.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["SAMPLES", "require_source_root", "samples_root", "source_root"]

#: The real stereo samples, relative to the repository root (see ``SOURCES.md`` there).
SAMPLES = "data_scripts/samples"

_MARKERS = ("pyproject.toml", "book/_toc.yml", "notebooks")


def source_root() -> Path | None:
    """The repository root holding this package, or None for an installed wheel."""
    root = Path(__file__).resolve().parents[3]
    return root if all((root / m).exists() for m in _MARKERS) else None


def require_source_root(what: str) -> Path:
    """The repository root; FileNotFoundError naming ``what`` needs it when there is none.

    Args:
        what: the operation that needs the source tree, e.g. ``"the book build"``.
    """
    root = source_root()
    if root is None:
        package = Path(__file__).resolve().parents[2]
        raise FileNotFoundError(
            f"{what} needs the smdnets source repository (book/, notebooks/, data_scripts/ "
            f"beside the package), but this smdnets is installed at {package} without it; "
            "clone the repository and run it from there (make book)"
        )
    return root


def samples_root() -> Path | None:
    """The shipped real stereo samples (``data_scripts/samples``), or None without the source."""
    root = source_root()
    if root is None or not (root / SAMPLES).is_dir():
        return None
    return root / SAMPLES
