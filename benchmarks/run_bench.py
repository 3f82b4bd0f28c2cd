"""Run the benchmark suite of ``smdnets bench`` with an explicit thread count.

Usage::

    .venv/bin/python benchmarks/run_bench.py [--quick] [--only head predict ...]
        [--out bench_results] [--threads 2]

Same as ``smdnets bench`` (see :func:`smdnets.bench.run_benchmarks`), plus ``--threads``: torch
intra-op threads for the benchmarks and their child processes. On a shared machine whose cores
are oversubscribed, OpenMP kernels with 2 threads can run far slower than with 1, so the
thread count is part of every reported figure (``machine.json`` records it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smdnets.bench import BENCHMARKS, run_benchmarks  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="reduced sizes (a few minutes)")
    parser.add_argument("--only", nargs="*", choices=list(BENCHMARKS), help="benchmarks to run")
    parser.add_argument("--out", default="bench_results", help="CSV directory")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    args = parser.parse_args(argv)
    run_benchmarks(quick=args.quick, only=args.only, out_dir=args.out, threads=args.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
