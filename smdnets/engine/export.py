"""Export the dense predictor for deployment: ONNX (onnxruntime, TensorRT, ...) and
``torch.export`` programs.

:class:`DensePredictor` is an SMD model at one input size and one output grid as a plain
``nn.Module``: the backbone runs on the pair, the head is queried at the centre of every output
pixel (in input px, the package's half-pixel convention, :mod:`smdnets.query`) in one call, and
the outputs are the disparity (the mode of Eq. 6, input px) and the mixture's maps (``mu1``,
``mu2``, ``b1``, ``b2``, ``pi`` for a bimodal head), each ``(B, H_out, W_out)``. Unlike
:meth:`smdnets.model.SMDNet.predict` it queries every point at once (memory grows with the
output size: export the grid you deploy) and checks nothing at run time (the caller feeds
finite images of the exported size in [0, 1]). :func:`export_onnx` and :func:`export_program`
write the file atomically; ``smdnets export`` is the command line.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from smdnets.files import atomic_write_bytes

__all__ = ["OUTPUTS", "DensePredictor", "export_onnx", "export_program", "load_program"]

#: The output maps of each head output.
OUTPUTS = {
    "bimodal": ("disparity", "mu1", "mu2", "b1", "b2", "pi"),
    "unimodal": ("disparity", "b"),
    "disparity": ("disparity",),
}


class DensePredictor(nn.Module):
    """An SMD model's dense prediction at a fixed input size and output grid.

    Args:
        model: a :class:`smdnets.model.SMDNet` (in eval mode) whose head predicts points.
        in_size: (h, w) of the input images (input px).
        out_size: (H, W) of the output grid (output px; any size, non-integer factors too).
    """

    def __init__(self, model, *, in_size, out_size) -> None:
        super().__init__()
        self.model = model.eval()
        (h, w), (H, W) = (int(v) for v in in_size), (int(v) for v in out_size)
        self.in_size, self.out_size = (h, w), (H, W)
        self.output = model.head.output
        ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
        coords = torch.stack([xs * (w / W), ys * (h / H)], dim=-1).reshape(1, -1, 2)
        self.register_buffer("coords", coords, persistent=False)

    @property
    def output_names(self) -> tuple[str, ...]:
        return OUTPUTS[self.output]

    def forward(self, left: Tensor, right: Tensor | None = None) -> tuple[Tensor, ...]:
        """The output maps of :data:`OUTPUTS` (disparity first), each ``(B, H_out, W_out)``.

        Args:
            left, right: ``(B, C, h, w)`` images in [0, 1] of the exported size (``right`` None
                for a monocular model).
        """
        from smdnets.mixture import mode
        from smdnets.query import sample_features

        feats, padded = self.model._features(left, right)
        params = self.model.head(sample_features(feats, self.coords, padded, check=False))
        shape = (left.shape[0], *self.out_size)
        if self.output == "bimodal":
            maps = (mode(params), params.mu1, params.mu2, params.b1, params.b2, params.pi)
        elif self.output == "unimodal":
            maps = (params.mu1, params.b1)
        else:
            maps = (params.mu1,)
        return tuple(m.reshape(shape) for m in maps)


def _example(model, in_size, batch: int = 1) -> tuple[Tensor, ...]:
    """Example inputs: ``(left, right)``, or ``(left,)`` for a monocular model."""
    h, w = in_size
    c = model.backbone.in_channels
    left = torch.rand(batch, c, h, w)
    return (left,) if model.backbone.mode == "monocular" else (left, torch.rand(batch, c, h, w))


def _predictor(model, in_size, out_size, method: str) -> DensePredictor:
    if method != "smd":
        raise ValueError(
            f"a model of method {method!r} predicts with its backbone's own output, "
            "not its SMD head: only SMD models export a dense predictor"
        )
    return DensePredictor(model, in_size=in_size, out_size=out_size).eval()


def export_program(model, path, *, in_size, out_size, method: str = "smd") -> Path:
    """Write ``model``'s :class:`DensePredictor` as a ``torch.export`` program (``.pt2``,
    ``torch.export.load``); ``method``: the run's (:func:`smdnets.engine.config.predict_method`).
    Returns the path."""
    import io

    predictor = _predictor(model, in_size, out_size, method)
    with torch.no_grad():
        program = torch.export.export(predictor, _example(model, in_size), strict=False)
    buf = io.BytesIO()
    torch.export.save(program, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_program(path):
    """The module of a program written by :func:`export_program` (call it on a pair)."""
    return torch.export.load(str(path)).module()


def export_onnx(model, path, *, in_size, out_size, method: str = "smd", opset: int = 18) -> Path:
    """Write ``model``'s :class:`DensePredictor` as ONNX (inputs ``left`` and, for a two-view
    model, ``right``; outputs named as :data:`OUTPUTS`); needs the ``onnx`` and ``onnxscript``
    packages (``pip install smdnets[export]``). Returns the path."""
    import tempfile

    try:
        import onnxscript  # noqa: F401  (torch.onnx's exporter needs it)
    except ImportError as err:
        raise ImportError(
            "ONNX export needs onnx and onnxscript: pip install onnx onnxscript "
            "(or smdnets[export])"
        ) from err
    predictor = _predictor(model, in_size, out_size, method)
    example = _example(model, in_size)
    names = ["left", "right"][: len(example)]
    path = Path(path)
    with tempfile.TemporaryDirectory(dir=path.parent if path.parent.exists() else None) as tmp:
        out = Path(tmp) / "model.onnx"
        with torch.no_grad():
            torch.onnx.export(
                predictor,
                example,
                str(out),
                dynamo=True,
                opset_version=opset,
                input_names=names,
                output_names=list(predictor.output_names),
                external_data=False,
            )
        return atomic_write_bytes(path, out.read_bytes())
