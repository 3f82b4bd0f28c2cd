"""Benchmark runner of ``smdnets bench``: timing and memory helpers, tables, CSV files.

The benchmarks themselves live in :mod:`smdnets.bench.model`, :mod:`smdnets.bench.predict`,
:mod:`smdnets.bench.data`, :mod:`smdnets.bench.kernels` and :mod:`smdnets.bench.backbones` (one
function per benchmark, see :data:`BENCHMARKS`; shared helpers in :mod:`smdnets.bench.common`).
Every benchmark returns a table that is printed and written to
``<out_dir>/<name>.csv``; notes (what was measured, how) go to ``<out_dir>/<name>.txt``,
its
provenance (machine, git commit and dirty flag, mode, command, wall time) to
``<out_dir>/<name>.json`` and the machine description of the last run to
``<out_dir>/machine.json``. In a source checkout the default folder is ``book/bench`` (committed:
the book's performance page renders from it; ``make bench`` refreshes it).

Measurement rules (the machine is shared and noisy):

- times are medians of repeated runs after a warm-up call (:func:`time_calls`); alternatives
  that are compared are run *interleaved* (A, B, A, B, ...) by :func:`interleave`, so a burst of
  load from another process hits both, and their ratio is taken within one run;
- peak memory is measured in a FRESH child process per configuration
  (:func:`~smdnets.engine.measure.run_child`), so that allocator caches and earlier peaks of
  other configurations cannot contaminate it. The
  child samples its own anonymous resident memory (``RssAnon`` of ``/proc/self/status``, i.e.
  heap and tensors, NOT pages of memory-mapped output files) in a background thread
  (:class:`PeakRSS`) and also reports ``ru_maxrss`` (high-water mark of all resident pages,
  including the mapped output pages it wrote).

Nothing here asserts a timing; tests only check that the tables have the documented columns.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd
import torch

from smdnets.engine.measure import write_csv
from smdnets.files import atomic_write_text

__all__ = [
    "BENCHMARKS",
    "BenchContext",
    "default_out_dir",
    "git_state",
    "interleave",
    "machine_info",
    "run_benchmarks",
    "summarize",
    "time_calls",
]

#: Benchmark name -> ``module:function`` that runs it (run in this order).
BENCHMARKS = {
    "head": "smdnets.bench.model:bench_head",
    "predict": "smdnets.bench.predict:bench_predict",
    "train_gt": "smdnets.bench.model:bench_train_gt",
    "sampling": "smdnets.bench.data:bench_sampling",
    "data": "smdnets.bench.data:bench_data",
    "e2e": "smdnets.bench.model:bench_e2e",
    "backbones": "smdnets.bench.backbones:bench_backbones",
    "kernels": "smdnets.bench.kernels:bench_kernels",
    "train_profile": "smdnets.bench.train_profile:bench_train_profile",
    "full_predict": "smdnets.bench.fullwidth:bench_full_predict",
    "full_train": "smdnets.bench.fullwidth:bench_full_train",
    "precision": "smdnets.bench.precision:bench_precision",
    "predict_isa": "smdnets.bench.predict_isa:bench_predict_isa",
}

_ROOT = Path(__file__).resolve().parents[2]
#: Where the book's performance page reads the benchmark files (relative to the repository).
BOOK_BENCH_DIR = "book/bench"


def default_out_dir() -> Path:
    """``<repository>/book/bench`` in a source checkout (the committed figures of the book's
    performance page), else ``bench_results`` in the working directory."""
    if (_ROOT / "book" / "_toc.yml").is_file() and (_ROOT / "smdnets").is_dir():
        return _ROOT / BOOK_BENCH_DIR
    return Path("bench_results")


def git_state(root: Path | None = None) -> dict:
    """``{"commit": sha or None, "dirty": bool or None}`` of the source checkout.

    ``dirty`` ignores untracked files and the benchmark folder itself (a run writes it).

    Args:
        root: the repository (default: the one holding this package).
    """
    root = _ROOT if root is None else Path(root)

    def git(*args) -> str | None:
        try:
            proc = subprocess.run(
                ["git", "-C", str(root), *args],
                capture_output=True,
                text=True,
                timeout=30,
                check=False,
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return proc.stdout if proc.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = git(
        "status", "--porcelain", "--untracked-files=no", "--", ".", f":(exclude){BOOK_BENCH_DIR}"
    )
    return {"commit": commit.strip(), "dirty": None if status is None else bool(status.strip())}


@dataclass
class BenchContext:
    """Settings shared by the benchmarks.

    Args:
        quick: smaller sizes and fewer repeats (``smdnets bench --quick``: a few minutes on 2
            cores for all benchmarks).
        smoke: tiny sizes, one repeat (tests only; the figures mean nothing).
        out_dir: folder of the CSV files.
        threads: torch intra-op threads (also used by child processes).
    """

    quick: bool = False
    smoke: bool = False
    out_dir: Path = Path("bench_results")
    threads: int = field(default_factory=torch.get_num_threads)

    def pick(self, full, quick, smoke=None):
        """The value of a parameter for this mode (``smoke`` falls back to ``quick``)."""
        if self.smoke:
            return quick if smoke is None else smoke
        return quick if self.quick else full

    @property
    def mode(self) -> str:
        return "smoke" if self.smoke else "quick" if self.quick else "full"


# ---------------------------------------------------------------------------------------------
# Machine


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """Date, CPU model, core/thread counts, load average, library versions."""
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem = float("nan")
    return {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": _cpu_model(),
        "logical_cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "memory_gib": round(mem, 1),
        "loadavg_1_5_15": [round(v, 2) for v in load],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


# ---------------------------------------------------------------------------------------------
# Timing


def time_calls(fn: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
    """Wall-clock seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, int(repeats))):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def interleave(
    fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 1
) -> dict[str, list[float]]:
    """Time several alternatives in rounds (A, B, A, B, ...): ratios robust to load bursts."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(max(1, int(repeats))):
        for k, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - start)
    return times


def summarize(times: Sequence[float]) -> dict:
    """``median_s``, ``min_s`` and ``repeats`` of a list of timings."""
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": len(times)}


# ---------------------------------------------------------------------------------------------
# Output


def _fmt(v) -> str:
    if isinstance(v, float):
        if v != v:  # NaN
            return "-"
        a = abs(v)
        if a == 0:
            return "0"
        if a >= 1e5 or a < 1e-3:
            return f"{v:.3g}"
        if a >= 100:
            return f"{v:.0f}"
        if a >= 10:
            return f"{v:.1f}"
        return f"{v:.3g}"
    return str(v)


def format_table(df: pd.DataFrame, columns: Sequence[str] | None = None) -> str:
    """Plain-text table with compact number formatting."""
    view = df if columns is None else df[[c for c in columns if c in df.columns]]
    return view.to_string(index=False, formatters={c: _fmt for c in view.columns})


def run_benchmarks(
    quick: bool = False,
    only: Sequence[str] | None = None,
    out_dir: str | os.PathLike | None = None,
    *,
    smoke: bool = False,
    threads: int | None = None,
    verbose: bool = True,
) -> dict[str, pd.DataFrame]:
    """Run the benchmarks, print one table each and write ``<out_dir>/<name>.csv/.txt/.json``.

    Args:
        quick: reduced sizes and repeats (a few minutes on 2 cores in total).
        only: names of benchmarks to run (default all): see :data:`BENCHMARKS`.
        out_dir: folder of the CSV/notes/provenance files (created); default
            :func:`default_out_dir`.
        smoke: minimal sizes for tests (figures meaningless).
        threads: torch threads (default: the current setting).
        verbose: print the tables.

    Returns:
        benchmark name -> its table.
    """
    import importlib

    from smdnets.bench import common as bench_common

    names = list(BENCHMARKS) if not only else list(dict.fromkeys(only))
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; valid names are {list(BENCHMARKS)}")
    if threads is not None:
        torch.set_num_threads(int(threads))
    out_dir = default_out_dir() if out_dir is None else Path(out_dir)
    ctx = BenchContext(
        quick=quick or smoke, smoke=smoke, out_dir=out_dir, threads=torch.get_num_threads()
    )
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    command = shlex.join(
        [
            "smdnets",
            "bench",
            *(["--quick"] if quick or smoke else []),
            *[a for n in (only or []) for a in ("--only", n)],
            "--out",
            str(out_dir),
            "--threads",
            str(ctx.threads),
        ]
    )
    info = machine_info()
    info.update(mode=ctx.mode, git=git_state(), command=command)
    atomic_write_text(ctx.out_dir / "machine.json", json.dumps(info, indent=1) + "\n")
    if verbose:
        print(
            f"smdnets bench ({ctx.mode}) on {info['cpu']}, {info['torch_threads']} threads, "
            f"load {info['loadavg_1_5_15']}, {info['date']}"
        )
    results: dict[str, pd.DataFrame] = {}
    try:
        for name in names:
            start = time.perf_counter()
            started = machine_info()  # date and load average when this benchmark started
            module, function = BENCHMARKS[name].split(":")
            df, notes = getattr(importlib.import_module(module), function)(ctx)
            wall = time.perf_counter() - start
            results[name] = df
            write_csv(df, ctx.out_dir, name)
            notes = [*notes, f"wall time of this benchmark: {wall:.1f} s ({ctx.mode} mode)"]
            atomic_write_text(ctx.out_dir / f"{name}.txt", "\n".join(notes) + "\n")
            provenance = {
                "name": name,
                "mode": ctx.mode,
                "command": command,
                "threads": ctx.threads,
                "wall_s": round(wall, 1),
                "started": started["date"],
                "finished": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                "git": info["git"],
                "machine": {**started, "loadavg_at_end": machine_info()["loadavg_1_5_15"]},
            }
            atomic_write_text(ctx.out_dir / f"{name}.json", json.dumps(provenance, indent=1) + "\n")
            if verbose:
                print(f"\n== {name} ==")
                print(format_table(df, bench_common.DISPLAY.get(name)), flush=True)
                for line in notes:
                    print("  " + line)
    finally:
        bench_common.cleanup(ctx)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m smdnets.bench``: same as ``smdnets bench``."""
    import argparse

    parser = argparse.ArgumentParser(description="smdnets benchmarks (same as `smdnets bench`)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", nargs="+", action="extend", help="repeatable")
    parser.add_argument("--out", default=None, help="default: book/bench in a source checkout")
    parser.add_argument("--threads", type=int, default=None)
    a = parser.parse_args(argv)
    run_benchmarks(quick=a.quick, only=a.only, out_dir=a.out, threads=a.threads)
    return 0
