"""The predictor registry (smdnets.engine.predictors): one predictor per method, the names
checked in one place, and the same floats as the model's own paths (untrained tiny models)."""

import numpy as np
import pytest
import torch

from smdnets import postprocess
from smdnets.engine import predictors
from smdnets.engine.builders import build_model
from smdnets.engine.config import POSTPROCESS, get_preset, override, predict_method
from smdnets.engine.predictors import (
    BFPredictor,
    OriginalPredictor,
    Prediction,
    SMDPredictor,
    SMPredictor,
    build_predictor,
    list_predictors,
    predictor_key,
    register_predictor,
    resize_nearest,
)


def _model(preset: str):
    torch.manual_seed(0)
    return build_model(get_preset(preset, "tiny")).eval()


def _pair():
    g = torch.Generator().manual_seed(1)
    left = torch.rand(1, 3, 32, 64, generator=g)
    return left, torch.roll(left, -3, dims=-1)


def test_the_registry_holds_one_predictor_per_method():
    assert list_predictors() == [("smd", "none"), ("original", "none"), ("original", "bf"),
                                 ("original", "sm")]  # fmt: skip
    classes = {
        ("smd", "none"): SMDPredictor,
        ("original", "none"): OriginalPredictor,
        ("original", "bf"): BFPredictor,
        ("original", "sm"): SMPredictor,
    }
    for (method, post), cls in classes.items():
        predictor = build_predictor(method=method, post_process=post)
        assert type(predictor) is cls
        assert (predictor.method, predictor.post_process) == (method, post)
    # the config's names are the registry's (one list)
    assert POSTPROCESS == predictors.POSTPROCESS == ("none", "bf", "sm")
    assert predictors.PREDICT_METHODS == ("smd", "original")


@pytest.mark.parametrize(
    ("method", "post", "match"),
    [
        ("smdd", "none", r"unknown method 'smdd'; valid: \['smd', 'original'\]"),
        ("original", "median", r"unknown postprocess 'median'; valid: \['none', 'bf', 'sm'\]"),
        ("smd", "bf", r"post-processing 'bf' does not apply to method 'smd'"),
    ],
)
def test_unknown_names_are_refused_naming_the_valid_ones(method, post, match):
    with pytest.raises(ValueError, match=match) as err:
        build_predictor(method=method, post_process=post)
    assert "method 'original' with post_process ['none', 'bf', 'sm']" in str(err.value)
    with pytest.raises(ValueError, match=match):
        predictor_key(method, post)


def test_options_are_checked_when_the_predictor_is_built():
    with pytest.raises(ValueError, match="applies to method='smd' only"):
        build_predictor(method="original", precision="bfloat16")
    with pytest.raises(ValueError, match="give a config or a method"):
        build_predictor()
    with pytest.raises(ValueError, match="registered already"):
        register_predictor("smd")(SMDPredictor)


def test_a_config_gives_its_method_post_processing_and_chunk():
    for preset, key in {"psm-bimodal-dda10": ("smd", "none"), "psm-original-bf": ("original", "bf"),
                        "psm-ce-sm": ("original", "sm")}.items():  # fmt: skip
        config = get_preset(preset, "tiny")
        predictor = build_predictor(config)
        assert (predictor.method, predictor.post_process) == key
        assert predictor.method == predict_method(config)
        assert predictor.chunk == config.eval.chunk and predictor.chunk_bytes is None
    config = override(get_preset("psm-original-bf", "tiny"), {"eval.chunk": 123})
    assert build_predictor(config, post_process="none").post_process == "none"
    assert build_predictor(config).chunk == 123
    assert build_predictor(config, chunk_bytes=2**20).chunk is None  # explicit options win


def test_smd_predictor_is_the_models_dense_prediction_bit_for_bit():
    model, (left, right) = _model("psm-bimodal-dda10"), _pair()
    got = build_predictor(method="smd", chunk=1000, with_entropy=True)(
        model, left, right, out_size=(64, 128)
    )
    ref = model.predict(left, right, out_size=(64, 128), chunk=1000)
    assert isinstance(got, Prediction)
    assert torch.equal(got.disparity, ref["disparity"]) and torch.equal(got.entropy, ref["entropy"])
    assert got.disparity.shape == (1, 64, 128)
    assert build_predictor(method="smd")(model, left, right, out_size=(8, 8)).entropy is None
    # preallocated maps (smdnets predict, the bench): every key given is filled
    maps = {k: np.zeros((1, 40, 90), np.float32) for k in ("disparity", "mu1", "entropy")}
    out = build_predictor(method="smd", chunk_bytes=2**20)(
        model, left, right, out_size=(40, 90), outputs=maps
    )
    ref = model.predict(left, right, out_size=(40, 90), chunk_bytes=2**20)
    assert out.disparity is maps["disparity"] and out.entropy is maps["entropy"]
    for k, v in maps.items():
        assert np.array_equal(v, ref[k].numpy()), k


def test_original_predictors_are_the_paper_protocol_bit_for_bit():
    model, (left, right) = _model("psm-original"), _pair()
    disp, logits = model.original_outputs(left, right)
    size = (64, 128)
    expected = {
        "none": disp,
        "sm": postprocess.single_modal(logits, dim=1),
        "bf": postprocess.weighted_median(disp[0], left.mean(dim=1)[0], num_labels=128)[None],
    }
    for post, at_input in expected.items():
        got = build_predictor(method="original", post_process=post)(
            model, left, right, out_size=size
        )
        assert torch.equal(got.disparity, resize_nearest(at_input, size)), post
        assert got.entropy is None
        assert got.as_dict().keys() == {"disparity"}
    maps = {"disparity": np.zeros(size, np.float32)}  # (H, W) for a batch of one
    build_predictor(method="original")(model, left, right, out_size=size, outputs=maps)
    assert np.array_equal(maps["disparity"], resize_nearest(disp, size)[0].numpy())
    with pytest.raises(ValueError, match="gives only 'disparity'"):
        build_predictor(method="original")(
            model, left, right, out_size=size, outputs={"entropy": np.zeros(size, np.float32)}
        )
