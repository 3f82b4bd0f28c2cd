"""One ablation variant: its config, the closest paper row and its results beside it."""

import numpy as np
import pytest

from smdnets.engine import experiments
from smdnets.engine.config import config_hash, get_preset
from smdnets.paper.tables import ablation, reported
from smdnets.paper.tables import synthetic as synthetic_tables


def test_ablation_default_is_the_table2_rho10_run():
    config, row = ablation.ablation_config(profile="tiny")
    preset = get_preset("psm-bimodal-dda10", "tiny")
    assert config.preset == "psm-bimodal-dda10"
    assert config_hash(config, scope="train") == config_hash(preset, scope="train")
    assert (row.table, row.variant, row.backbone) == ("table2", "dda rho=10", "psm")
    assert row.differences == (synthetic_tables.PROFILE_NOTES["tiny"],)  # nothing but the profile


@pytest.mark.parametrize(
    ("kw", "preset", "table", "variant", "diff"),
    [
        ({"rho": 20}, "psm-bimodal-dda20", "table2", "dda rho=20", None),
        ({"rho": 15}, None, "table2", "dda rho=10", "rho 15 here, 10"),
        ({"sampling": "random", "rho": 20}, "psm-bimodal-random", "table2", "random", "unused"),
        ({"output": "unimodal"}, None, "table1", "dim2 unimodal", "sampling 'dda' here"),
        ({"gt_resolution": "low"}, "psm-bimodal-dda10-lowres-gt", "table3",
         "eval 3840x2160 / train 960x540", None),
        ({"backbone": "hsm"}, "hsm-bimodal-dda10", "table4", "+Ours", None),
        ({"backbone": "hsm", "mode": "active", "sampling": "random"},
         "hsm-active-bimodal-random", "table1", "dim5 bimodal", None),
        ({"backbone": "unet", "output": "disparity", "sampling": "random"},
         "unet-disparity-random", "table1", "dim1 disparity (L1)", None),
    ],
)  # fmt: skip
def test_ablation_closest_row(kw, preset, table, variant, diff):
    config, row = ablation.ablation_config(profile="cpu", **kw)
    assert (row.table, row.variant) == (table, variant)
    if preset is not None:
        assert config.preset == preset
        ref = get_preset(preset, "cpu")
        assert config_hash(config, scope="train") == config_hash(ref, scope="train")
    else:
        assert config.preset.startswith("ablation-")
    if diff is not None:
        assert any(diff in d for d in row.differences), row.differences
    # the closest row exists in the paper's numbers
    assert len(reported.paper_rows(table, variant=variant, backbone=row.backbone)) > 0


def test_ablation_steps_seed_root_and_bad_values(tmp_path):
    config, row = ablation.ablation_config(profile="tiny", seed=3, steps=5, data_root=str(tmp_path))
    assert (config.optim.seed, config.optim.steps, config.data.root) == (3, 5, str(tmp_path))
    assert any("5 training steps here, the profile's 20" in d for d in row.differences)
    with pytest.raises(ValueError, match="backbone must be one of"):
        ablation.ablation_config(backbone="resnet", profile="tiny")
    with pytest.raises(ValueError, match="rho must be an int"):
        ablation.ablation_config(rho=-1, profile="tiny")


@pytest.mark.slow
def test_ablation_run_beside_its_paper_row(tmp_path):
    config, row = ablation.ablation_config(profile="tiny", rho=20, steps=2)
    run = experiments.run(config, runs_dir=tmp_path, progress=False)
    results = ablation.ablation_results(run, row)
    assert set(results["metric"]) == set(synthetic_tables.METRICS)
    assert np.isfinite(results["value"]).all() and (results["n_images"] > 0).all()
    wide = reported.side_by_side(results, row.table, metrics=synthetic_tables.METRICS)
    assert wide.index.tolist() == [("in-domain", "binocular", "psm", "dda rho=20")]
    assert wide[("SEE3_avg", "paper")].item() == pytest.approx(1.30)
    text = ablation.describe_ablation(config, row, results)
    assert "dda rho=20" in text and "2 steps" in text
