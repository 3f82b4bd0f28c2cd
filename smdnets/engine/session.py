"""The state of one training: what its run directory holds, the session in memory, checkpoints.

:func:`run_state` reads what ``run_dir`` holds (a new, an interrupted or a finished run); a
:class:`TrainingSession` is the mutable state of the training on this rank; :func:`resume_or_init`
fills it (with the model, optimiser, scheduler and this rank's RNG) from ``checkpoint.pt`` or the
``optim.init_from`` weights, and :func:`maybe_checkpoint` saves it back
(:mod:`smdnets.engine.checkpoint`): what makes a resumed run bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from smdnets.engine.checkpoint import (
    check_config,
    load_checkpoint,
    load_model_state,
    save_checkpoint,
)
from smdnets.engine.config import NON_RESULT_KEYS, ExperimentConfig
from smdnets.engine.runtime import rng_state, set_rng_state

__all__ = ["TrainingSession", "maybe_checkpoint", "resume_or_init", "run_state"]


def run_state(run_dir: str | os.PathLike, train_hash: str) -> tuple[str, dict | None]:
    """What ``run_dir`` holds for the training of ``train_hash``, and its summary (or None).

    ``"new"``: no checkpoint. ``"resume"``: a checkpoint, and no readable summary or one of an
    unfinished run (or of another config, whose train hash the summary names:
    :func:`~smdnets.engine.train.fit` refuses it). ``"cached"``: the finished run of
    ``train_hash``. The one definition of a finished run, for :func:`~smdnets.engine.train.fit`
    and ``smdnets train``.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "checkpoint.pt").is_file():
        return "new", None
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return "resume", None  # no or unreadable summary: training resumes from the checkpoint
    finished = summary.get("finished") and summary.get("train_hash") == train_hash
    return ("cached" if finished else "resume"), summary


@dataclass
class TrainingSession:
    """The mutable state of one training on this rank, in one object.

    The loop's helpers (logging, checkpointing, the summary) read and update it instead of
    threading step, times and the open logging interval through their arguments.

    Attributes:
        config: the run's config; ``config_dict``: it serialized once per run
            (:func:`~smdnets.engine.config.to_dict`), written to ``config.json`` and into every
            checkpoint.
        run_dir: the run's folder; ``train_hash``: ``config_hash(config, scope="train")``.
        rank, world: this process's rank and the number of ranks (1 without torchrun).
        device: where it trains.
        step: optimiser steps done (from the checkpoint on resume).
        elapsed: training seconds of the earlier sessions (from the checkpoint).
        loss_sum, loss_count: the open logging interval (saved in checkpoints as ``acc``).
        start_step, start_time: where and when (``time.perf_counter``) this session started.
        end: the step this session stops at (``optim.steps`` or ``max_steps``).
        last_log: ``time.perf_counter`` of the last logged interval (TensorBoard's rate).
    """

    config: ExperimentConfig
    config_dict: dict
    run_dir: Path
    train_hash: str
    rank: int
    world: int
    device: torch.device
    step: int = 0
    elapsed: float = 0.0
    loss_sum: float = 0.0
    loss_count: int = 0
    start_step: int = 0
    start_time: float = 0.0
    end: int = 0
    last_log: float = 0.0

    @property
    def is_main(self) -> bool:
        """Rank 0: the rank that writes files."""
        return self.rank == 0

    @property
    def ckpt_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "train_log.csv"

    def seconds(self) -> float:
        """Cumulative training seconds: earlier sessions' plus this one's so far."""
        return self.elapsed + time.perf_counter() - self.start_time

    def checkpoint(self, model, optimizer, scheduler, rngs: list, seconds: float) -> dict:
        """The checkpoint's content (key order and values are the checkpoint format)."""
        return {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "step": self.step,
            "elapsed": seconds,
            "acc": [self.loss_sum, self.loss_count],
            "config": self.config_dict,
            "rng": rngs,
        }


def resume_or_init(
    session: TrainingSession, model, optimizer, scheduler, *, init_checkpoint
) -> None:
    """Load the run's checkpoint (all state and this rank's RNG) into the model, optimiser,
    scheduler and ``session`` (step, elapsed seconds, the open logging interval), or the
    ``init_from`` weights into the model; a fresh run keeps the session's zeros."""
    o = session.config.optim
    if session.ckpt_path.is_file():
        state = load_checkpoint(session.ckpt_path, map_location=session.device)
        check_config(
            state["config"],
            session.config,
            keys=_train_keys(session.config_dict),
            where=str(session.ckpt_path),
        )
        load_model_state(model, state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        rngs = state["rng"]
        set_rng_state(rngs[session.rank] if session.rank < len(rngs) else rngs[0])
        session.step, session.elapsed = int(state["step"]), float(state["elapsed"])
        session.loss_sum, session.loss_count = state["acc"]
        return
    if o.init_from:
        path = _init_path(o.init_from, init_checkpoint)
        init = load_checkpoint(path, map_location=session.device)
        check_config(init["config"], session.config, where=f"init_from {o.init_from}")
        load_model_state(model, init["model"])


def _init_path(init_from: str, init_checkpoint: str | Path | None) -> Path:
    """The checkpoint that ``optim.init_from`` starts from: a file, or the one resolved for it."""
    if init_checkpoint is not None:
        return Path(init_checkpoint)
    if Path(init_from).is_file():
        return Path(init_from)
    raise ValueError(
        f"optim.init_from={init_from!r} is neither a checkpoint file nor resolved: a preset name "
        "is resolved in the run store by smdnets.engine.experiments.run (or smdnets train); "
        "calling fit directly, pass init_checkpoint=<path of its checkpoint.pt>"
    )


def _train_keys(config_dict: dict) -> tuple[str, ...]:
    """Config keys a resumed checkpoint must share with the requested config (a serialized
    config): every key of the trained sections but :data:`~smdnets.engine.config.NON_RESULT_KEYS`,
    the one list of keys that change nothing a training computes."""
    skip = set(NON_RESULT_KEYS)
    return tuple(
        f"{s}.{k}"
        for s in ("model", "data", "sampling", "optim")
        for k in config_dict[s]
        if f"{s}.{k}" not in skip
    )


def maybe_checkpoint(session: TrainingSession, model, optimizer, scheduler) -> None:
    """Every ``optim.ckpt_every`` steps and at the end: save all state and every rank's RNG."""
    step = session.step
    if not (step % session.config.optim.ckpt_every == 0 or step == session.end):
        return
    now = session.seconds()
    rngs = [None] * session.world
    if session.world > 1:
        dist.all_gather_object(rngs, rng_state())
    else:
        rngs = [rng_state()]
    if session.is_main:
        save_checkpoint(
            session.ckpt_path, session.checkpoint(model, optimizer, scheduler, rngs, now)
        )
    if session.world > 1:
        dist.barrier()
