"""Command line: ``smdnets train | evaluate | predict | bench | store | plan`` (also
``python -m smdnets``).

Thin over :mod:`smdnets.engine.experiments`, :mod:`smdnets.model` and :mod:`smdnets.bench.runner`.
Errors are printed as one line naming the problem and the exit status is non-zero; ``--debug`` shows
the traceback instead. Repeatable options accumulate (``--set a=1 --set b=2`` is ``--set a=1 b=2``);
a ``--set`` key given twice is an error. ``smdnets`` alone prints the help and exits 0. A warning
of the run store (a cached file that fails its check and is recomputed) is one line on stderr.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path

from .cli_parser import CLIError, build_parser
from .cli_predict import cmd_export, cmd_predict

__all__ = ["CLIError", "build_parser", "main", "parse_overrides"]


@contextmanager
def _stores(args):
    """Point the run and data stores at ``--runs-dir`` / ``--data-dir`` for one command.

    The variables are restored afterwards, so ``main`` called in-process (tests, notebooks)
    leaves the caller's environment as it was.
    """
    changes = {
        "SMDNETS_RUNS": getattr(args, "runs_dir", None),
        "SMDNETS_DATA": getattr(args, "data_dir", None),
    }
    saved = {k: os.environ.get(k) for k in changes}
    try:
        for key, value in changes.items():
            if value:
                os.environ[key] = str(Path(value).resolve())
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """The ``--set`` items as ``{key: value}``, in the order given.

    Args:
        items: ``KEY=VALUE`` strings, all ``--set`` occurrences together.
    Raises:
        CLIError: an item without ``=``, or a key given twice (the error names the key).
    """
    from smdnets.engine.config import parse_set

    out: dict[str, str] = {}
    for item in items or []:
        try:
            ((key, value),) = parse_set([item]).items()
        except ValueError as err:
            raise CLIError(str(err)) from None
        if key in out:
            raise CLIError(
                f"--set {key} given twice ({key}={out[key]} and {key}={value}); give each key once"
            )
        out[key] = value
    return out


def _shown(data: dict, key: str) -> str:
    """The value of dotted ``key`` in a config dict (:func:`smdnets.engine.config.to_dict`).

    Args:
        data: a config as a nested dict (e.g. a run's ``config.json``).
        key: a dotted key such as ``optim.steps`` (or ``preset`` / ``profile``).
    """
    section, _, name = key.partition(".")
    value = data.get(section, {}).get(name) if name else data.get(section)
    if isinstance(value, list):
        return ",".join(map(str, value))
    return str(value)


def _stored_differences(run_dir: Path, requested: dict, keys: list[str]) -> list[str]:
    """``key=value`` of the stored run's ``config.json`` for each of ``keys`` that differs.

    Args:
        run_dir: a finished run directory.
        requested: the requested config as a dict.
        keys: the dotted keys to compare.
    """
    try:
        stored = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return []
    return [f"{k}={_shown(stored, k)}" for k in keys if _shown(stored, k) != _shown(requested, k)]


def _print_state(state: str, run_dir: Path, config, requested: dict, overrides: dict) -> None:
    """The line ``smdnets train`` prints for the training's decision (``new``, ``resume`` or
    ``cached``), and for a cached run the stored values of overridden non-result keys.

    Args:
        state: the decision of :func:`smdnets.engine.train.fit`.
        run_dir: the run directory.
        config: the requested config; ``requested``: it as a dict.
        overrides: the ``--set`` keys and values.
    """
    from smdnets.engine.config import NON_RESULT_KEYS

    if state == "cached":
        print(
            "cached run, not retrained: the store holds a finished run of this training "
            "config; to train it afresh, use another store (--runs-dir DIR or "
            "SMDNETS_RUNS=DIR) or delete the run directory"
        )
        outside = [k for k in overrides if k in NON_RESULT_KEYS]
        differ = _stored_differences(run_dir, requested, outside)
        if differ:
            print(
                f"note: the stored run was trained with {', '.join(differ)}; these keys only "
                "change how a run trains, not its weights, so they are not part of the run "
                "key and make no new run"
            )
    elif state == "resume":
        print(f"resuming the unfinished run ({config.optim.steps} steps in all)")
    else:
        print(f"training {config.optim.steps} steps")
    sys.stdout.flush()


def cmd_train(args) -> int:
    """``smdnets train``: print the run directory and overrides, then train and evaluate.

    Args:
        args: the parsed ``train`` options.
    """
    from smdnets.engine.config import to_dict
    from smdnets.engine.experiments import resolve, run, run_dir_for

    overrides = parse_overrides(args.set)
    with _stores(args):
        if args.config:  # a stored run's config, as it trained
            from smdnets.engine.config import from_dict

            try:
                stored = from_dict(json.loads(Path(args.config).read_text()))
            except (OSError, ValueError, TypeError) as err:
                raise CLIError(
                    f"--config {args.config}: not a readable config.json ({err})"
                ) from None
            if args.profile is not None and args.profile != stored.profile:
                raise CLIError(
                    f"--profile {args.profile} conflicts with the config's profile "
                    f"{stored.profile!r}"
                )
            config = resolve(stored, None, overrides or None)
        else:
            config = resolve(args.preset, args.profile, overrides or None)
        run_dir = run_dir_for(config)
        requested = to_dict(config)
        applied = ", ".join(f"{k}={_shown(requested, k)}" for k in overrides)
        print(f"run directory: {run_dir}")
        print(f"overrides: {applied or 'none'}")

        def report(state: str) -> None:
            """Say what the training decided (:func:`smdnets.engine.session.run_state`)."""
            _print_state(state, run_dir, config, requested, overrides)

        parents = Path(args.parent_runs_dir).resolve() if args.parent_runs_dir else None
        result = run(
            config,
            evaluate=not args.no_eval,
            progress=not args.quiet,
            init_runs_dir=parents,
            on_state=report,
        )
    print(f"run: {result.dir}")
    for key, metrics in result.metrics.items():
        shown = {k: round(v, 3) for k, v in metrics.items() if k in ("SEE3_avg", "EPE_avg")}
        print(f"{key}: {shown}")
    return 0


def cmd_evaluate(args) -> int:
    """``smdnets evaluate``: one evaluation of a trained run directory (cached), printed.

    Args:
        args: the parsed ``evaluate`` options.
    """
    from smdnets.engine.experiments import Run
    from smdnets.engine.store_readers import read_config

    run_dir = Path(args.run_dir)
    if not (run_dir / "config.json").is_file():
        raise CLIError(f"{run_dir} is not a run directory (no config.json); train one first")
    if not (run_dir / "checkpoint.pt").is_file():
        raise CLIError(f"{run_dir} has no checkpoint.pt; finish training with 'smdnets train'")
    config = read_config(run_dir)  # config.json or checkpoint.pt failing: names the fix
    with _stores(args):
        metrics = Run(dir=run_dir, config=config).evaluate(
            split=args.split,
            postprocess=args.postprocess,
            resolution=args.resolution,
            force=args.force,
            progress=not args.quiet,
        )
    print(json.dumps({k: v for k, v in metrics.items()}, indent=2))
    return 0


def cmd_bench(args) -> int:
    """``smdnets bench``: run the benchmarks (``--only`` names accumulate).

    Args:
        args: the parsed ``bench`` options.
    """
    if args.gpu:
        from smdnets.bench.gpu_check import main as gpu_main

        return gpu_main(quick=args.quick)
    from smdnets.bench.runner import run_benchmarks

    run_benchmarks(quick=args.quick, only=args.only, out_dir=args.out, threads=args.threads)
    return 0


def cmd_store_verify(args) -> int:
    """``smdnets store verify``: one line per problem of the run store; 1 if any is left.

    Args:
        args: the parsed ``store verify`` options.
    """
    from smdnets.engine.experiments import runs_root
    from smdnets.engine.verify import verify

    lines, left = verify(runs_root(args.runs_dir), repair=args.repair)
    print("\n".join(lines))
    return 1 if left else 0


def _parse_seeds(text: str | None) -> tuple[int, ...] | None:
    """The ``--seeds`` option as integers (None when not given).

    Args:
        text: e.g. ``0,1,2``.
    """
    from smdnets.paper.tables.seeds import parse_seeds

    if text is None:
        return None
    try:
        return parse_seeds(text, source="--seeds")
    except ValueError as err:
        raise CLIError(str(err)) from None


def cmd_plan(args) -> int:
    """``smdnets plan``: the book build's trainings and evaluations as command lines.

    Args:
        args: the parsed ``plan`` options.
    """
    from smdnets.engine.config import resolve_profile
    from smdnets.paper.reference.schedule import plan_commands

    def log(line: str) -> None:  # stdout is the plan
        print(line, file=sys.stderr)

    seeds = _parse_seeds(args.seeds)
    with _stores(args):
        lines = plan_commands(
            profile=resolve_profile(args.profile),
            seeds=seeds,
            runs_dir=args.runs_dir,
            data_dir=args.data_dir,
            log=log,
        )
    if args.json:
        print(json.dumps(lines, indent=2))
    else:
        print("\n".join(line["command"] for line in lines))
    return 0


#: Commands whose numbers must agree bit for bit across machines (they train, evaluate or
#: check stored runs): PyTorch's CPU kernels are pinned to AVX2 for them. ``predict`` and
#: ``bench`` use the machine's own kernels (``SMDNETS_CPU_ISA=avx2`` pins them too).
PINNED_COMMANDS = frozenset({"train", "evaluate", "store", "plan", "reproduce"})

#: ``handler`` (set by each subcommand of :func:`smdnets.cli_parser.build_parser`) -> its function
HANDLERS = {
    "train": cmd_train,
    "evaluate": cmd_evaluate,
    "predict": cmd_predict,
    "export": cmd_export,
    "bench": cmd_bench,
    "store_verify": cmd_store_verify,
    "plan": cmd_plan,
}


def _one_line_warning(command: str, show):
    """A ``warnings.showwarning`` that prints the run store's warnings as one line."""

    def showwarning(message, category, filename, lineno, file=None, line=None):
        from smdnets.engine.store import StoreWarning

        if issubclass(category, StoreWarning):
            print(f"smdnets {command}: warning: {message}", file=sys.stderr)
        else:
            show(message, category, filename, lineno, file, line)

    return showwarning


def main(argv: list[str] | None = None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Args:
        argv: the arguments after ``smdnets``.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return _dispatch(argv)
    except BrokenPipeError:
        # the reader of stdout left (``smdnets reproduce --status | head``): not an error of
        # the command; stdout goes to /dev/null so that the interpreter's final flush is quiet
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by the pipe


def _dispatch(argv: list[str]) -> int:
    """The subcommand of ``argv`` run, with one-line errors (see :func:`main`)."""
    if argv[:1] == ["reproduce"]:  # its own parser (smdnets.paper.reference.reproduce)
        from smdnets.paper.reference.reproduce import main as reproduce_main

        return reproduce_main(argv[1:])
    if argv[:1] == ["convert"]:  # its own parser (smdnets.engine.convert)
        from smdnets.engine.convert import main as convert_main

        return convert_main(argv[1:], prog="smdnets convert")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # plain ``smdnets``: the help, as with -h
        parser.print_help()
        return 0
    from smdnets.engine.runtime import CPU_ISA_ENV, pin_cpu_isa

    if args.command in PINNED_COMMANDS or os.environ.get(CPU_ISA_ENV, "").lower() == "avx2":
        pin_cpu_isa()  # before any tensor op: the reference numbers' CPU kernels
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning(args.command, warnings.showwarning)
            return HANDLERS[args.handler](args)
    except KeyboardInterrupt:
        print("smdnets: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # one line for users, the traceback with --debug
        if args.debug:
            raise
        message = "; ".join(line.strip() for line in str(err).splitlines() if line.strip())
        print(f"smdnets {args.command}: error: {message or type(err).__name__}", file=sys.stderr)
        return 2 if isinstance(err, CLIError) else 1


if __name__ == "__main__":
    raise SystemExit(main())
