"""Download and extract UnrealStereo4K (Tosi et al., CVPR 2021).

Official archives (one per scene, from the SMD-Nets README; sizes as stated there):
``https://s3.eu-central-1.amazonaws.com/avg-projects/smd_nets/UnrealStereo4K_0000{0..8}.zip``,
about 67-76 GB each for scenes 00000-00007 and 16 GB for 00008 (200 pairs, the out-of-domain
test scene). Each extracts to ``<out>/<scene>/Image0|Image1|Disp0|Disp1/<frame>.png|npy``:
3840x2160 PNG images and float32 .npy disparities in 4K pixels.

``--splits`` also fetches the official list files (``filenames/{train,val,test,out_test}.txt``
of the SMD-Nets repository) into ``<out>/splits/``, which :class:`smdnets.data.UnrealStereo4K`
reads directly. The quarter-resolution (960x540) copy is on Hugging Face
(https://huggingface.co/datasets/fabiotosi92/UnrealStereo4K); its archive names are not listed
here (not verified): pass their download URLs with ``--url`` and point ``image_dir=`` of the
loader at the extracted folder.

No checksums are published; downloads are resumable (rerun the same command) and atomic.
Example::

    python data_scripts/download_unrealstereo4k.py --out data/UnrealStereo4K --scenes 0 8 --splits
"""

from __future__ import annotations

import argparse
import sys
import urllib.error
from pathlib import Path

from smdnets.data.download import download, fetch

BASE = "https://s3.eu-central-1.amazonaws.com/avg-projects/smd_nets"
SPLITS_BASE = "https://raw.githubusercontent.com/fabiotosi92/SMD-Nets/{branch}/filenames"
SPLITS = {"train": "train.txt", "val": "val.txt", "test": "test.txt", "out_test": "out_test.txt"}


def scene_url(scene: int) -> str:
    """URL of one scene archive (0..8)."""
    return f"{BASE}/UnrealStereo4K_{scene:05d}.zip"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("data/UnrealStereo4K"), help="dataset root")
    ap.add_argument("--scenes", type=int, nargs="*", default=list(range(9)), help="scene ids 0..8")
    ap.add_argument("--archives", type=Path, default=None, help="archive folder (<out>/archives)")
    ap.add_argument("--url", action="append", default=[], help="extra archive URL (repeatable)")
    ap.add_argument("--splits", action="store_true", help="fetch the official split lists")
    ap.add_argument("--no-extract", action="store_true", help="only download the archives")
    ap.add_argument("--delete-archives", action="store_true", help="delete zips after extraction")
    ap.add_argument("--dry-run", action="store_true", help="print the URLs and exit")
    args = ap.parse_args(argv)
    bad = [s for s in args.scenes if not 0 <= s <= 8]
    if bad:
        ap.error(f"scene ids must be in 0..8, got {bad}")
    urls = [scene_url(s) for s in args.scenes] + list(args.url)
    if args.dry_run:
        print("\n".join(urls))
        return 0
    archives = args.archives or args.out / "archives"
    for url in urls:
        dest = None if args.no_extract else args.out
        fetch(url, archives, dest, keep_archive=not args.delete_archives)
        print(f"done: {url}")
    if args.splits:
        for split, fname in SPLITS.items():
            for branch in ("main", "master"):
                try:
                    download(
                        f"{SPLITS_BASE.format(branch=branch)}/{fname}",
                        args.out / "splits" / f"{split}.txt",
                        progress=False,
                    )
                    break
                except RuntimeError as err:
                    if not isinstance(err.__cause__, urllib.error.HTTPError):
                        raise
            else:
                print(f"warning: split list {fname} not found on GitHub", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
