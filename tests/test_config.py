"""Config schema, presets x profiles, (de)serialization, overrides, hashing, checkpoints."""

import json
import re
import subprocess
import sys

import pytest
import torch

from smdnets.engine import checkpoint as ck
from smdnets.engine.builders import build_model
from smdnets.engine.config import (
    ExperimentConfig,
    ModelConfig,
    config_hash,
    from_dict,
    get_preset,
    override,
    parse_set,
    resolve_milestones,
    to_dict,
)
from smdnets.engine.presets import KITTI_FT, PRESETS, PROFILES, list_presets

PAPER_ROWS = [
    "psm-bimodal-dda10", "psm-bimodal-dda0", "psm-bimodal-dda20", "psm-bimodal-random",
    "psm-unimodal-random", "psm-disparity-random", "unet-disparity-random",
    "unet-unimodal-random", "unet-bimodal-random", "unet-mono-disparity-random",
    "unet-mono-unimodal-random", "unet-mono-bimodal-random", "hsm-active-disparity-random",
    "hsm-active-unimodal-random", "hsm-active-bimodal-random", "psm-original", "psm-ce-sm",
    "hsm-original", "hsm-ce-sm", "hsm-bimodal-dda10", "psm-bimodal-dda10-lowres-gt",
    "psm-bimodal-dda10-kitti-ft", "hsm-bimodal-dda10-kitti-ft", "psm-original-kitti-ft",
]  # fmt: skip


@pytest.mark.parametrize("profile", list(PROFILES))
@pytest.mark.parametrize("name", list_presets())
def test_every_preset_builds_in_every_profile(name, profile):
    cfg = get_preset(name, profile)
    assert cfg.preset == name and cfg.profile == profile
    assert from_dict(json.loads(json.dumps(to_dict(cfg)))) == cfg
    steps = resolve_milestones(cfg.optim)
    assert all(0 < s <= cfg.optim.steps for s in steps)
    # Backbone constraints: max_disp a multiple of 64 covers PSM (16) and HSM (64).
    assert cfg.model.max_disp % 64 == 0
    if cfg.model.mode != "binocular":
        assert not cfg.data.flip and not hasattr(cfg.data, "variant")


def test_paper_rows_present_and_rows_differ_as_named():
    assert set(PAPER_ROWS) <= set(list_presets())
    assert get_preset("psm-bimodal-dda20").sampling.rho == 20
    assert get_preset("psm-bimodal-random").sampling.method == "random"
    assert get_preset("psm-bimodal-dda10-lowres-gt").data.gt_resolution == "low"
    assert get_preset("unet-mono-unimodal-random").model.mode == "monocular"
    ce = get_preset("psm-ce-sm")
    assert (ce.model.method, ce.eval.postprocess) == ("ce", "sm")
    ft = get_preset("psm-bimodal-dda10-kitti-ft", "paper")
    assert ft.data.dataset == "kitti2015" and ft.optim.init_from == "psm-bimodal-dda10"
    assert ft.sampling.method == "random" and not ft.data.flip  # sparse GT, no right GT


def test_bf_sm_rows_share_the_training_hash_of_the_original():
    base = config_hash(get_preset("psm-original"), scope="train")
    assert config_hash(get_preset("psm-original-bf"), scope="train") == base
    assert config_hash(get_preset("psm-original-sm"), scope="train") == base
    assert config_hash(get_preset("psm-original-bf")) != config_hash(get_preset("psm-original"))
    assert config_hash(get_preset("psm-ce-sm"), scope="train") != base


def test_paper_profile_is_the_published_recipe():
    cfg = get_preset("psm-bimodal-dda10", "paper")
    assert cfg.data.crop == (384, 512) and cfg.data.input_scale == 0.25  # 2048x1536 GT / 4
    assert cfg.sampling.n_points == 50_000 and cfg.model.max_disp == 256
    assert cfg.optim.lr == 1e-4 and cfg.optim.batch_size == 4
    assert cfg.model.head_hidden == (1024, 512, 256, 128) and cfg.model.width == "full"
    # 200 epochs of ceil(7720 / 4) steps, lr x0.1 at epochs 150 and 175.
    assert cfg.optim.steps == 200 * 1930
    assert resolve_milestones(cfg.optim) == [150 * 1930, 175 * 1930]
    cpu = get_preset("psm-bimodal-dda10", "cpu")
    assert cpu.model.width == "tiny" and cpu.data.dataset == "synthetic"
    assert cpu.data.crop == (64, 128) and cpu.sampling.n_points == 2048
    assert get_preset("psm-bimodal-dda10", "tiny").optim.steps <= 50
    assert set(KITTI_FT) == set(PROFILES)


def test_unknown_keys_presets_profiles_list_valid_ones():
    with pytest.raises(ValueError, match=r"did you mean 'sampling.rho'.*valid keys"):
        override(get_preset("psm-bimodal-dda10"), {"sampling.roh": 3})
    with pytest.raises(ValueError, match=r"unknown 'model' key 'outptu'.*'output'"):
        from_dict({"model": {"outptu": "bimodal"}})
    with pytest.raises(ValueError, match="top-level"):
        from_dict({"modle": {}})
    with pytest.raises(
        ValueError, match=r"unknown preset 'psm-bimodal-dda11'.*'psm-bimodal-dda10'"
    ):
        get_preset("psm-bimodal-dda11")
    with pytest.raises(ValueError, match=r"unknown profile 'gpu'.*'paper'"):
        get_preset("psm-bimodal-dda10", "gpu")


def test_bad_values_fail_with_the_field_name():
    with pytest.raises(ValueError, match="model.backbone must be one of"):
        ModelConfig(backbone="resnet")
    with pytest.raises(ValueError, match="sampling.rho must be an int >= 0"):
        override(ExperimentConfig(), {"sampling.rho": -1})
    with pytest.raises(ValueError, match="model.max_disp must be an int > 0"):
        override(ExperimentConfig(), {"model.max_disp": 0})
    with pytest.raises(ValueError, match="set model.output='disparity'"):
        override(ExperimentConfig(), {"model.method": "original"})
    with pytest.raises(ValueError, match="data.flip"):
        override(ExperimentConfig(), {"model.mode": "monocular"})
    with pytest.raises(ValueError, match="milestones"):
        override(ExperimentConfig(), {"optim.milestones": (1.5,)})
    with pytest.raises(ValueError, match="optim.amp: expected bool"):
        override(ExperimentConfig(), parse_set(["optim.amp=maybe"]))
    with pytest.raises(ValueError, match="key=value"):
        parse_set(["sampling.rho"])


def test_parse_set_coerces_types():
    cfg = override(get_preset("psm-bimodal-dda10"), parse_set([
        "sampling.rho=20", "optim.lr=3e-4", "optim.amp=false", "model.head_hidden=64,32",
        "data.crop=[32, 64]", "model.scale_floor=none", "optim.milestones=100,200",
        "optim.init_from=psm-original", "sampling.threshold=2",
    ]))  # fmt: skip
    assert cfg.sampling.rho == 20 and isinstance(cfg.sampling.rho, int)
    assert cfg.optim.lr == 3e-4 and cfg.optim.amp is False
    assert cfg.model.head_hidden == (64, 32) and cfg.data.crop == (32, 64)
    assert cfg.model.scale_floor is None and cfg.optim.init_from == "psm-original"
    assert resolve_milestones(cfg.optim) == [100, 200]  # ints are steps
    half = override(cfg, {"optim.milestones": "0.5"}).optim
    assert resolve_milestones(half) == [cfg.optim.steps // 2]
    assert cfg.sampling.threshold == 2


def test_config_hash_is_stable_across_processes():
    cfg = get_preset("psm-bimodal-dda10", "cpu")
    code = (
        "from smdnets.engine.config import get_preset, config_hash;"
        "print(config_hash(get_preset('psm-bimodal-dda10', 'cpu')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == config_hash(cfg)
    assert config_hash(override(cfg, {"sampling.rho": 11})) != config_hash(cfg)
    assert config_hash(override(cfg, {"optim.log_every": 7}), scope="train") == config_hash(
        cfg, scope="train"
    )
    assert len(PRESETS) == len(set(PRESETS))


# --- checkpoints ------------------------------------------------------------------------------


def _state(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"model": {"w": torch.randn(64, 32, generator=g)}, "step": 3,
            "config": to_dict(get_preset("psm-bimodal-dda10", "tiny"))}  # fmt: skip


def test_checkpoint_roundtrip_and_atomicity(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    ck.save_checkpoint(path, _state(0))
    assert torch.equal(ck.load_checkpoint(path)["model"]["w"], _state(0)["model"]["w"])

    def dying_save(obj, f):  # a crash half-way through writing the new checkpoint
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(ck.torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(path, _state(1))
    monkeypatch.undo()
    assert torch.equal(ck.load_checkpoint(path)["model"]["w"], _state(0)["model"]["w"])
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temp file left


def test_truncated_and_corrupt_checkpoints_are_rejected(tmp_path):
    path = tmp_path / "c.pt"
    ck.save_checkpoint(path, _state())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ck.CheckpointError, match="truncated or corrupt"):
        ck.load_checkpoint(path)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF  # inside the tensor bytes: torch.load alone would not notice
    path.write_bytes(bytes(flipped))
    with pytest.raises(ck.CheckpointError, match="corrupt"):
        ck.load_checkpoint(path)
    path.write_bytes(b"")
    with pytest.raises(ck.CheckpointError):
        ck.load_checkpoint(path)
    with pytest.raises(FileNotFoundError):
        ck.load_checkpoint(tmp_path / "missing.pt")
    torch.save({"w": torch.zeros(1)}, path)
    with pytest.raises(ck.CheckpointError, match="not an smdnets checkpoint"):
        ck.load_checkpoint(path)


def test_checkpoint_of_another_architecture_is_refused(tmp_path):
    path = tmp_path / "c.pt"
    ck.save_checkpoint(path, _state())
    ck.load_checkpoint(path, config=get_preset("psm-bimodal-dda10", "tiny"))
    with pytest.raises(
        ck.CheckpointError, match=r"model.backbone: stored 'psm' vs requested 'unet'"
    ):
        ck.load_checkpoint(path, config=get_preset("unet-bimodal-random", "tiny"))
    with pytest.raises(ck.CheckpointError, match="model.output"):
        ck.load_checkpoint(path, config=get_preset("psm-unimodal-random", "tiny"))
    with pytest.raises(ck.CheckpointError, match="missing keys"):
        ck.load_model_state(torch.nn.Linear(2, 2), {"w": torch.zeros(1)})


def test_experiments_resolve_takes_the_profile_from_resolve_profile(monkeypatch):
    from smdnets.engine import experiments

    monkeypatch.setenv("SMDNETS_PROFILE", "tiny")
    assert experiments.resolve("psm-bimodal-dda10").profile == "tiny"
    assert experiments.resolve("psm-bimodal-dda10", "cpu").profile == "cpu"
    monkeypatch.setenv("SMDNETS_PROFILE", "huge")
    with pytest.raises(ValueError, match=r"unknown profile 'huge' \(from \$SMDNETS_PROFILE\)"):
        experiments.resolve("psm-bimodal-dda10")


def test_predict_method_maps_every_training_method_onto_a_prediction_method():
    from smdnets.engine import evaluate
    from smdnets.engine.config import METHODS, predict_method

    base = get_preset("psm-original", "tiny")
    got = {m: predict_method(override(base, {"model.method": m})) for m in METHODS}
    assert got == {"smd": "smd", "original": "original", "ce": "original"}
    assert set(got.values()) == set(evaluate.METHODS)  # evaluate predicts exactly these


def test_model_choices_come_from_the_registry_and_the_head():
    from smdnets.backbones.base import MODES, WIDTHS
    from smdnets.head import OUTPUT_DIMS

    for key, valid in (("width", WIDTHS), ("mode", MODES), ("output", tuple(OUTPUT_DIMS))):
        with pytest.raises(
            ValueError, match=re.escape(f"model.{key} must be one of {list(valid)}")
        ):
            ModelConfig(**{key: "nope"})
    assert [p.split("-")[1] for p in list_presets()[:3]] == list(OUTPUT_DIMS)


def test_preset_tables_live_in_presets():
    from smdnets.engine import presets

    assert presets.list_presets()[:3] == ["unet-disparity-random", "unet-unimodal-random",
                                          "unet-bimodal-random"]  # fmt: skip
    assert len(presets.PRESETS) == 31 and sorted(presets.PROFILES) == ["cpu", "paper", "tiny"]
    assert presets.smd_row("psm", "bimodal", "dda20")["sampling.rho"] == 20
    ft = get_preset("psm-bimodal-dda10-kitti-ft", "tiny")
    assert ft.optim.init_from == "psm-bimodal-dda10" and ft.data.dataset == "kitti2015"
    assert ft.optim.steps == 10 and ft.data.input_scale == 0.25  # KITTI_FT["tiny"]


def test_legacy_data_variant_loads_when_it_equals_the_mode():
    """Run stores and the shipped weights' json written before the rename still load."""
    cfg = get_preset("unet-mono-bimodal-random", "tiny")
    old = to_dict(cfg)
    old["data"]["variant"] = "monocular"
    assert from_dict(old) == cfg
    old["data"]["variant"] = "active"
    with pytest.raises(ValueError, match=r"data.variant='active' but model.mode='monocular'"):
        from_dict(old)


def test_keys_added_later_keep_the_stored_run_keys():
    # Hashes of this preset before optim.cpu_amp existed (the run keys of stored runs).
    cfg = get_preset("psm-bimodal-dda10", "tiny")
    assert cfg.optim.cpu_amp is False
    assert (config_hash(cfg), config_hash(cfg, scope="train")) == ("0d9051b345", "d5db7408fa")
    # ... and the key is hashed once it changes the weights
    assert config_hash(override(cfg, {"optim.cpu_amp": True}), scope="train") != "d5db7408fa"
    # model.correlation_groups (added for the plateau search) likewise
    assert cfg.model.correlation_groups == 0
    gwc = override(cfg, {"model.correlation_groups": 4})
    assert config_hash(gwc, scope="train") != "d5db7408fa"
    assert build_model(gwc, "cpu").backbone.correlation_groups == 4


def test_correlation_groups_are_psmnet_only_and_a_nonnegative_int():
    cfg = get_preset("unet-bimodal-random", "tiny")
    with pytest.raises(ValueError, match="PSMNet's cost volume only; set it to 0"):
        override(cfg, {"model.correlation_groups": 2})
    psm = get_preset("psm-original", "tiny")
    with pytest.raises(ValueError, match=r"model.correlation_groups must be an int >= 0"):
        override(psm, {"model.correlation_groups": -1})
