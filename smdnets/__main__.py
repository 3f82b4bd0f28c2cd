"""``python -m smdnets``: the command line (see :mod:`smdnets.cli`)."""

from .cli import main

__all__ = []

raise SystemExit(main())
