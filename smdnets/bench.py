"""Benchmark runner of ``smdnets bench``: timing and memory helpers, tables, CSV files.

The benchmarks themselves live in :mod:`smdnets.bench_model`, :mod:`smdnets.bench_predict`,
:mod:`smdnets.bench_data` and :mod:`smdnets.bench_kernels` (one function per benchmark, see
:data:`BENCHMARKS`; shared helpers in
:mod:`smdnets.bench_common`). Every benchmark returns a table that is printed and written to
``<out_dir>/<name>.csv``; notes (what was measured, how) go to ``<out_dir>/<name>.txt`` and
the machine description to ``<out_dir>/machine.json``.

Measurement rules (the machine is shared and noisy):

- times are medians of repeated runs after a warm-up call (:func:`time_calls`); alternatives
  that are compared are run *interleaved* (A, B, A, B, ...) by :func:`interleave`, so a burst of
  load from another process hits both, and their ratio is taken within one run;
- peak memory is measured in a FRESH child process per configuration (:func:`run_child`), so
  that allocator caches and earlier peaks of other configurations cannot contaminate it. The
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
import resource
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd
import torch

__all__ = [
    "BENCHMARKS",
    "BenchContext",
    "PeakRSS",
    "interleave",
    "machine_info",
    "rss_anon_bytes",
    "run_benchmarks",
    "run_child",
    "summarize",
    "time_calls",
]

#: Benchmark name -> ``module:function`` that runs it (run in this order).
BENCHMARKS = {
    "head": "smdnets.bench_model:bench_head",
    "predict": "smdnets.bench_predict:bench_predict",
    "train_gt": "smdnets.bench_model:bench_train_gt",
    "sampling": "smdnets.bench_data:bench_sampling",
    "data": "smdnets.bench_data:bench_data",
    "e2e": "smdnets.bench_model:bench_e2e",
    "kernels": "smdnets.bench_kernels:bench_kernels",
}

_RESULT_TAG = "SMDNETS_BENCH_RESULT "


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
# Memory


def _status_kib(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_anon_bytes() -> int:
    """Anonymous resident memory of this process (heap, tensors), bytes.

    Falls back to the whole RSS (``psutil``-free: ``/proc/self/status`` VmRSS, else
    ``ru_maxrss``) where RssAnon is not reported.
    """
    kib = _status_kib("RssAnon")
    if kib is None:
        kib = _status_kib("VmRSS")
    if kib is None:
        return ru_maxrss_bytes()
    return kib * 1024


def ru_maxrss_bytes() -> int:
    """High-water mark of this process's resident memory (all pages), bytes."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss if sys.platform == "darwin" else rss * 1024


class PeakRSS:
    """Context manager sampling :func:`rss_anon_bytes` in a thread; ``peak`` in bytes.

    Torch kernels release the GIL, so the sampler runs during long operators. Short spikes
    between samples (``interval`` seconds) can be missed; ``ru_maxrss`` (reported next to it
    by the children) is the exact high-water mark of all resident pages.
    """

    def __init__(self, interval: float = 0.002) -> None:
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_anon_bytes())
            self._stop.wait(self.interval)

    def __enter__(self) -> PeakRSS:
        self.peak = rss_anon_bytes()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak = max(self.peak, rss_anon_bytes())


def run_child(target: str, kwargs: dict, *, threads: int, timeout: float = 1800) -> dict:
    """Run ``module:function(**kwargs)`` in a fresh Python process; return its dict result.

    The function must return a JSON-serialisable dict. Raises RuntimeError with the child's
    stderr tail if it fails.
    """
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-m", "smdnets.bench", "--child", target, json.dumps(kwargs)]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, env=env, check=False
    )
    for line in proc.stdout.splitlines()[::-1]:
        if line.startswith(_RESULT_TAG):
            return json.loads(line[len(_RESULT_TAG) :])
    raise RuntimeError(
        f"benchmark child {target} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
    )


def _child_main(target: str, kwargs_json: str) -> int:
    import importlib

    module, name = target.split(":")
    threads = int(os.environ.get("OMP_NUM_THREADS", "0")) or torch.get_num_threads()
    torch.set_num_threads(threads)
    result = getattr(importlib.import_module(module), name)(**json.loads(kwargs_json))
    print(_RESULT_TAG + json.dumps(result), flush=True)
    return 0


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


def write_csv(df: pd.DataFrame, out_dir: Path, name: str) -> Path:
    """``<out_dir>/<name>.csv`` (full precision), written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.csv"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    df.to_csv(tmp, index=False)
    os.replace(tmp, path)
    return path


def run_benchmarks(
    quick: bool = False,
    only: Sequence[str] | None = None,
    out_dir: str | os.PathLike = "bench_results",
    *,
    smoke: bool = False,
    threads: int | None = None,
    verbose: bool = True,
) -> dict[str, pd.DataFrame]:
    """Run the benchmarks, print one table each and write ``<out_dir>/<name>.csv``.

    Args:
        quick: reduced sizes and repeats (a few minutes on 2 cores in total).
        only: names of benchmarks to run (default all): see :data:`BENCHMARKS`.
        out_dir: folder of the CSV/notes files (created).
        smoke: minimal sizes for tests (figures meaningless).
        threads: torch threads (default: the current setting).
        verbose: print the tables.

    Returns:
        benchmark name -> its table.
    """
    import importlib

    from smdnets import bench_common

    names = list(BENCHMARKS) if not only else list(dict.fromkeys(only))
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; valid names are {list(BENCHMARKS)}")
    if threads is not None:
        torch.set_num_threads(int(threads))
    ctx = BenchContext(quick=quick or smoke, smoke=smoke, out_dir=Path(out_dir),
                       threads=torch.get_num_threads())  # fmt: skip
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    info = machine_info()
    info["mode"] = ctx.mode
    (ctx.out_dir / "machine.json").write_text(json.dumps(info, indent=1) + "\n")
    if verbose:
        print(f"smdnets bench ({ctx.mode}) on {info['cpu']}, {info['torch_threads']} threads, "
              f"load {info['loadavg_1_5_15']}, {info['date']}")  # fmt: skip
    results: dict[str, pd.DataFrame] = {}
    try:
        for name in names:
            start = time.perf_counter()
            module, function = BENCHMARKS[name].split(":")
            df, notes = getattr(importlib.import_module(module), function)(ctx)
            wall = time.perf_counter() - start
            results[name] = df
            write_csv(df, ctx.out_dir, name)
            notes = [*notes, f"wall time of this benchmark: {wall:.1f} s ({ctx.mode} mode)"]
            (ctx.out_dir / f"{name}.txt").write_text("\n".join(notes) + "\n")
            if verbose:
                print(f"\n== {name} ==")
                print(format_table(df, bench_common.DISPLAY.get(name)), flush=True)
                for line in notes:
                    print("  " + line)
    finally:
        bench_common.cleanup(ctx)
    return results


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        sys.exit(_child_main(sys.argv[2], sys.argv[3]))
    import argparse

    parser = argparse.ArgumentParser(description="smdnets benchmarks (same as `smdnets bench`)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", nargs="*")
    parser.add_argument("--out", default="bench_results")
    a = parser.parse_args()
    run_benchmarks(quick=a.quick, only=a.only, out_dir=a.out)
