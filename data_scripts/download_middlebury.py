"""Download and extract Middlebury Stereo Evaluation v3 (MiddEval3) at Q, H and/or F size.

Archives (https://vision.middlebury.edu/stereo/submit3/), per resolution R in {Q, H, F}:
``MiddEval3-data-R.zip`` (images + calib.txt, training and test), ``MiddEval3-GT0-R.zip``
(left GT ``disp0GT.pfm`` + ``mask0nocc.png``, training only) and, with ``--right-gt``,
``MiddEval3-GT1-R.zip`` (``disp1GT.pfm``, ``mask1nocc.png``). All extract into
``<out>/MiddEval3/{training,test}R/<scene>/``, read by :class:`smdnets.data.Middlebury`
(``root=<out>``, ``split="trainingR"``). Cite Scharstein et al., GCPR 2014.

No checksums are published; downloads are resumable and atomic. Example::

    python data_scripts/download_middlebury.py --out data/middlebury2014 --res Q H
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from smdnets.data.download import fetch

BASE = "https://vision.middlebury.edu/stereo/submit3/zip"


def urls_for(res: str, right_gt: bool = False) -> list[str]:
    """Archive URLs for one resolution ("Q", "H" or "F")."""
    names = ["data", "GT0"] + (["GT1"] if right_gt else [])
    return [f"{BASE}/MiddEval3-{n}-{res}.zip" for n in names]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("data/middlebury2014"))
    ap.add_argument("--res", nargs="+", choices=("Q", "H", "F"), default=["Q"])
    ap.add_argument("--right-gt", action="store_true", help="also the right-view GT (GT1)")
    ap.add_argument("--archives", type=Path, default=None, help="archive folder (<out>/archives)")
    ap.add_argument("--delete-archives", action="store_true")
    ap.add_argument("--dry-run", action="store_true", help="print the URLs and exit")
    args = ap.parse_args(argv)
    urls = [u for r in args.res for u in urls_for(r, args.right_gt)]
    if args.dry_run:
        print("\n".join(urls))
        return 0
    archives = args.archives or args.out / "archives"
    for url in urls:
        fetch(url, archives, args.out, keep_archive=not args.delete_archives)
        print(f"done: {url}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
