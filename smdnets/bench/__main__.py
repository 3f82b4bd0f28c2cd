"""``python -m smdnets.bench``: the benchmark suite (same as ``smdnets bench``)."""

from smdnets.bench.runner import main

__all__ = []

raise SystemExit(main())
