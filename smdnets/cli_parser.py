"""The ``smdnets`` command line's argument parser: every subcommand and option, with its help.

:mod:`smdnets.cli` runs the commands; each subcommand here sets ``handler``, the name of the
``cmd_<handler>`` function there that runs it. :class:`CLIError` is a usage problem found
after parsing (exit status 2).
"""

from __future__ import annotations

import argparse

from . import __version__

__all__ = ["CLIError", "build_parser"]


class CLIError(Exception):
    """A usage problem reported on one line (exit status 2)."""


DESCRIPTION = (
    "SMD-Nets (Stereo Mixture Density Networks, CVPR 2021): train, evaluate, predict, bench; "
    "check the run store; plan the book build's trainings; convert the official weights."
)
EPILOG = "Run 'smdnets COMMAND --help' for the options of each command."
TRAIN_DESCRIPTION = (
    "Train a preset (unless the run store holds it already) and evaluate it. Before training it "
    "prints the run directory and the overrides applied. A run is keyed by what determines the "
    "trained weights: when the store holds a finished run of the same training config it says "
    "'cached run, not retrained'; to train afresh use another store (--runs-dir) or delete the "
    "run directory."
)
STORE_VERIFY_DESCRIPTION = (
    "Check every run of a run store, like git fsck: each file parses (JSON, CSV columns, the "
    "per-image rows each evaluation needs, a whole checkpoint archive) and matches the size and "
    "sha256 in the run's manifest.json when there is one. One line per problem, exit status 1 "
    "if any. A failing derived file (metrics.json, per_image.csv, timings.json, summary.json, "
    "...) is a cache miss, recomputed on next use; --repair deletes it. A failing primary file "
    "(config.json, checkpoint.pt) is never deleted: restore it, or delete the run directory to "
    "retrain."
)
PLAN_DESCRIPTION = (
    "Print every training and evaluation the book build would run (smdnets.paper.reference."
    "schedule.plan_commands), one smdnets command per line in dependency order (KITTI fine-tunings "
    "after their parents), to run elsewhere (a SLURM array, GNU parallel) into one run store "
    "that the book build then reads without retraining. Table 5's KITTI evaluations are left "
    "to the book build."
)


def _add_train(sub, common) -> None:
    """The ``train`` subcommand's options."""
    p = sub.add_parser(
        "train",
        parents=[common],
        help="train (if needed) and evaluate a preset; cached in the run store",
        description=TRAIN_DESCRIPTION,
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--preset", help="a paper row, e.g. psm-bimodal-dda10")
    source.add_argument(
        "--config",
        help="a stored run's config.json: train that config again "
        "(e.g. in another store); --set still applies",
    )
    p.add_argument(
        "--profile", default=None, help="tiny | cpu | paper (default $SMDNETS_PROFILE or cpu)"
    )
    p.add_argument(
        "--set",
        nargs="+",
        action="extend",
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set optim.steps=1500; repeatable (--set a=1 --set "
        "b=2 is --set a=1 b=2); a key given twice is an error",
    )
    p.add_argument("--runs-dir", help="run store (default $SMDNETS_RUNS or ./runs)")
    p.add_argument("--data-dir", help="generated data store (default $SMDNETS_DATA or ./data)")
    p.add_argument(
        "--parent-runs-dir",
        help="the store in which the run of optim.init_from (a fine-tuning's parent) is found, "
        "and trained first if missing (default: the run store)",
    )
    p.add_argument("--no-eval", action="store_true", help="train only")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler="train")


def _add_evaluate(sub, common) -> None:
    """The ``evaluate`` subcommand's options."""
    p = sub.add_parser("evaluate", parents=[common], help="evaluate a trained run directory")
    p.add_argument("run_dir", help="runs/<preset>-<profile>-<hash>")
    p.add_argument("--split", help="dataset split (default: the config's test split)")
    # the predictor registry's POSTPROCESS, written out: importing it would import torch for
    # --help (tests/test_cli.py checks the two agree)
    p.add_argument(
        "--postprocess", choices=["none", "bf", "sm"], help="post-processing of the original output"
    )
    p.add_argument("--resolution", default="gt", choices=["gt", "input"], help="evaluation grid")
    p.add_argument("--data-dir", help="generated data store (default $SMDNETS_DATA or ./data)")
    p.add_argument("--force", action="store_true", help="recompute even if cached")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler="evaluate")


def _add_predict(sub, common) -> None:
    """The ``predict`` subcommand's options."""
    p = sub.add_parser(
        "predict",
        parents=[common],
        help="predict a disparity map for your own stereo pair at any resolution",
    )
    p.add_argument("left", help="left image (PNG/JPEG), or a folder / a quoted glob of them")
    p.add_argument(
        "right",
        help="right image (same size), or the matching folder / glob: "
        "pairs by file name, each written to OUT/<name>/",
    )
    p.add_argument(
        "--checkpoint", help="checkpoint.pt of a run (default: the shipped cpu-profile model)"
    )
    p.add_argument("--scale", type=float, help="output / input size factor (may be non-integer)")
    p.add_argument("--out-size", help="explicit output size HxW")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--calib", help="Middlebury/ETH3D calib.txt for a point cloud")
    p.add_argument(
        "--focal", type=float, help="focal length in input px (with --baseline) for a point cloud"
    )
    p.add_argument("--baseline", type=float, help="stereo baseline (unit of the point cloud)")
    chunks = p.add_mutually_exclusive_group()
    chunks.add_argument(
        "--chunk", type=int, default=None, help="query points per head call (or --chunk-bytes)"
    )
    chunks.add_argument(
        "--chunk-bytes",
        type=int,
        default=None,
        help="activation memory per head call in bytes (default: smdnets.query."
        "DEFAULT_CHUNK_BYTES = 64 MiB); the points per call follow from the head's widest layer",
    )
    p.add_argument(
        "--format",
        default="pfm,png",
        help="comma-separated extra formats beside disparity.npy: pfm (float, input px), png "
        "(colour preview), kitti (disparity_kitti.png: uint16 = 256 x disparity in px of the "
        "output grid, KITTI's format); default pfm,png",
    )
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--quiet", action="store_true", help="no progress bar over many pairs")
    p.add_argument(
        "--precision",
        default="float32",
        choices=["float32", "bfloat16"],
        help="bfloat16: backbone and head hidden layers in bfloat16, outputs float32; faster on "
        "CPUs with AMX / AVX512-BF16 and on CUDA, results differ by bfloat16 rounding "
        "(smdnets.precision)",
    )
    p.set_defaults(handler="predict")


def _add_bench(sub, common) -> None:
    """The ``bench`` subcommand's options."""
    p = sub.add_parser("bench", parents=[common], help="benchmarks: print tables and write CSV")
    p.add_argument("--quick", action="store_true", help="small sizes, a few minutes on 2 cores")
    p.add_argument(
        "--only",
        nargs="+",
        action="extend",
        metavar="NAME",
        help="run only this benchmark; repeatable (--only a --only b is --only a b), a name "
        "given twice runs once; an unknown name lists the valid ones",
    )
    p.add_argument(
        "--out",
        default=None,
        help="folder of the CSV/TXT/JSON files (default: book/bench in a source checkout, "
        "the figures of the book's performance page; else bench_results)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: current)")
    p.add_argument(
        "--gpu",
        action="store_true",
        help="the GPU check instead (smdnets.bench.gpu_check: AMP training it/s, 4K prediction "
        "time and memory, CUDA run-to-run tolerance; one table, <= 8 min on one H100); without "
        "CUDA it exits at once with status 3 and a one-line reason",
    )
    p.set_defaults(handler="bench")


def _add_store(sub, common) -> None:
    """The ``store`` subcommand (``store verify``)."""
    p = sub.add_parser("store", parents=[common], help="check the run store (store verify)")
    actions = p.add_subparsers(dest="action", title="actions", metavar="ACTION", required=True)
    v = actions.add_parser(
        "verify",
        parents=[common],
        help="check every file of every run, one line per problem (exit 1 if any)",
        description=STORE_VERIFY_DESCRIPTION,
    )
    v.add_argument("runs_dir", nargs="?", help="run store (default $SMDNETS_RUNS or ./runs)")
    v.add_argument(
        "--repair",
        action="store_true",
        help="delete the derived files that fail (recomputed on next use); primary files "
        "(config.json, checkpoint.pt) and records (env.json, train_log.csv) are never deleted",
    )
    v.set_defaults(handler="store_verify")


def _add_plan(sub, common) -> None:
    """The ``plan`` subcommand's options."""
    p = sub.add_parser(
        "plan",
        parents=[common],
        help="print the trainings and evaluations of the book build as smdnets commands",
        description=PLAN_DESCRIPTION,
    )
    p.add_argument(
        "--profile", default=None, help="tiny | cpu | paper (default $SMDNETS_PROFILE or cpu)"
    )
    p.add_argument(
        "--seeds", help="comma-separated training seeds, e.g. 0,1,2 (default: the profile's)"
    )
    p.add_argument("--runs-dir", help="run store (default $SMDNETS_RUNS or ./runs)")
    p.add_argument("--data-dir", help="data store written into every line (default: none)")
    p.add_argument(
        "--json",
        action="store_true",
        help="a JSON list of objects (command, preset, seed, depends_on, run_dir, jobs)",
    )
    p.set_defaults(handler="plan")


def _add_export(sub, common) -> None:
    """The ``export`` subcommand's options."""
    p = sub.add_parser(
        "export",
        parents=[common],
        help="export the dense predictor at one input size and output grid (ONNX, torch.export)",
    )
    p.add_argument(
        "--checkpoint", help="checkpoint.pt of a run (default: the shipped cpu-profile model)"
    )
    p.add_argument("--in-size", required=True, help="input size HxW (input px), e.g. 384x1248")
    p.add_argument("--scale", type=float, help="output / input size factor")
    p.add_argument("--out-size", help="explicit output size HxW")
    p.add_argument(
        "--format",
        choices=["onnx", "torch"],
        default="onnx",
        help="onnx (onnxruntime; pip install onnx onnxscript) or torch "
        "(torch.export program, .pt2)",
    )
    p.add_argument("--out", required=True, help="the file to write (.onnx or .pt2)")
    p.set_defaults(handler="export")


def _add_reproduce(sub, common) -> None:
    """The ``reproduce`` subcommand: its options are those of ``smdnets.paper.reference.reproduce``
    (:func:`smdnets.cli.main` hands them over whole)."""
    p = sub.add_parser(
        "reproduce",
        parents=[common],
        help="train the missing shards of the frozen reference plan (--status, --print, "
        "--spot-check, --certify, --gather; smdnets reproduce -h)",
        add_help=False,
    )
    p.set_defaults(handler="reproduce")


def _add_convert(sub, common) -> None:
    """The ``convert`` subcommand: its options are those of ``smdnets.engine.convert``
    (:func:`smdnets.cli.main` hands them over whole)."""
    p = sub.add_parser(
        "convert",
        parents=[common],
        help="convert an official SMD-Nets checkpoint (PSMNet or HSMNet + SMD head) for "
        "'smdnets predict --checkpoint' (smdnets convert -h)",
        add_help=False,
    )
    p.set_defaults(handler="convert")


def build_parser() -> argparse.ArgumentParser:
    """The ``smdnets`` argument parser (its subcommands set ``func``)."""
    parser = argparse.ArgumentParser(prog="smdnets", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument(
        "--version",
        action="version",
        version=f"smdnets {__version__}",
        help="print the package version and exit",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    # --debug is accepted after the subcommand too; SUPPRESS keeps the top-level value otherwise
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors"
    )
    sub = parser.add_subparsers(dest="command", title="commands", metavar="COMMAND")
    for add in (
        _add_train,
        _add_evaluate,
        _add_predict,
        _add_export,
        _add_bench,
        _add_store,
        _add_plan,
        _add_reproduce,
        _add_convert,
    ):
        add(sub, common)
    return parser
