"""Export of the dense predictor: ONNX run by onnxruntime and a torch.export program, both
against eager PyTorch (the same module, and SMDNet.predict as users call it)."""

import numpy as np
import pytest
import torch

from smdnets.engine.builders import build_model
from smdnets.engine.config import get_preset
from smdnets.engine.export import DensePredictor, export_onnx, export_program, load_program

#: Stated tolerances (input px): the torch.export program against the eager module (the same
#: kernels), the ONNX graph run by onnxruntime (other kernels: float32 rounding, measured up to
#: 1.9e-4 px on maps of up to 64 px), and the eager module (one head call, batch norm in the
#: graph) against SMDNet.predict (chunked, batch norm folded into the convolutions).
TOL_EXPORT, TOL_ONNX, TOL_PREDICT = 1e-4, 1e-3, 1e-3


def _model(preset: str, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(get_preset(preset, "tiny")).eval()


def _pair(model, size=(32, 64), seed=1):
    g = torch.Generator().manual_seed(seed)
    c = model.backbone.in_channels
    views = [torch.rand(1, c, *size, generator=g) for _ in range(2)]
    return views[:1] if model.backbone.mode == "monocular" else views


@pytest.mark.parametrize("preset", ["unet-bimodal-random", "psm-bimodal-dda10",
                                    "unet-mono-unimodal-random"])  # fmt: skip
def test_torch_export_program_matches_eager(preset, tmp_path):
    model = _model(preset)
    views = _pair(model)
    out_size = (48, 80)  # a non-integer factor (1.5 x 1.25)
    path = export_program(model, tmp_path / "m.pt2", in_size=(32, 64), out_size=out_size)
    with torch.no_grad():
        eager = DensePredictor(model, in_size=(32, 64), out_size=out_size)(*views)
        got = load_program(path)(*views)
        maps = model.predict(*views, out_size=out_size) if len(views) == 2 else \
            model.predict(views[0], None, out_size=out_size)  # fmt: skip
    assert len(got) == len(eager) and got[0].shape == (1, *out_size)
    for a, b in zip(got, eager):
        assert float((a - b).abs().max()) <= TOL_EXPORT
    predicted = torch.as_tensor(np.asarray(maps["disparity"])).reshape(1, *out_size)
    assert float((eager[0] - predicted).abs().max()) <= TOL_PREDICT


@pytest.mark.slow
def test_onnx_runs_in_onnxruntime_like_eager(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    model = _model("psm-bimodal-dda10")
    views = _pair(model)
    path = export_onnx(model, tmp_path / "m.onnx", in_size=(32, 64), out_size=(64, 128))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["left", "right"]
    assert [o.name for o in session.get_outputs()] == ["disparity", "mu1", "mu2", "b1", "b2",
                                                       "pi"]  # fmt: skip
    got = session.run(None, {"left": views[0].numpy(), "right": views[1].numpy()})
    with torch.no_grad():
        eager = DensePredictor(model, in_size=(32, 64), out_size=(64, 128))(*views)
    for a, b in zip(got, eager):
        assert np.abs(a - b.numpy()).max() <= TOL_ONNX


def test_a_baseline_model_is_refused_and_the_cli_checks_its_file(tmp_path, capsys):
    from smdnets.cli import main

    with pytest.raises(ValueError, match="only SMD models export"):
        export_program(_model("psm-original"), tmp_path / "x.pt2", in_size=(32, 64),
                       out_size=(32, 64), method="original")  # fmt: skip
    out = tmp_path / "shipped.pt2"
    assert main(["export", "--in-size", "32x64", "--scale", "2", "--format", "torch",
                 "--out", str(out)]) == 0  # fmt: skip
    line = capsys.readouterr().out
    assert out.is_file() and "output 64x128" in line and "max |disparity - eager|" in line
    diff = float(line.rsplit(": ", 1)[1].split()[0])
    assert diff <= TOL_EXPORT
