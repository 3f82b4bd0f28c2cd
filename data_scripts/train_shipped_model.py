"""Train (or reuse) the small model that `smdnets predict` uses when no checkpoint is given.

The shipped model is the ``psm-bimodal-dda10`` preset in the ``cpu`` profile (tiny PSMNet width,
64x128 inputs, 4x ground truth, trained on the synthetic benchmark), i.e. the run behind Table 2's
rho = 10 row of the cpu book. Only the weights and the config are kept (no optimiser state);
a JSON sidecar records where they came from::

    python data_scripts/train_shipped_model.py            # trains if the run is not cached
"""

import argparse
import json
from pathlib import Path

import torch

from smdnets.engine import experiments
from smdnets.engine.checkpoint import load_checkpoint, save_checkpoint
from smdnets.engine.config import to_dict
from smdnets.engine.predict import DEFAULT_CHECKPOINT

WEIGHTS = Path(__file__).resolve().parents[1] / "smdnets" / "resources" / "weights"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="psm-bimodal-dda10")
    parser.add_argument("--profile", default="cpu")
    parser.add_argument("--runs-dir", default=None)
    args = parser.parse_args()
    run = experiments.run(args.preset, args.profile, runs_dir=args.runs_dir)
    state = load_checkpoint(run.checkpoint, config=run.config)
    WEIGHTS.mkdir(parents=True, exist_ok=True)
    out = WEIGHTS / DEFAULT_CHECKPOINT
    model = {
        k: v.to(torch.float32) if v.is_floating_point() else v for k, v in state["model"].items()
    }
    save_checkpoint(out, {"model": model, "config": to_dict(run.config), "step": state["step"]})
    sidecar = {
        "preset": args.preset,
        "profile": args.profile,
        "run": run.dir.name,
        "steps": state["step"],
        "metrics": run.metrics,
        "environment": json.loads((run.dir / "env.json").read_text()),
    }
    out.with_suffix(".json").write_text(json.dumps(sidecar, indent=2, sort_keys=True) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) from {run.dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
