"""Generate the synthetic stereo benchmark (the project's embedded default dataset).

Writes ``<out>/<split>/Image0|Image1|Disp0|Disp1/<frame>`` (UnrealStereo4K layout), split files
``<out>/splits/{train,val,test,ood}.txt``, ``meta.json`` and ``manifest.json`` (see
:mod:`smdnets.data.synthetic`). Re-running on a complete folder does nothing; an interrupted
run resumes. Examples::

    python data_scripts/make_synthetic.py --profile tiny --out data/synthetic-tiny
    python data_scripts/make_synthetic.py --profile cpu --mode active --out data/syn-active
    python data_scripts/make_synthetic.py --profile paper --out /data/syn4k --train 100
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from smdnets.data.synthetic import MODES, SPLIT_CODES, SYNTHETIC_PROFILES, generate_benchmark


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="output folder (dataset root)")
    p.add_argument("--profile", default="cpu", choices=sorted(SYNTHETIC_PROFILES))
    p.add_argument("--mode", default="binocular", choices=MODES)
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all CPUs)")
    for split in SPLIT_CODES:
        p.add_argument(f"--{split}", type=int, default=None, help=f"number of {split} frames")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    overrides = {}
    counts = {s: getattr(args, s) for s in SPLIT_CODES}
    if any(v is not None for v in counts.values()):
        base = SYNTHETIC_PROFILES[args.profile]["counts"]
        overrides["counts"] = {s: base[s] if v is None else v for s, v in counts.items()}
    start = time.perf_counter()
    try:
        root = generate_benchmark(
            args.out,
            args.profile,
            args.mode,
            args.seed,
            workers=args.workers,
            progress=not args.quiet,
            **overrides,
        )
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    print(
        f"{root}: {args.profile}/{args.mode} seed {args.seed}, {size / 2**20:.1f} MiB, "
        f"{time.perf_counter() - start:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
