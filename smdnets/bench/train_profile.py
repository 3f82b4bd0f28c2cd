"""Where a ``cpu``-profile training step spends its time, per backbone, this tree vs a baseline.

Run as ``smdnets bench --only train_profile [--quick]`` (:func:`bench_train_profile`) or::

    SMDNETS_BENCH_BASELINE=/path/to/an/older/checkout \\
        python -m smdnets.bench.train_profile [--quick] [--threads 1] [--presets psm-ce-sm ...]

For each preset (the SMD rows of the three backbones, ``psm-bimodal-dda10``,
``hsm-bimodal-dda10`` and ``unet-bimodal-random``, plus PSMNet's ``original`` and ``ce``
objectives) one CHILD PROCESS per implementation builds the cpu-profile run exactly as
``smdnets.engine.train`` does (``build_model`` / ``build_loss`` / the optimiser / ``build_dataset``
with the sampler and ``DataLoader`` of the training loop, num_workers 0, on a small synthetic
cpu-profile data set of 8 training pairs) and runs training steps: batch building
(``next(loader)``), forward + loss, backward, gradient clipping, optimiser and scheduler step,
``loss.item()``. The implementations are this tree (``new``) and, when
``$SMDNETS_BENCH_BASELINE`` names another checkout (e.g. a worktree of the starting commit),
that tree (``base``): the same step script runs with ``PYTHONPATH`` pointing at it, so it uses
the baseline's model, objective, data pipeline and optimiser construction. Both children are
alive at once and are timed INTERLEAVED (base, new, base, new, ...), so load from other jobs
hits both; the table reports medians and the ratio base / new.

Columns per (preset, impl): ``step_ms`` (median unprofiled step, batch building included),
``steps_per_s``, ``speedup`` (base step / new step, same run), the torch.profiler breakdown in ms
per step (``conv_fwd``, ``conv_bwd``, ``head_matmul`` (the head's linear layers, forward and
backward), ``batch_norm`` (forward and backward), ``optimizer`` (zero_grad, clipping, Adam,
scheduler), ``batch`` (building the batch in the training process), ``other``; self CPU time of
each op, attributed by the op and its callers, so the components add up to the profiled step;
medians of interleaved profiled rounds; their sum ``profiled_ms`` includes the profiler's
overhead, so it exceeds ``step_ms``), and ``loss_max_abs_diff``: the largest difference between
the losses of the first steps of the two implementations from the same seed (same results up to
float rounding; the ``losses`` column lists them).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = [
    "BASELINE_ENV",
    "COMPONENTS",
    "PRESETS",
    "QUICK_PRESETS",
    "bench_train_profile",
    "main",
    "profile_trees",
]

#: Backbone label -> preset (the cpu profile's SMD rows, then PSMNet's baselines).
PRESETS = {
    "psm": "psm-bimodal-dda10",
    "hsm": "hsm-bimodal-dda10",
    "unet": "unet-bimodal-random",
    "psm-original": "psm-original",
    "psm-ce": "psm-ce-sm",
}
QUICK_PRESETS = ("psm-bimodal-dda10", "hsm-bimodal-dda10", "unet-bimodal-random")
#: Environment variable naming the checkout of the baseline implementation.
BASELINE_ENV = "SMDNETS_BENCH_BASELINE"
COMPONENTS = ("conv_fwd", "conv_bwd", "head_matmul", "batch_norm", "optimizer", "batch", "other")
_REGIONS = {"smd::batch": "batch", "smd::optimizer": "optimizer"}
# the head's nn.Linear layers: aten::linear (forward) and AddmmBackward0 (backward); other
# matrix products (e.g. a separable upsampling) count as "other"
_MATMUL = ("aten::linear", "addmmbackward")

# ---------------------------------------------------------------------------------------------
# Child side: runs with PYTHONPATH = the tree under test; imports only APIs both trees have.


def _classify(event) -> str:
    """Component of one profiler event (by its own name and its callers' names)."""
    names, e = [], event
    while e is not None:
        names.append(e.name.lower())
        e = e.cpu_parent
    for n in names:
        if n in _REGIONS:
            return _REGIONS[n]
    backward = any("backward" in n for n in names) or "smd::backward" in names
    for n in names:
        if "conv" in n and not n.startswith("smd::"):
            return "conv_bwd" if backward else "conv_fwd"
        if "batch_norm" in n or "batchnorm" in n:
            return "batch_norm"
        if any(n.startswith(m) for m in _MATMUL):
            return "head_matmul"
    return "other"


class _Stepper:
    """One cpu-profile training run of ``preset`` as the tree's training loop builds it."""

    def __init__(self, preset: str, data_root: str, threads: int) -> None:
        import random

        import numpy as np
        import torch
        from torch.utils.data import DataLoader

        from smdnets.data import collate
        from smdnets.engine import builders, training_data
        from smdnets.engine.config import get_preset, override, resolve_milestones

        torch.set_num_threads(threads)
        self.torch = torch
        config = override(get_preset(preset, "cpu"), {"data.root": data_root})
        o = config.optim
        # the seeding of engine.train (its helpers move between versions: not imported)
        random.seed(o.seed)
        np.random.seed(o.seed % (1 << 32))  # noqa: NPY002
        torch.manual_seed(o.seed)
        self.model = builders.build_model(config)
        self.objective = builders.build_loss(config)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        if hasattr(builders, "build_optimizer"):  # this tree's optimiser construction
            self.optimizer = builders.build_optimizer(config, self.params)
        else:  # the construction of engine/train.py before build_optimizer existed
            self.optimizer = torch.optim.Adam(
                self.params, lr=o.lr, betas=(0.9, 0.999), weight_decay=o.weight_decay
            )
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=resolve_milestones(o), gamma=o.gamma
        )
        dataset = training_data.build_dataset(config, train=True)
        sampler = training_data.ResumableSampler(len(dataset), batch_size=o.batch_size, seed=o.seed)
        loader = DataLoader(
            dataset,
            batch_size=o.batch_size,
            sampler=sampler,
            num_workers=0,
            collate_fn=collate,
            generator=torch.Generator().manual_seed(o.seed),
        )
        self.batches = iter(loader)
        self.model.train()
        self.clip = o.grad_clip or math.inf

    def step(self) -> float:
        torch = self.torch
        rf = torch.profiler.record_function
        with rf("smd::batch"):
            batch = next(self.batches)
        with rf("smd::forward"):
            loss = self.objective(self.model, batch)  # what engine.train's _Step runs
        with rf("smd::optimizer"):
            self.optimizer.zero_grad(set_to_none=True)
        with rf("smd::backward"):
            loss.backward()
        with rf("smd::optimizer"):
            torch.nn.utils.clip_grad_norm_(self.params, self.clip)
            self.optimizer.step()
            self.scheduler.step()
        return loss.item()

    def time(self, steps: int) -> list[float]:
        import time

        out = []
        for _ in range(steps):
            start = time.perf_counter()
            self.step()
            out.append(time.perf_counter() - start)
        return out

    def profile(self, steps: int) -> dict:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                self.step()
        totals = dict.fromkeys(COMPONENTS, 0.0)
        for event in prof.events():
            if event.name.startswith("smd::") or event.name.startswith("ProfilerStep"):
                # regions: their self time is the Python glue between ops
                totals[_REGIONS.get(event.name, "other")] += event.self_cpu_time_total
                continue
            totals[_classify(event)] += event.self_cpu_time_total
        return {k: v / 1000.0 / steps for k, v in totals.items()}  # us -> ms per step


def _child_main() -> int:
    """JSON-lines server on stdin/stdout: init / time / profile / quit."""
    out = sys.stdout
    sys.stdout = sys.stderr  # stray prints must not break the protocol
    stepper = None
    for line in sys.stdin:
        msg = json.loads(line)
        cmd = msg["cmd"]
        if cmd == "init":
            stepper = None
            stepper = _Stepper(msg["preset"], msg["data_root"], msg["threads"])
            reply = {"losses": [stepper.step() for _ in range(msg["check_steps"])]}
        elif cmd == "time":
            reply = {"seconds": stepper.time(msg["steps"])}
        elif cmd == "profile":
            reply = {"components": stepper.profile(msg["steps"])}
        elif cmd == "quit":
            return 0
        else:
            reply = {"error": f"unknown command {cmd!r}"}
        out.write(json.dumps(reply) + "\n")
        out.flush()
    return 0


# ---------------------------------------------------------------------------------------------
# Parent side


class _Child:
    """A step server running this file with ``PYTHONPATH=tree``."""

    def __init__(self, tree: Path, threads: int) -> None:
        # no __pycache__ written into the (baseline) checkout
        env = {
            **os.environ,
            "PYTHONPATH": str(tree),
            "OMP_NUM_THREADS": str(threads),
            "MKL_NUM_THREADS": str(threads),
            "PYTHONDONTWRITEBYTECODE": "1",
        }
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--child"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            text=True,
            cwd=str(tree),
        )

    def ask(self, **msg) -> dict:
        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"benchmark child exited with {self.proc.wait()} on {msg}")
        reply = json.loads(line)
        if "error" in reply:
            raise RuntimeError(reply["error"])
        return reply

    def close(self) -> None:
        try:
            self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.proc.stdin.close()
        except OSError:
            pass
        self.proc.wait(timeout=60)


def _data(root: Path) -> Path:
    """A cpu-profile synthetic benchmark with 8 training pairs (both trees read it)."""
    from smdnets.data.synthetic import generate_benchmark

    counts = {"train": 8, "val": 0, "test": 2, "ood": 0}
    return generate_benchmark(root, profile="cpu", counts=counts, workers=1, progress=False)


def profile_trees(
    trees: dict[str, Path],
    presets,
    *,
    rounds: int = 5,
    steps: int = 3,
    profile_steps: int = 2,
    profile_rounds: int = 3,
    check_steps: int = 3,
    threads: int = 1,
    data_root: Path | None = None,
) -> list[dict]:
    """Rows of the table for ``trees`` (label -> checkout), interleaved per preset."""
    tmp = None
    if data_root is None:
        tmp = tempfile.TemporaryDirectory(prefix="smdnets-train-profile-")
        data_root = Path(tmp.name) / "synthetic-cpu"
    root = str(_data(Path(data_root)))
    children = {k: _Child(Path(t), threads) for k, t in trees.items()}
    rows = []
    try:
        for preset in presets:
            losses = {
                k: c.ask(
                    cmd="init",
                    preset=preset,
                    data_root=root,
                    threads=threads,
                    check_steps=check_steps,
                )["losses"]
                for k, c in children.items()
            }
            times = {k: [] for k in children}
            for _ in range(rounds):  # interleaved: base, new, base, new, ...
                for k, c in children.items():
                    times[k] += c.ask(cmd="time", steps=steps)["seconds"]
            prof = {k: [] for k in children}
            for _ in range(profile_rounds):  # interleaved too; median per component
                for k, c in children.items():
                    prof[k].append(c.ask(cmd="profile", steps=profile_steps)["components"])
            comps = {
                k: {c: statistics.median(p[c] for p in v) for c in COMPONENTS}
                for k, v in prof.items()
            }
            med = {k: statistics.median(v) for k, v in times.items()}
            ref = next(iter(children))
            for k in children:
                diff = max(abs(a - b) for a, b in zip(losses[k], losses[ref]))
                row = {
                    "preset": preset,
                    "impl": k,
                    "step_ms": 1000 * med[k],
                    "steps_per_s": 1.0 / med[k],
                    "speedup": med[ref] / med[k] if "base" in children else float("nan"),
                    **{c: comps[k][c] for c in COMPONENTS},
                    "profiled_ms": sum(comps[k].values()),
                    "loss_max_abs_diff": diff if k != ref else 0.0,
                    "losses": " ".join(f"{v:.6g}" for v in losses[k]),
                    "timed_steps": len(times[k]),
                }
                rows.append(row)
    finally:
        for c in children.values():
            c.close()
        if tmp is not None:
            tmp.cleanup()
    return rows


def _trees() -> dict[str, Path]:
    here = Path(__file__).resolve().parents[2]
    base = os.environ.get(BASELINE_ENV)
    trees = {}
    if base:
        trees["base"] = Path(base).resolve()
    trees["new"] = here
    return trees


def bench_train_profile(ctx):
    """Benchmark ``train_profile`` of :mod:`smdnets.bench.runner` (see the module docstring)."""
    import pandas as pd

    from smdnets.bench.common import scratch_dir

    presets = ctx.pick(tuple(PRESETS.values()), QUICK_PRESETS, ("psm-bimodal-dda10",))
    rounds, steps = ctx.pick(6, 3, 1), ctx.pick(3, 2, 1)
    trees = _trees()
    rows = profile_trees(
        trees,
        presets,
        rounds=rounds,
        steps=steps,
        profile_steps=ctx.pick(2, 2, 1),
        profile_rounds=ctx.pick(3, 2, 1),
        check_steps=ctx.pick(3, 2, 1),
        threads=ctx.threads,
        data_root=scratch_dir(ctx, "train-profile-data"),
    )
    notes = [
        f"implementations: {', '.join(f'{k} = {v}' for k, v in trees.items())}"
        + ("" if "base" in trees else f" (set ${BASELINE_ENV} to compare with a baseline)"),
        f"cpu profile, {ctx.threads} thread(s); per preset {rounds} interleaved rounds of "
        f"{steps} timed steps per implementation (medians), after the loss-check steps; the "
        "component columns are ms per step under torch.profiler (self CPU time by op), "
        "medians of interleaved profiled rounds (profiling overhead included).",
    ]
    return pd.DataFrame(rows), notes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=None)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--presets", nargs="+", action="extend", default=None)
    parser.add_argument("--out", default=None, help="CSV file of the table")
    a = parser.parse_args(argv)
    if a.child:
        return _child_main()
    import pandas as pd

    presets = a.presets or (QUICK_PRESETS if a.quick else tuple(PRESETS.values()))
    rows = profile_trees(
        _trees(),
        presets,
        rounds=a.rounds or (3 if a.quick else 6),
        steps=a.steps or (2 if a.quick else 3),
        threads=a.threads,
        profile_rounds=2 if a.quick else 3,
    )
    df = pd.DataFrame(rows)
    from smdnets.bench.runner import format_table

    print(format_table(df.drop(columns=["losses"])))
    if a.out:
        from smdnets.files import atomic_write_text

        atomic_write_text(a.out, df.to_csv(index=False))
    return 0


if __name__ == "__main__":
    if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
        del sys.path[0]  # run as a script: import smdnets from PYTHONPATH, not this folder
    if "--child" in sys.argv:
        sys.exit(_child_main())
    sys.exit(main())
