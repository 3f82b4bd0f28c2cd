"""Figure of a few synthetic stereo pairs with their GT (book/images/synthetic_pairs.png).

Renders frames of the ``cpu`` profile in memory (no dataset on disk needed): per row the left
and right INPUT images (64x128) and the left/right GT disparity at 4x (256x512), in input px.
Rows: two in-domain training frames, an out-of-domain frame, an active-mode frame. ::

    python data_scripts/plot_synthetic.py [--out book/images/synthetic_pairs.png] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from smdnets.data.synthetic import make_frame, resolve_config  # noqa: E402

ROWS = [
    ("binocular", "train", 0, "train (in-domain)"),
    ("binocular", "train", 3, "train (in-domain)"),
    ("binocular", "ood", 0, "out-of-domain test"),
    ("active", "train", 0, "active (dot pattern)"),
]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("book/images/synthetic_pairs.png"))
    p.add_argument("--profile", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    fig, axes = plt.subplots(len(ROWS), 4, figsize=(13, 1.9 * len(ROWS)), squeeze=False)
    for r, (mode, split, index, label) in enumerate(ROWS):
        cfg = resolve_config(args.profile, mode, args.seed)
        out = make_frame(cfg, split, index)
        f = cfg["gt_scale"]
        vmax = max(out["disp0"].max(), out["disp1"].max()) / f
        grey = mode == "active"
        panels = [
            (
                out["input0"],
                f"{label}: left input {out['input0'].shape[1]}x{out['input0'].shape[0]}",
            ),
            (out["input1"], "right input" if not grey else "reference pattern"),
            (
                out["disp0"] / f,
                f"left GT {out['disp0'].shape[1]}x{out['disp0'].shape[0]} (input px)",
            ),
            (out["disp1"] / f, "right GT"),
        ]
        for c, (img, title) in enumerate(panels):
            ax = axes[r, c]
            if c < 2:
                ax.imshow(
                    img[..., 0] if grey else img,
                    cmap="gray",
                    vmin=0,
                    vmax=255,
                    interpolation="nearest",
                )
            else:
                im = ax.imshow(img, cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(im, ax=axes[r, 2:].tolist(), fraction=0.02, pad=0.01)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110, bbox_inches="tight")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
