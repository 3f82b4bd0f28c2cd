"""optim.warmup: the lr schedule by hand, resolution of fractions, and hash neutrality at 0."""

from __future__ import annotations

import pytest
import torch

from smdnets.engine.config import config_hash, get_preset, override, resolve_warmup
from smdnets.engine.train import build_scheduler


def _lrs(optim, n):
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=optim.lr)
    sched = build_scheduler(optim, opt)
    out = []
    for _ in range(n):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out, sched


def test_warmup_is_linear_then_the_milestone_drops():
    changes = {"optim.warmup": 0.1, "optim.steps": 100, "optim.milestones": (0.5,)}
    cfg = override(get_preset("psm-disparity-random", "cpu"), changes)
    assert resolve_warmup(cfg.optim) == 10
    lrs, sched = _lrs(cfg.optim, 100)
    assert isinstance(sched, torch.optim.lr_scheduler.LambdaLR)
    assert lrs[0] == pytest.approx(1e-3 / 10) and lrs[4] == pytest.approx(5e-3 / 10)
    assert lrs[9] == pytest.approx(1e-3) and lrs[49] == pytest.approx(1e-3)
    assert lrs[50] == pytest.approx(1e-4) and lrs[99] == pytest.approx(1e-4)


def test_no_warmup_is_multisteplr_and_keeps_the_run_keys():
    cfg = get_preset("psm-disparity-random", "cpu")
    lrs, sched = _lrs(cfg.optim, cfg.optim.steps)
    assert isinstance(sched, torch.optim.lr_scheduler.MultiStepLR)
    assert lrs[749] == pytest.approx(1e-3) and lrs[750] == pytest.approx(1e-4)
    assert lrs[875] == pytest.approx(1e-5)
    # warmup 0 is not hashed (stored runs keep their keys); any other value is
    assert config_hash(override(cfg, {"optim.warmup": 0})) == config_hash(cfg)
    assert config_hash(override(cfg, {"optim.warmup": 50}), scope="train") != config_hash(
        cfg, scope="train"
    )
    assert resolve_warmup(override(cfg, {"optim.warmup": 50}).optim) == 50
    with pytest.raises(ValueError, match="warmup"):
        override(cfg, {"optim.warmup": 2.5})
