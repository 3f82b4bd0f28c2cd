"""``python -m smdnets.paper.rebuilds compare|rebuild``, the command the reproduction plan names.

The code is :mod:`smdnets.paper.reference.rebuilds` (since the paper package was grouped into
sub-packages); this module only keeps the command, so both spellings run the same ``main``.
"""

from __future__ import annotations

from smdnets.paper.reference.rebuilds import main

__all__ = ["main"]

if __name__ == "__main__":
    raise SystemExit(main())
