"""The cpu-profile speed-ups compute what they replaced (to float rounding)."""

import copy

import pytest
import torch

from smdnets.engine.builders import build_model, build_optimizer, channels_last
from smdnets.engine.config import get_preset


def _config(preset="psm-bimodal-dda10"):
    return get_preset(preset, "tiny")


def test_channels_last_is_a_layout_only():
    torch.manual_seed(0)
    model = build_model(_config()).eval()
    conv3d = next(m for m in model.modules() if isinstance(m, torch.nn.Conv3d))
    assert conv3d.weight.is_contiguous(memory_format=torch.channels_last_3d)
    plain = copy.deepcopy(model)
    for p in plain.parameters():
        p.data = p.data.contiguous()
    x = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        a, b = model.backbone(x, x).features, plain.backbone(x, x).features
    for u, v in zip(a, b):  # another summation order through ~30 conv layers in float32
        assert (u - v).abs().max() <= 1e-5 * v.abs().max()
    assert model.state_dict().keys() == channels_last(plain).state_dict().keys()


def _steps(model, optimizer, n=3):
    g = torch.Generator().manual_seed(1)
    for _ in range(n):
        for p in model.parameters():
            # a gradient with the parameter's layout, as autograd makes it
            p.grad = torch.empty_like(p).copy_(torch.randn(p.shape, generator=g))
        optimizer.step()


def test_fused_adam_matches_the_loop_and_reloads_contiguous_state():
    config = _config()
    torch.manual_seed(0)
    model = build_model(config)
    ref = copy.deepcopy(model)
    opt = build_optimizer(config, list(model.parameters()))
    assert opt.defaults["fused"]
    ref_opt = torch.optim.Adam(ref.parameters(), lr=config.optim.lr, foreach=False)
    _steps(model, opt)
    _steps(ref, ref_opt)
    for p, q in zip(model.parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, atol=1e-6, rtol=1e-5)
    # a checkpoint with contiguous moments (written before channels-last) resumes correctly
    state = copy.deepcopy(ref_opt.state_dict())
    for s in state["state"].values():
        s["exp_avg"], s["exp_avg_sq"] = s["exp_avg"].contiguous(), s["exp_avg_sq"].contiguous()
    opt.load_state_dict(state)
    for p in model.parameters():
        assert opt.state[p]["exp_avg"].stride() == p.stride()
    with torch.no_grad():
        for p, q in zip(model.parameters(), ref.parameters()):
            p.copy_(q)
    _steps(model, opt)
    _steps(ref, ref_opt)
    for p, q in zip(model.parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, atol=1e-6, rtol=1e-5)


def test_training_items_do_not_depend_on_the_skipped_nocc(tmp_path):
    from smdnets.data import create_dataset
    from smdnets.data.synthetic import generate_benchmark
    from smdnets.engine.config import override
    from smdnets.engine.training_data import TrainItems, build_dataset, build_train_transforms

    counts = {"train": 2, "val": 0, "test": 0, "ood": 0}
    root = generate_benchmark(tmp_path, profile="tiny", counts=counts, workers=1, progress=False)
    config = override(_config(), {"data.root": str(root)})
    fast = build_dataset(config, train=True)
    assert fast.dataset[0].nocc is None
    full = create_dataset("synthetic", root, "train", profile="tiny")
    assert full[0].nocc is not None
    slow = TrainItems(full, transforms=build_train_transforms(config), seed=config.optim.seed)
    for key in [(0, 0), (1, 1), (0, 5), (1, 6)]:
        a, b = fast[key], slow[key]
        for name in ("left", "right", "disp", "valid", "coords", "values"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("preset", ["psm-original", "psm-ce-sm", "hsm-original", "hsm-ce-sm"])
def test_objective_asks_only_for_the_output_it_reads(preset):
    from smdnets.engine.builders import build_loss
    from smdnets.model import pad_to_stride

    config = get_preset(preset, "tiny")
    objective = build_loss(config)
    assert objective.original_request == ("disparity" if "original" in preset else "cost_logits")
    torch.manual_seed(0)
    model = build_model(config).train()
    g = torch.Generator().manual_seed(0)
    h, w = config.data.crop
    batch = {"left": torch.rand(2, 3, h, w, generator=g),
             "right": torch.rand(2, 3, h, w, generator=g),
             "disp": 20 * torch.rand(2, 4 * h, 4 * w, generator=g),
             "valid": torch.rand(2, 4 * h, 4 * w, generator=g) > 0.1}  # fmt: skip
    state = copy.deepcopy(model.state_dict())
    loss = objective(model, batch)
    model.load_state_dict(state)  # the same BatchNorm statistics for the second forward
    objective.original_request = True  # everything, as before
    torch.testing.assert_close(objective(model, batch), loss, rtol=0, atol=0)
    left, right = (pad_to_stride(batch[k], model.backbone.stride) for k in ("left", "right"))
    out = model.backbone(left, right, original="cost_logits")
    assert out.disparity is None and out.cost_logits
    out = model.backbone(left, right, original="disparity")
    assert out.cost_logits is None and out.disparity


@pytest.mark.parametrize(
    ("shape", "max_disp", "size"),
    [((2, 16, 16, 32), 64, (64, 128)), ((2, 5, 7, 9), 20, (29, 37)), ((1, 4, 3, 3), 16, (12, 12))],
)
def test_separable_upsample_equals_trilinear(shape, max_disp, size):
    import torch.nn.functional as F

    from smdnets.backbones.psm_blocks import upsample_logits

    x = torch.randn(shape, generator=torch.Generator().manual_seed(0), requires_grad=True)
    ours = upsample_logits(x, max_disp, size)
    ref = F.interpolate(x[:, None], size=(max_disp, *size), mode="trilinear", align_corners=False)
    torch.testing.assert_close(ours, ref[:, 0], atol=1e-5, rtol=1e-5)
    g = torch.randn_like(ours)
    torch.testing.assert_close(
        torch.autograd.grad(ours, x, g)[0], torch.autograd.grad(ref[:, 0], x, g)[0],
        atol=1e-4, rtol=1e-5,
    )  # fmt: skip


def test_channels_last_gradients_are_as_accurate_as_the_default_layout():
    """Against float64: channels-last convs (with batch norm in the default layout) are as
    accurate as the default layout (channels-last batch norm alone was 1e4 x worse here)."""
    config = _config()
    torch.manual_seed(0)
    model = build_model(config).train()
    ref = copy.deepcopy(model).double()
    for p in ref.parameters():
        p.data = p.data.contiguous()
    objective = __import__("smdnets.engine.builders", fromlist=["build_loss"]).build_loss(config)
    g = torch.Generator().manual_seed(0)
    h, w = config.data.crop
    batch = {"left": torch.rand(2, 3, h, w, generator=g),
             "right": torch.rand(2, 3, h, w, generator=g),
             "coords": torch.rand(2, 256, 2, generator=g) * torch.tensor([w, h]),
             "values": 10 * torch.rand(2, 256, generator=g)}  # fmt: skip
    objective(model, batch).backward()
    objective(ref, {k: v.double() for k, v in batch.items()}).backward()
    for (name, p), q in zip(model.named_parameters(), ref.parameters()):
        err = (p.grad.double() - q.grad).norm() / q.grad.norm().clamp_min(1e-30)
        assert err < 1e-4, (name, float(err))
