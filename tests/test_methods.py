"""Every method of the paper's tables learns: 40 Adam steps on one fixed synthetic batch lower
its training loss, and its evaluation gives finite metrics (tiny widths, CPU)."""

import math

import pytest
import torch

from smdnets.data import collate
from smdnets.engine.builders import build_loss, build_model
from smdnets.engine.config import get_preset, override
from smdnets.engine.evaluate import evaluate
from smdnets.engine.training_data import build_dataset

METHODS = {  # preset -> how evaluate reads it
    "psm-bimodal-dda10": ("smd", "none"),  # Ours
    "unet-unimodal-random": ("smd", "none"),
    "psm-original": ("original", "none"),
    "psm-original-bf": ("original", "bf"),
    "psm-original-sm": ("original", "sm"),
    "psm-ce-sm": ("original", "sm"),  # CE + SM
    "hsm-original": ("original", "none"),
}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data") / "synthetic-tiny")


@pytest.mark.slow
@pytest.mark.parametrize("preset", list(METHODS))
def test_method_fits_a_fixed_batch_and_evaluates(preset, data_root):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    config = override(get_preset(preset, "tiny"), {"data.root": data_root})
    model, objective = build_model(config), build_loss(config)
    dataset = build_dataset(config, train=True)
    batch = collate([dataset[(0, 0)], dataset[(1, 1)]])
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(40):
        optimiser.zero_grad()
        loss = objective(model, batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    first, last = sum(losses[:3]) / 3, sum(losses[-3:]) / 3
    assert last < 0.9 * first, f"{preset}: loss {first:.3f} -> {last:.3f}"
    method, post = METHODS[preset]
    test = build_dataset(config, "test", train=False)
    rows = evaluate(model, test, method=method, postprocess_name=post, max_images=1)
    values = rows.drop(columns=["name"]).iloc[0]
    assert all(math.isfinite(v) for v in values), values
