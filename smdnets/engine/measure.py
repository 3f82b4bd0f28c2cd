"""Peak memory and fresh-process measurement: what ``smdnets bench`` and the Fig. 5 notebook share.

Peak memory is measured in a FRESH child process per configuration (:func:`run_child`), so
that allocator caches and earlier peaks of other configurations cannot contaminate it. The
child samples its own anonymous resident memory (``RssAnon`` of ``/proc/self/status``, i.e.
heap and tensors, NOT pages of memory-mapped output files) in a background thread
(:class:`PeakRSS`) and also reports ``ru_maxrss`` (high-water mark of all resident pages,
including the mapped output pages it wrote).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import threading
from pathlib import Path

import pandas as pd
import torch

__all__ = ["PeakRSS", "rss_anon_bytes", "ru_maxrss_bytes", "run_child", "write_csv"]

_RESULT_TAG = "SMDNETS_BENCH_RESULT "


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
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-m", "smdnets.engine.measure", "--child", target, json.dumps(kwargs)]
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


def write_csv(df: pd.DataFrame, out_dir: Path, name: str) -> Path:
    """``<out_dir>/<name>.csv`` (full precision), written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.csv"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    df.to_csv(tmp, index=False)
    os.replace(tmp, path)
    return path


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        sys.exit(_child_main(sys.argv[2], sys.argv[3]))
    raise SystemExit("usage: python -m smdnets.engine.measure --child module:function KWARGS_JSON")
