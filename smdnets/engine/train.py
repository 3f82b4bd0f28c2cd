"""Training: ``fit(config, run_dir)``, resumable, deterministic, AMP on CUDA, DDP under torchrun.

The loop is deliberately plain (nanoGPT style): build model / data / loss from the config
(:mod:`smdnets.engine.builders`), then ``step`` from the checkpoint's step to ``optim.steps``:
forward + loss, backward, clip, Adam, MultiStepLR. What makes it reproducible:

- **Data order**: :class:`ResumableSampler` yields ``(index, draw)`` keys; the permutation of
  epoch e is derived from ``(seed, e)`` and every item's augmentation and points from
  ``(seed, draw)`` (:class:`smdnets.engine.builders.TrainItems`). Resuming at step s restarts the
  stream at draw ``s * batch_size``: the same batches as an uninterrupted run, for any
  ``num_workers`` (tiny/cpu use 0 workers: on 2 cores worker start-up costs more than it saves).
- **State**: ``run_dir/checkpoint.pt`` (atomic, :mod:`smdnets.engine.checkpoint`) holds model,
  optimiser, scheduler, step, config and the torch / numpy / python / CUDA RNG states, so a
  run killed at any moment and resumed ends with bit-identical weights on CPU.
- **Idempotence**: a finished run (``summary.json`` with ``finished``) is returned as is.

Files in ``run_dir``: ``config.json``, ``checkpoint.pt``, ``train_log.csv`` (step, loss = mean
over the logging interval, lr, grad_norm, time = cumulative training seconds) and
``summary.json``. Under ``torchrun`` (env RANK / WORLD_SIZE) the global batch is split across
ranks (gloo on CPU, nccl on CUDA), BatchNorm uses global-batch statistics (SyncBatchNorm on
CUDA, an all-reduce BatchNorm on CPU) so the loss curve matches one process with the same global
batch, and only rank 0 writes.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm  # text bars everywhere: tqdm.auto warns in kernels without ipywidgets

from smdnets.engine.builders import (
    ResumableSampler,
    build_dataset,
    build_loss,
    build_model,
    build_optimizer,
    sync_batchnorm,
)
from smdnets.engine.checkpoint import (
    check_config,
    load_checkpoint,
    load_model_state,
    save_checkpoint,
)
from smdnets.engine.config import (
    NON_RESULT_KEYS,
    ExperimentConfig,
    config_hash,
    resolve_milestones,
    resolve_warmup,
    to_dict,
)
from smdnets.engine.runtime import (
    autocast_context,
    fp32_head,
    rng_state,
    seed_everything,
    set_rng_state,
    setup_distributed,
    train_device,
    worker_init,
)
from smdnets.files import atomic_write_json, atomic_write_text

__all__ = [
    "LOG_FIELDS",
    "TrainingSession",
    "build_scheduler",
    "fit",
    "run_state",
    "tensorboard_writer",
]

LOG_FIELDS = ("step", "loss", "lr", "grad_norm", "time")


# ---------------------------------------------------------------------------------------------
# Helpers: logs, init checkpoint, the step module


def _truncate_log(path: Path, step: int) -> None:
    """Drop log rows written after the checkpoint we resume from (they will be redone)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=LOG_FIELDS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    # a kill here must not lose the log; the run lock serialises writers: stale temps go
    atomic_write_text(path, text.getvalue(), remove_stale=True)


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


def run_state(run_dir: str | os.PathLike, train_hash: str) -> tuple[str, dict | None]:
    """What ``run_dir`` holds for the training of ``train_hash``, and its summary (or None).

    ``"new"``: no checkpoint. ``"resume"``: a checkpoint, and no readable summary or one of an
    unfinished run (or of another config, whose train hash the summary names: :func:`fit`
    refuses it). ``"cached"``: the finished run of ``train_hash``. The one definition of a
    finished run, for :func:`fit` and ``smdnets train``.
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


class _Step(nn.Module):
    """model + objective in one module, so DDP sees the loss computation as its forward."""

    def __init__(self, model: nn.Module, objective: nn.Module) -> None:
        super().__init__()
        self.model, self.objective = model, objective

    def forward(self, batch: dict) -> torch.Tensor:
        return self.objective(self.model, batch)


# ---------------------------------------------------------------------------------------------
# The state of one training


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


# ---------------------------------------------------------------------------------------------
# fit


def fit(
    config: ExperimentConfig,
    run_dir: str | os.PathLike,
    *,
    progress: bool = True,
    max_steps: int | None = None,
    init_checkpoint: str | os.PathLike | None = None,
    on_state: Callable[[str], None] | None = None,
) -> dict:
    """Train ``config`` in ``run_dir`` (resuming if a checkpoint exists); return the summary.

    Args:
        config: the experiment (see :func:`smdnets.engine.config.get_preset`).
        run_dir: folder of this run (created). A finished run returns its summary at once; an
            interrupted one resumes from ``checkpoint.pt``; another config's run is refused.
        progress: tqdm progress bar (rank 0).
        max_steps: stop (with a checkpoint) once this many steps are done in total, without
            marking the run finished; the schedule still follows ``optim.steps``.
        init_checkpoint: the checkpoint a fresh run starts from when ``optim.init_from`` names a
            preset (:func:`smdnets.engine.experiments.run` resolves it in the run store); a file
            path in ``optim.init_from`` needs none. Training only reads files: it never looks
            for other runs.
        on_state: called with the decision of :func:`run_state` (``"new"``, ``"resume"`` or
            ``"cached"``) before any training: the one decision, which ``smdnets train``
            reports.
    Returns:
        the summary dict (also ``run_dir/summary.json``).
    """
    run_dir = Path(run_dir)
    o = config.optim
    rank, world, own_pg = setup_distributed()
    try:
        if o.batch_size % world:
            raise ValueError(f"optim.batch_size={o.batch_size} is not divisible by {world} ranks")
        train_hash = config_hash(config, scope="train")
        state, summary = run_state(run_dir, train_hash)
        if summary is not None and summary.get("train_hash") != train_hash:
            raise ValueError(
                f"{run_dir} holds a run of another config (train hash "
                f"{summary.get('train_hash')} vs {train_hash}); use another run directory"
            )
        if on_state is not None:
            on_state(state)
        if state == "cached":
            return summary
        session = TrainingSession(
            config=config,
            config_dict=to_dict(config),
            run_dir=run_dir,
            train_hash=train_hash,
            rank=rank,
            world=world,
            device=train_device(),
        )
        return _train(
            session, progress=progress, max_steps=max_steps, init_checkpoint=init_checkpoint
        )
    finally:
        if own_pg:
            dist.destroy_process_group()


def _train(session: TrainingSession, *, progress, max_steps, init_checkpoint) -> dict:
    """Train ``session``'s config on this rank (:func:`fit` checked the run directory).

    Set-up (model, optimiser, resume, loader) runs in a fixed order, which is part of the
    bitwise-resume contract: a resumed run draws the same random numbers as an uninterrupted
    one. Returns the summary (written to ``summary.json`` by rank 0).
    """
    config, o, device = session.config, session.config.optim, session.device
    if session.is_main:
        session.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(session.run_dir / "config.json", session.config_dict, remove_stale=True)

    model, objective, params, optimizer, scheduler = _setup_model_and_optim(config, device)
    _resume_or_init(session, model, optimizer, scheduler, init_checkpoint=init_checkpoint)
    if session.is_main:
        _truncate_log(session.log_path, session.step)

    net = _wrap_for_training(model, objective, world=session.world, device=device)
    autocast, amp_dtype = autocast_context(device, o.amp, cpu_bf16=o.cpu_amp)
    if amp_dtype is not None:
        fp32_head(model, device.type)
    scaler = torch.amp.GradScaler("cuda") if amp_dtype == torch.float16 else None

    loader = _train_loader(
        config, start_step=session.step, rank=session.rank, world=session.world, device=device
    )
    session.end = o.steps if max_steps is None else min(o.steps, int(max_steps))
    bar = tqdm(
        total=o.steps,
        initial=session.step,
        disable=not (progress and session.is_main),
        desc=config.preset or "train",
        dynamic_ncols=True,
    )
    batches = iter(loader)
    session.start_time, session.start_step = time.perf_counter(), session.step
    net.train()
    log_file = open(session.log_path, "a", newline="") if session.is_main else None
    board = tensorboard_writer(session.run_dir) if o.tensorboard and session.is_main else None
    session.last_log = time.perf_counter()
    try:
        writer = csv.DictWriter(log_file, fieldnames=LOG_FIELDS) if log_file else None
        if writer and session.log_path.stat().st_size == 0:
            writer.writeheader()
        while session.step < session.end:
            batch = {
                k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v
                for k, v in next(batches).items()
            }
            lr = optimizer.param_groups[0]["lr"]
            loss, grad_norm = _train_step(
                net,
                batch,
                optimizer,
                scheduler,
                scaler,
                params=params,
                autocast=autocast,
                grad_clip=o.grad_clip,
                step=session.step,
            )
            session.step += 1
            session.loss_sum += loss.item()
            session.loss_count += 1
            bar.update()
            if session.step % o.log_every == 0 or session.step == session.end:
                _log_interval(session, writer, log_file, bar, board, lr=lr, grad_norm=grad_norm)
            _maybe_checkpoint(session, model, optimizer, scheduler)
    finally:
        bar.close()
        del batches  # shuts the loader's worker processes down, also on errors
        if log_file:
            log_file.close()
        if board is not None:
            board.close()
    summary = _summary(session, seconds=time.perf_counter() - session.start_time, amp=amp_dtype)
    if session.is_main:
        atomic_write_json(session.run_dir / "summary.json", summary, remove_stale=True)
    return summary


def _setup_model_and_optim(config: ExperimentConfig, device: torch.device):
    """Seed, then (model on ``device``, objective, trained params, Adam, MultiStepLR)."""
    o = config.optim
    seed_everything(o.seed)
    model = build_model(config, device).to(device)
    objective = build_loss(config)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = build_optimizer(config, params)
    return model, objective, params, optimizer, build_scheduler(o, optimizer)


def build_scheduler(o, optimizer):
    """MultiStepLR (x ``gamma`` at each milestone), after a linear warm-up when
    ``optim.warmup`` > 0: the lr factor at step s is ``min(1, (s + 1) / W) * gamma**k``, k the
    milestones passed. Without warm-up it is PyTorch's MultiStepLR itself (the checkpoints of
    runs trained before the key existed resume unchanged)."""
    import bisect

    milestones, warm = resolve_milestones(o), resolve_warmup(o)
    if warm == 0:
        return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=milestones, gamma=o.gamma)

    def factor(step: int) -> float:
        return min(1.0, (step + 1) / warm) * o.gamma ** bisect.bisect_right(milestones, step)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _resume_or_init(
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


def _wrap_for_training(model, objective, *, world: int, device: torch.device) -> nn.Module:
    """The module a step calls: ``objective(model, batch)``, under DDP when ``world`` > 1."""
    net: nn.Module = _Step(model, objective)
    if world > 1:
        net = sync_batchnorm(net, device)
        net = nn.parallel.DistributedDataParallel(
            net,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True,  # the head is idle for baselines, aux layers for SMD
        )
    return net


def _train_loader(config, *, start_step, rank, world, device) -> DataLoader:
    """This rank's share of the training batches, from ``start_step`` on (resumable order)."""
    o = config.optim
    dataset = build_dataset(config, train=True)
    sampler = ResumableSampler(
        len(dataset),
        batch_size=o.batch_size,
        seed=o.seed,
        start_step=start_step,
        rank=rank,
        world_size=world,
    )
    return DataLoader(
        dataset,
        batch_size=o.batch_size // world,
        sampler=sampler,
        num_workers=o.num_workers,
        collate_fn=_collate(),
        worker_init_fn=worker_init,
        pin_memory=device.type == "cuda",
        generator=torch.Generator().manual_seed(o.seed),
        persistent_workers=o.num_workers > 0,
    )


def _train_step(
    net, batch, optimizer, scheduler, scaler, *, params, autocast, grad_clip, step
) -> tuple[torch.Tensor, torch.Tensor]:
    """One optimiser and scheduler step on ``batch``; returns (loss, gradient norm).

    Raises FloatingPointError on a non-finite loss (``step`` is the number of steps done).
    """
    with autocast:
        loss = net(batch)
    if not torch.isfinite(loss):
        raise FloatingPointError(
            f"non-finite loss {loss.item()} at step {step + 1}; lower optim.lr, enable "
            "optim.grad_clip or check the data (NaN/inf in GT?)"
        )
    optimizer.zero_grad(set_to_none=True)
    (scaler.scale(loss) if scaler else loss).backward()
    if scaler:
        scaler.unscale_(optimizer)
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip or math.inf)
    if scaler:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    scheduler.step()
    return loss, grad_norm


def _log_interval(session: TrainingSession, writer, log_file, bar, board, *, lr, grad_norm):
    """Log the mean loss of the open interval (averaged over ranks) as a row of
    ``train_log.csv`` (and TensorBoard), then start the next interval."""
    mean = torch.tensor([session.loss_sum / session.loss_count], dtype=torch.float64)
    if session.world > 1:
        dist.all_reduce(mean)
        mean /= session.world
    if writer:
        row = {
            "step": session.step,
            "loss": repr(mean.item()),
            "lr": repr(lr),
            "grad_norm": repr(float(grad_norm)),
            "time": f"{session.seconds():.3f}",
        }
        writer.writerow(row)
        log_file.flush()
        bar.set_postfix(loss=f"{mean.item():.4g}")
    if board is not None:  # the same interval, for TensorBoard
        now, step = time.perf_counter(), session.step
        board.add_scalar("train/loss", float(mean.item()), step)
        board.add_scalar("train/lr", lr, step)
        board.add_scalar("train/grad_norm", float(grad_norm), step)
        board.add_scalar(
            "train/seconds_per_step", (now - session.last_log) / session.loss_count, step
        )
        session.last_log = now
    session.loss_sum, session.loss_count = 0.0, 0


def tensorboard_writer(run_dir: Path):
    """A TensorBoard ``SummaryWriter`` on ``<run_dir>/tensorboard`` (``optim.tensorboard``);
    ImportError naming the fix when the optional ``tensorboard`` package is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise ImportError(
            "optim.tensorboard=true logs to TensorBoard, which is not installed: pip install "
            "tensorboard (or leave optim.tensorboard off; train_log.csv is always written)"
        ) from err
    return SummaryWriter(log_dir=str(Path(run_dir) / "tensorboard"))


def _maybe_checkpoint(session: TrainingSession, model, optimizer, scheduler) -> None:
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


def _collate():
    from smdnets.data import collate

    return collate


def _summary(session: TrainingSession, *, seconds: float, amp) -> dict:
    """The run's ``summary.json``: where it stopped, whether it finished, its last logged loss
    and this session's speed and numerics settings (``seconds``: this session's)."""
    config, step, done = session.config, session.step, session.step - session.start_step
    last = None
    if session.log_path.is_file():
        with open(session.log_path, newline="") as f:
            rows = list(csv.DictReader(f))
        last = float(rows[-1]["loss"]) if rows else None
    return {
        "preset": config.preset,
        "profile": config.profile,
        "train_hash": session.train_hash,
        "step": step,
        "steps": config.optim.steps,
        "finished": step >= config.optim.steps,
        "final_loss": last,
        "session_seconds": round(seconds, 3),
        "steps_per_second": round(done / seconds, 4) if seconds > 0 and done else None,
        "world_size": session.world,
        "device": str(session.device),
        "amp_dtype": str(amp) if amp else None,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cudnn": {
            "benchmark": torch.backends.cudnn.benchmark,
            "deterministic": torch.backends.cudnn.deterministic,
            "allow_tf32": torch.backends.cudnn.allow_tf32,
            "matmul_tf32": torch.backends.cuda.matmul.allow_tf32,
        },
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
    }
