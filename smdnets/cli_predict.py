"""The ``smdnets predict`` and ``smdnets export`` subcommands: a model's dense output on image
files, and the same predictor as a deployable ONNX file or ``torch.export`` program.

:mod:`smdnets.cli` dispatches to them; :mod:`smdnets.cli_parser` holds their options.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .cli_parser import CLIError

__all__ = ["cmd_export", "cmd_predict", "parse_size"]


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` (e.g. ``2160x3840``) as (h, w) positive ints, else :class:`CLIError`."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise CLIError(f"--out-size must look like HxW (e.g. 2160x3840), got {text!r}") from err
    if h <= 0 or w <= 0:
        raise CLIError(f"--out-size must be positive, got {text!r}")
    return h, w


def cmd_predict(args) -> int:
    """``smdnets predict``: one pair, or folders / globs of pairs (one output folder each).

    Args:
        args: the parsed ``predict`` options.
    """
    from smdnets.engine.predict import find_pairs, predict_files, predict_pairs, shipped_checkpoint

    if args.scale is not None and args.out_size is not None:
        raise CLIError("--scale and --out-size conflict: give exactly one")
    if args.scale is None and args.out_size is None:
        args.scale = 1.0
    if args.scale is not None and args.scale <= 0:
        raise CLIError(f"--scale must be positive, got {args.scale}")
    if (args.focal is None) != (args.baseline is None):
        raise CLIError("--focal and --baseline go together (or use --calib)")
    if args.calib and args.focal is not None:
        raise CLIError("--calib conflicts with --focal/--baseline: give one of them")
    if not args.checkpoint:
        shipped = shipped_checkpoint()
        print(
            f"smdnets predict: no --checkpoint given, using the shipped model {shipped.name} "
            "(psm-bimodal-dda10, cpu profile), trained on the synthetic benchmark only, not "
            "on real images",
            file=sys.stderr,
        )
    options = dict(
        scale=args.scale,
        out_size=parse_size(args.out_size) if args.out_size else None,
        calib=args.calib,
        focal=args.focal,
        baseline=args.baseline,
        chunk=args.chunk,
        chunk_bytes=args.chunk_bytes,
        precision=args.precision,
        formats=tuple(f.strip() for f in args.format.split(",") if f.strip()),
    )
    many = any(Path(p).is_dir() or any(c in p for c in "*?[") for p in (args.left, args.right))
    if not many:  # one pair (a missing file is named by predict_files)
        written = predict_files(
            args.left,
            args.right,
            checkpoint=args.checkpoint,
            out_dir=args.out,
            device=args.device,
            **options,
        )
    else:  # folders or globs: one output folder per pair
        pairs = find_pairs(args.left, args.right)
        print(
            f"smdnets predict: {len(pairs)} pairs -> {Path(args.out) / '<name>'}/", file=sys.stderr
        )
        written = predict_pairs(
            pairs,
            out_dir=args.out,
            checkpoint=args.checkpoint,
            device=args.device,
            progress=not args.quiet,
            **options,
        )
    for path in written:
        print(path)
    return 0


def cmd_export(args) -> int:
    """``smdnets export``: the dense predictor of a checkpoint as ONNX or a torch.export
    program, checked against eager PyTorch on a random pair before it is reported.

    Args:
        args: the parsed ``export`` options.
    """
    import torch

    from smdnets.engine.config import predict_method
    from smdnets.engine.export import DensePredictor, export_onnx, export_program, load_program
    from smdnets.engine.predict import load_model_from_checkpoint

    if (args.scale is None) == (args.out_size is None):
        raise CLIError("give exactly one of --scale and --out-size")
    in_size = parse_size(args.in_size)
    model, config = load_model_from_checkpoint(args.checkpoint, "cpu")
    out_size = model.output_size(
        in_size, parse_size(args.out_size) if args.out_size else None, args.scale
    )
    method = predict_method(config)
    write = export_onnx if args.format == "onnx" else export_program
    path = write(model, args.out, in_size=in_size, out_size=out_size, method=method)
    # the file against eager PyTorch on a random pair of the exported size
    c = model.backbone.in_channels
    views = [
        torch.rand(1, c, *in_size) for _ in range(1 if model.backbone.mode == "monocular" else 2)
    ]
    with torch.no_grad():
        eager = DensePredictor(model, in_size=in_size, out_size=out_size)(*views)[0]
    if args.format == "onnx":
        import onnxruntime

        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        feeds = {i.name: v.numpy() for i, v in zip(session.get_inputs(), views)}
        got = torch.from_numpy(session.run(None, feeds)[0])
    else:
        with torch.no_grad():
            got = load_program(path)(*views)[0]
    diff = float((got - eager).abs().max())
    print(
        f"{path}: {args.format}, input {in_size[0]}x{in_size[1]}, output "
        f"{out_size[0]}x{out_size[1]}; max |disparity - eager| on a random pair: {diff:.3g} px"
    )
    return 0
