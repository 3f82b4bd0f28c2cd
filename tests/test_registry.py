"""The backbone registry decides: a backbone registered in the user's own code (here, in this
test module) is validated by the config and trained by the engine, with the loss weights its
class declares; nothing switches on backbone names."""

from __future__ import annotations

import json

import pytest
import torch
from torch import Tensor, nn

from smdnets.backbones import Backbone, BackboneOutput, list_backbones, register_backbone
from smdnets.engine import builders, experiments
from smdnets.engine.config import get_preset, override

NAME = "toy-test"


class ToyBackbone(Backbone):
    """Two 3x3 convolutions over the stacked views; two disparity outputs and cost logits."""

    modes = ("binocular",)
    supervision_weights = (0.25, 1.0)
    original_loss = "smooth_l1"
    has_cost_volume = True

    def __init__(self, *, max_disp: int = 64, width: str = "tiny", mode: str = "binocular"):
        super().__init__(mode=mode, max_disp=max_disp, stride=4)
        self.width = width
        self.features = nn.Conv2d(6, 8, 3, padding=1)
        self.logits = nn.Conv2d(8, max_disp, 1)
        self.feature_dim = 8

    def forward(self, left: Tensor, right: Tensor | None = None, *, original: bool = False):
        f = torch.relu(self.features(torch.cat([left, right], 1)))
        if not original:
            return BackboneOutput(features=[f])
        logits = self.logits(f)
        bins = torch.arange(self.max_disp, dtype=f.dtype, device=f.device).view(1, -1, 1, 1)
        disp = (logits.softmax(1) * bins).sum(1)
        return BackboneOutput(features=[f], disparity=[disp, disp], cost_logits=[logits, logits])


if NAME not in list_backbones():
    register_backbone(NAME)(ToyBackbone)

TRAIN = {"optim.steps": 3, "optim.log_every": 1, "optim.ckpt_every": 3, "model.max_disp": 64}


def _config(preset: str, **extra):
    return override(get_preset(preset, "tiny"), {"model.backbone": NAME, **TRAIN, **extra})


def test_config_validates_against_the_registry():
    assert _config("psm-bimodal-dda10").model.backbone == NAME
    with pytest.raises(ValueError, match=r"model.backbone must be one of .*toy-test.*'nope'"):
        override(get_preset("psm-bimodal-dda10", "tiny"), {"model.backbone": "nope"})


def test_objective_reads_the_class_attributes():
    objective = builders.build_loss(_config("psm-original"))
    assert objective.supervision_weights == (0.25, 1.0) and objective.original_loss == "smooth_l1"
    unet = builders.build_loss(
        override(get_preset("psm-original", "tiny"), {"model.backbone": "unet"})
    )
    assert unet.original_loss == "l1" and unet.supervision_weights == (1.0,)
    with pytest.raises(ValueError, match=r"'ce' needs a cost volume; backbone 'unet'.*'psm'"):
        builders.build_loss(override(get_preset("psm-ce-sm", "tiny"), {"model.backbone": "unet"}))


def test_original_loss_weights_the_outputs_as_declared():
    """Hand check: with two equal outputs the weighted sum is (0.25 + 1) x one smooth-L1."""
    from smdnets import losses

    torch.manual_seed(0)
    model = builders.build_model(_config("psm-original"))
    objective = builders.build_loss(_config("psm-original"))
    batch = {
        "left": torch.rand(1, 3, 16, 16),
        "right": torch.rand(1, 3, 16, 16),
        "disp": torch.rand(1, 16, 16) * 30,
        "valid": torch.ones(1, 16, 16, dtype=torch.bool),
    }
    loss = objective(model, batch)
    disp = model.backbone(batch["left"], batch["right"], original=True).disparity[-1]
    one = losses.psm_multi_loss([disp], batch["disp"], batch["valid"], weights=(1.0,))
    torch.testing.assert_close(loss, 1.25 * one)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["psm-bimodal-dda10", "psm-original", "psm-ce-sm"])
def test_a_backbone_registered_here_trains_through_experiments_run(tmp_path, preset):
    run = experiments.run(
        preset, "tiny", overrides={"model.backbone": NAME, **TRAIN}, runs_dir=tmp_path,
        evaluate=False, progress=False,
    )  # fmt: skip
    config = json.loads((run.dir / "config.json").read_text())
    summary = json.loads((run.dir / "summary.json").read_text())
    assert config["model"]["backbone"] == NAME and summary["step"] == 3 and summary["finished"]
    model = run.load_model()
    assert isinstance(model.backbone, ToyBackbone)
