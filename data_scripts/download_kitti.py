"""Download and extract KITTI Stereo 2015 (or 2012) and, optionally, the instance maps.

Archives (KITTI's S3 bucket; the KITTI licence, CC BY-NC-SA 3.0, applies; register on
https://www.cvlibs.net/datasets/kitti/ if the direct links are refused):

- 2015: ``data_scene_flow.zip`` (~2 GB) -> ``<out>/training/image_2|image_3|disp_occ_0|
  disp_noc_0/<frame>_10.png`` (and ``testing/``).
- 2012: ``data_stereo_flow.zip`` (~2 GB) -> ``<out>/training/colored_0|colored_1|disp_occ/...``.
- ``--instance`` (2015): ``data_semantics.zip``; only its ``training/instance/*.png`` (uint16,
  class*256 + instance) are extracted into ``<out>/training/instance/``, used by
  :class:`smdnets.data.KITTI` for instance-boundary edges (soft edge error on KITTI).

The 160/40 train/val split ships with the package (``smdnets/resources/splits``). No checksums
are published; downloads are resumable and atomic. Example::

    python data_scripts/download_kitti.py --out data/kitti2015 --instance
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from smdnets.data.download import fetch

BASE = "https://s3.eu-central-1.amazonaws.com/avg-kitti"
ARCHIVES = {2015: f"{BASE}/data_scene_flow.zip", 2012: f"{BASE}/data_stereo_flow.zip"}
SEMANTICS = f"{BASE}/data_semantics.zip"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=None, help="root (default data/kitti<year>)")
    ap.add_argument("--year", type=int, choices=(2015, 2012), default=2015)
    ap.add_argument("--instance", action="store_true", help="also the 2015 instance maps")
    ap.add_argument("--archives", type=Path, default=None, help="archive folder (<out>/archives)")
    ap.add_argument("--delete-archives", action="store_true")
    ap.add_argument("--dry-run", action="store_true", help="print the URLs and exit")
    args = ap.parse_args(argv)
    if args.instance and args.year != 2015:
        ap.error("--instance is only available for KITTI 2015")
    out = args.out or Path(f"data/kitti{args.year}")
    urls = [ARCHIVES[args.year]] + ([SEMANTICS] if args.instance else [])
    if args.dry_run:
        print("\n".join(urls))
        return 0
    archives = args.archives or out / "archives"
    keep = not args.delete_archives
    fetch(ARCHIVES[args.year], archives, out, keep_archive=keep)
    if args.instance:
        fetch(
            SEMANTICS,
            archives,
            out,
            keep_archive=keep,
            members=lambda n: n.startswith("training/instance/"),
        )
    print(f"KITTI {args.year} ready under {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
