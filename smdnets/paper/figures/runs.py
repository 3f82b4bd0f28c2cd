"""What the figure notebooks share: their runs, test pairs and GT-grid predictions.

Runs come from the run store (:mod:`smdnets.engine.experiments`), so the figure notebooks reuse
the weights the table notebooks trained. The figures themselves:
:mod:`smdnets.paper.figures.fig3_maps` (Fig. 3), :mod:`smdnets.paper.figures.fig5_resolution`
(Fig. 5) and :mod:`smdnets.paper.figures.fig1_point_clouds` (Figs. 1 and 7); tests in
``tests/test_figures.py``.

Coordinates follow the package convention (pixel (i, j) covers [j, j+1) x [i, i+1)).
"""

from __future__ import annotations

import numpy as np

from smdnets.arrays import to_numpy
from smdnets.engine import experiments
from smdnets.engine.predictors import build_predictor

__all__ = [
    "batch_of",
    "load_runs",
    "method_of",
    "predict_gt",
    "test_pair",
]


def load_runs(
    presets: dict[str, str], *, profile: str, seed: int = 0, runs_dir=None, progress=False
) -> dict[str, experiments.Run]:
    """Train (if not cached) the runs of ``{label: preset}``; returns ``{label: Run}``."""
    return {
        label: experiments.run(
            preset,
            profile,
            overrides={"optim.seed": seed},
            runs_dir=runs_dir,
            evaluate=False,
            progress=progress,
        )
        for label, preset in presets.items()
    }


def test_pair(run: experiments.Run, index: int = 0, split: str | None = None):
    """Test pair ``index`` of a run's dataset (default: its test split), a StereoSample."""
    from smdnets.engine.training_data import build_dataset

    data = build_dataset(run.config, split)
    if not 0 <= index < len(data):
        raise ValueError(f"pair index {index} out of range: the split has {len(data)} pairs")
    return data[index]


def method_of(run: experiments.Run) -> tuple[str, str]:
    """(method, post_process) of a run's predictor
    (:func:`~smdnets.engine.predictors.build_predictor` of its config)."""
    predictor = build_predictor(run.config)
    return predictor.method, predictor.post_process


def batch_of(sample):
    """(left, right) of a StereoSample as batches of one, (1, C, h, w) (right None: mono)."""
    left = sample.left[None]
    right = None if sample.right is None else sample.right[None]
    return left, right


def predict_gt(model, run: experiments.Run, sample, *, grid: str = "gt") -> np.ndarray:
    """A run's prediction of ``sample`` (input px) with the run's method and post-processing.

    ``grid="gt"``: on the GT grid, as the paper evaluates it: SMD is queried at the GT pixel
    centres; the original backbone predicts at the input resolution and is nearest-upsampled
    (with the run's post-processing, e.g. SM). ``grid="input"``: on the input grid (Fig. 5's
    original panel, whose nearest upsampling is left to the display).
    """
    if grid not in ("gt", "input"):
        raise ValueError(f"grid must be 'gt' or 'input', got {grid!r}")
    left, right = batch_of(sample)
    size = tuple(sample.disp.shape if grid == "gt" else left.shape[-2:])
    prediction = build_predictor(run.config)(model, left, right, out_size=size)
    return to_numpy(prediction.disparity[0], np.float32)
