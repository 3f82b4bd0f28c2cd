"""The run store: ``run(preset) -> Run`` trains if needed, evaluates, and caches on disk.

Notebooks and the CLI share runs through this module, as the paper's tables share rows (Table
1's PSM bimodal row is Table 2's "Random" row, BF and SM are post-processing of the original
backbone's run). A run directory is keyed by what determines the trained weights
(``config_hash(config, scope="train")``), so presets that differ only in evaluation reuse the
same weights::

    runs/<preset>-<profile>-<train hash>/
        config.json      the resolved config that trained it
        env.json         package / torch versions, device, git SHA
        checkpoint.pt    weights, optimiser, scheduler, RNG states (smdnets.engine.train)
        train_log.csv    the training log
        metrics.json     {evaluation key: aggregated metrics}, one entry per evaluation
        per_image.csv    per-image rows of every evaluation (column ``eval``)
        timings.json     seconds per image of each evaluation (kept apart: not deterministic)
        manifest.json    size and sha256 of the files above (after training and each evaluation)

The store is ``runs/`` in the working directory, or ``runs_dir=`` / ``$SMDNETS_RUNS``. Two
processes asking for the same run serialise on a lock file: the second waits, then reuses what
the first wrote. Every file is written atomically (temporary file + rename). Every file read is
checked (:mod:`smdnets.engine.store`): a failing evaluation output is recomputed with a warning,
a failing config or checkpoint is an error naming the file and the fix.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch

from smdnets import __version__
from smdnets.engine import store, store_readers
from smdnets.engine.config import (
    ExperimentConfig,
    config_hash,
    get_preset,
    override,
    predict_method,
    resolve_profile,
)
from smdnets.files import atomic_write_json, atomic_write_text

__all__ = [
    "Run",
    "SOURCES",
    "data_source",
    "environment",
    "eval_key",
    "init_checkpoint",
    "resolve",
    "run",
    "run_dir_for",
    "runs_root",
]


def runs_root(runs_dir: str | Path | None = None) -> Path:
    """The run store: ``runs_dir``, else ``$SMDNETS_RUNS``, else ``./runs``."""
    return Path(runs_dir or os.environ.get("SMDNETS_RUNS") or "runs").resolve()


def resolve(preset_or_config, profile: str | None = None, overrides: dict | None = None):
    """An :class:`ExperimentConfig` from a preset name (in ``profile``) or a config."""
    if isinstance(preset_or_config, ExperimentConfig):
        if profile is not None and profile != preset_or_config.profile:
            raise ValueError(
                f"profile={profile!r} conflicts with the config's profile "
                f"{preset_or_config.profile!r}; pass a preset name to pick a profile"
            )
        config = preset_or_config
    else:
        config = get_preset(preset_or_config, resolve_profile(profile))
    return override(config, overrides) if overrides else config


def run_dir_for(
    config: ExperimentConfig, runs_dir: str | Path | None = None, *, tag: str | None = None
) -> Path:
    """The directory of the run that trains ``config``'s weights (existing one reused).

    The key is ``<profile>-<train hash>``, plus :func:`~smdnets.engine.runtime.numerics_tag`
    when this process would train on other CPU kernels or thread counts than the reference
    (e.g. ``psm-bimodal-dda10-cpu-9f9bf22927-avx512-t2``). A finished reference run is
    reused by any process (reading it is safe); a process with other numerics never resumes
    or overwrites it, it trains under its own key. ``tag``: the numerics the run was or will
    be trained on (``""``: the reference's, e.g. a run written from a committed shard),
    default this process's.
    """
    from smdnets.engine.runtime import numerics_tag

    root = runs_root(runs_dir)
    key = f"{config.profile}-{config_hash(config, scope='train')}"
    name = f"{config.preset or 'custom'}-{key}"
    tag = numerics_tag() if tag is None else tag
    existing = sorted(root.glob(f"*-{key}")) if root.is_dir() else []
    if existing and (not tag or _finished(existing[0])):
        return existing[0]
    if not tag:
        return root / name
    tagged = sorted(root.glob(f"*-{key}-{tag}")) if root.is_dir() else []
    return tagged[0] if tagged else root / f"{name}-{tag}"


def _finished(run_dir: Path) -> bool:
    """The run's ``summary.json`` says its training finished."""
    try:
        return bool(json.loads((run_dir / "summary.json").read_text()).get("finished"))
    except (OSError, ValueError, AttributeError):
        return False


def _write_csv(path: Path, frame: pd.DataFrame) -> None:
    atomic_write_text(path, frame.to_csv(index=False), remove_stale=True)


def _cpu_model() -> str:
    """The processor's model name (``/proc/cpuinfo`` on Linux, else what ``platform`` says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def environment() -> dict:
    """Versions, device and git SHA, for ``env.json`` and provenance cells."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parent,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        sha = None
    cuda = torch.cuda.is_available()
    return {
        "smdnets": __version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "device": torch.cuda.get_device_name(0) if cuda else "cpu",
        "threads": torch.get_num_threads(),
        "cpu": _cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "git_sha": sha,
    }


#: ``{evaluation key: what it read}`` (:func:`data_source`): another dataset under the same key
#: is a cache miss, not the old numbers.
SOURCES = "eval_sources.json"


def data_source(config: ExperimentConfig, split, dataset=None, dataset_kw=None) -> dict:
    """What an evaluation reads: the data root (resolved), the split, and the identity of its
    ground truth (the sha256 of the benchmark's ``manifest.json``, else of the split file)."""
    from smdnets.engine.training_data import data_root

    root = Path((dataset_kw or {}).get("root") or data_root(config)) if dataset else None
    root = (root or data_root(config)).resolve()
    identity = None
    for name in ("manifest.json", f"splits/{split}.txt"):
        path = root / name
        if path.is_file():
            identity = f"{name}:{hashlib.sha256(path.read_bytes()).hexdigest()[:16]}"
            break
    return {"root": str(root), "split": str(split), "identity": identity}


def eval_key(split: str, postprocess: str, resolution: str) -> str:
    """Name of one evaluation of a run, e.g. ``test/none/gt``."""
    return f"{split}/{postprocess}/{resolution}"


@dataclass
class Run:
    """A trained run on disk: its config, checkpoint and evaluations."""

    dir: Path
    config: ExperimentConfig

    @property
    def checkpoint(self) -> Path:
        return self.dir / "checkpoint.pt"

    @property
    def metrics(self) -> dict[str, dict]:
        """{evaluation key: aggregated metrics} of every evaluation done so far whose files
        pass their checks (:func:`smdnets.engine.store_readers.read_metrics`: the others are
        cache misses, recomputed by :meth:`evaluate`, with a warning naming the file)."""
        return store_readers.read_metrics(self.dir)

    @property
    def per_image(self) -> pd.DataFrame:
        """Per-image rows of every evaluation (column ``eval`` holds the evaluation key); empty,
        with a warning naming the file, when ``per_image.csv`` fails its check."""
        return store_readers.read_per_image(self.dir)

    @property
    def train_log(self) -> pd.DataFrame:
        """The training log (empty, with a warning, when ``train_log.csv`` fails its check)."""
        return store_readers.read_train_log(self.dir)

    def load_model(self, device: str | torch.device = "cpu"):
        """The trained model, in eval mode (built from this run's config)."""
        from smdnets.engine.predict import load_model_from_checkpoint

        model, _ = load_model_from_checkpoint(self.checkpoint, device, config=self.config)
        return model

    def evaluation_key(
        self,
        split: str | None = None,
        postprocess: str | None = None,
        resolution: str = "gt",
        dataset: str | None = None,
        dataset_kw: dict | None = None,
    ) -> str:
        """The key of one evaluation in ``metrics.json`` / ``per_image.csv`` (same arguments as
        :meth:`evaluate`), e.g. ``test/none/gt``; ``test/none/gt/first4`` when the config's
        ``eval.max_images`` is 4."""
        split, postprocess = self.eval_defaults(split, postprocess, dataset)
        source = split
        if dataset is not None:
            # options such as input_scale change the numbers: they are part of the cache key
            options = json.dumps(dataset_kw or {}, sort_keys=True, default=str)
            source = f"{dataset}:{split}:{hashlib.sha256(options.encode()).hexdigest()[:8]}"
        key = eval_key(source, postprocess, resolution)
        # a subset gives other numbers than the full set (eval.chunk only moves memory use)
        n = self.config.eval.max_images
        return key if n is None else f"{key}/first{n}"

    def eval_defaults(self, split, postprocess, dataset=None) -> tuple[str | None, str]:
        """(split, postprocess) of an evaluation with the config's defaults filled in.

        Args:
            split, postprocess, dataset: as for :meth:`evaluate` (None: the config's).
        """
        cfg = self.config
        if dataset is None:
            split = split or cfg.eval.split or cfg.data.test_split
        return split, postprocess or cfg.eval.postprocess

    def per_image_rows(self, key: str) -> pd.DataFrame:
        """The per-image rows of evaluation ``key``, sorted by pair name (pairs line up across
        runs evaluated on the same test set)."""
        rows = self.per_image
        if not len(rows):
            return rows
        rows = rows[rows["eval"] == key]
        return rows.sort_values("name", kind="stable").reset_index(drop=True)

    def evaluate(
        self,
        *,
        split: str | None = None,
        postprocess: str | None = None,
        resolution: str = "gt",
        dataset: str | None = None,
        dataset_kw: dict | None = None,
        device: str | torch.device = "cpu",
        force: bool = False,
        progress: bool = False,
    ) -> dict:
        """Aggregated metrics of one evaluation (cached in metrics.json / per_image.csv).

        Args:
            split: dataset split (default: the config's eval / test split).
            postprocess: ``none`` | ``bf`` | ``sm`` (default: the config's).
            resolution: ``gt`` (the paper's protocol) or ``input``.
            dataset: evaluate on another registered dataset (e.g. ``middlebury``, Table 7)
                instead of the training one; ``dataset_kw`` are its options (``root`` etc.).
            device: where to run.
            force: recompute even if cached.
            progress: progress bar.
        """
        from smdnets.data import create_dataset
        from smdnets.engine.evaluate import evaluate
        from smdnets.engine.training_data import build_dataset
        from smdnets.metrics import aggregate

        cfg = self.config
        split, postprocess = self.eval_defaults(split, postprocess, dataset)
        key = self.evaluation_key(split, postprocess, resolution, dataset, dataset_kw)
        source = data_source(cfg, split, dataset, dataset_kw)
        cached = store_readers.read_metrics(self.dir, warn=False)  # a first look, without the lock
        if not force and key in cached and self._same_source(key, source):
            return cached[key]
        with store.locked(self.dir):
            cached = self.metrics
            if not force and key in cached and self._same_source(key, source):
                return cached[key]
            model = self.load_model(device)
            if dataset is None:
                data = build_dataset(cfg, split, train=False)
            else:
                data = create_dataset(dataset, split=split, **(dataset_kw or {}))
            rows = evaluate(
                model,
                data,
                method=predict_method(cfg),
                postprocess_name=postprocess,
                resolution=resolution,
                chunk=cfg.eval.chunk,
                max_images=cfg.eval.max_images,
                progress=progress,
            )
            # wall-clock times go to timings.json: metrics of identical runs must be identical
            seconds = rows.pop("seconds")
            timings = store_readers.read_json(self.dir, "timings.json")
            timings[key] = {"seconds_per_image": float(seconds.mean()), "images": len(seconds)}
            atomic_write_json(self.dir / "timings.json", timings, remove_stale=True)
            summary = aggregate(rows.drop(columns=["name"]).to_dict("records"))
            metrics = {**cached, key: summary}
            rows.insert(0, "eval", key)
            previous = store_readers.read_per_image(self.dir, warn=False)  # read_metrics warned
            if len(previous):
                previous = previous[previous["eval"] != key]
            frames = [previous, rows] if len(previous) else [rows]  # no columns of no rows
            _write_csv(self.dir / "per_image.csv", pd.concat(frames, ignore_index=True))
            atomic_write_json(self.dir / "metrics.json", metrics, remove_stale=True)
            sources = {**store_readers.read_json(self.dir, SOURCES), key: source}
            atomic_write_json(self.dir / SOURCES, sources, remove_stale=True)
            store.write_manifest(self.dir, store.EVALUATION_FILES)
        return summary

    def _same_source(self, key: str, source: dict) -> bool:
        """The cached evaluation ``key`` read the data ``source`` describes (an evaluation
        recorded before sources were kept counts as the same)."""
        recorded = store_readers.read_json(self.dir, SOURCES).get(key)
        return recorded is None or recorded == source


def init_checkpoint(
    config: ExperimentConfig, *, runs_dir: str | Path | None = None, progress: bool = False
) -> Path | None:
    """The checkpoint that ``config.optim.init_from`` names, training its run first if needed.

    Args:
        config: the run to start; ``optim.init_from`` is None, a checkpoint file, or a preset
            name resolved in ``runs_dir`` in the same profile with this config's seed.
        runs_dir: the run store of the parent run.
    Returns:
        None without ``init_from``, else the path of the parent's ``checkpoint.pt``.
    """
    name = config.optim.init_from
    if not name:
        return None
    if Path(name).is_file():
        return Path(name)
    parent = override(get_preset(name, config.profile), {"optim.seed": config.optim.seed})
    parent_dir = run_dir_for(parent, runs_dir)
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # ranks would contend for the parent's lock
        if not (parent_dir / "checkpoint.pt").is_file():
            raise ValueError(
                f"optim.init_from={name!r}: its run {parent_dir} is not trained; train it first "
                f"(smdnets train --preset {name} in one process, or its own torchrun)"
            )
        return parent_dir / "checkpoint.pt"
    return run(parent, runs_dir=runs_dir, evaluate=False, progress=progress).checkpoint


def run(
    preset_or_config,
    profile: str | None = None,
    *,
    overrides: dict | None = None,
    runs_dir: str | Path | None = None,
    evaluate: bool = True,
    split: str | None = None,
    resolution: str = "gt",
    progress: bool = True,
    init_runs_dir: str | Path | None = None,
    on_state=None,
) -> Run:
    """Train (if not already trained) and evaluate one experiment; returns its :class:`Run`.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) every rank calls this: rank 0 holds the run's lock
    and evaluates, all ranks train together (:func:`smdnets.engine.train.fit`).

    Args:
        preset_or_config: a preset name (:func:`smdnets.engine.presets.list_presets`) or a config.
        profile: ``tiny`` | ``cpu`` | ``paper`` (default ``$SMDNETS_PROFILE`` or ``cpu``).
        overrides: dotted keys to change, e.g. ``{"sampling.rho": 20}``.
        runs_dir: the run store (default ``$SMDNETS_RUNS`` or ``./runs``).
        evaluate: also run the config's evaluation (cached).
        split, resolution: which evaluation (default: the config's test split, GT grid).
        progress: progress bars.
        init_runs_dir: the store in which a preset named by ``optim.init_from`` is found (and
            trained first if missing, with this run's seed); default: the main store
            (``$SMDNETS_RUNS`` or ``./runs``), not ``runs_dir``, so a fine-tuning in a store of
            its own finds its parent where the tables trained it. The config keeps the preset's
            name, so a run's key does not depend on where the stores live.
        on_state: called with the training's decision, ``"new"``, ``"resume"`` or ``"cached"``
            (:func:`smdnets.engine.train.fit`, under the run's lock), before it trains.
    """
    from smdnets.engine.train import fit

    config = resolve(preset_or_config, profile, overrides)
    run_dir = run_dir_for(config, runs_dir)
    rank = int(os.environ.get("RANK", "0"))
    init = init_checkpoint(config, runs_dir=init_runs_dir, progress=progress)
    # The ranks of one torchrun job are one training: only rank 0 takes the run's lock.
    with store.locked(run_dir) if rank == 0 else nullcontext():
        if rank == 0:
            store_readers.check_primary(run_dir)  # failing config or checkpoint: restore or retrain
            store_readers.drop_broken_summary(run_dir)  # rebuilt from the checkpoint by fit
            before = store.stamps(run_dir, store.TRAINING_FILES)
            if not (run_dir / "env.json").is_file():
                atomic_write_json(run_dir / "env.json", environment(), remove_stale=True)
        fit(config, run_dir, progress=progress, init_checkpoint=init, on_state=on_state)
        if rank == 0:
            store.write_manifest(run_dir, store.TRAINING_FILES, since=before)
    result = Run(dir=run_dir, config=config)
    if evaluate and rank == 0:
        result.evaluate(split=split, resolution=resolution, progress=progress)
    return result
