"""Training: ``fit(config, run_dir)``, resumable, deterministic, AMP on CUDA, DDP under torchrun.

The loop is deliberately plain (nanoGPT style): build model / data / loss from the config
(:mod:`smdnets.engine.builders`), then ``step`` from the checkpoint's step to ``optim.steps``:
forward + loss, backward, clip, Adam, MultiStepLR. What makes it reproducible:

- **Data order**: :class:`~smdnets.engine.training_data.ResumableSampler` yields
  ``(index, draw)`` keys; the permutation of epoch e is derived from ``(seed, e)`` and every
  item's augmentation and points from ``(seed, draw)``
  (:class:`~smdnets.engine.training_data.TrainItems`). Resuming at step s restarts the stream at
  draw ``s * batch_size``: the same batches as an uninterrupted run, for any ``num_workers``
  (tiny/cpu use 0 workers: on 2 cores worker start-up costs more than it saves).
- **State**: ``run_dir/checkpoint.pt`` (atomic, :mod:`smdnets.engine.checkpoint`) holds model,
  optimiser, scheduler, step, config and the torch / numpy / python / CUDA RNG states, so a
  run killed at any moment and resumed ends with bit-identical weights on CPU
  (:mod:`smdnets.engine.session` saves and restores it).
- **Idempotence**: a finished run (``summary.json`` with ``finished``) is returned as is.

Files in ``run_dir``: ``config.json``, ``checkpoint.pt``, ``train_log.csv`` (step, loss = mean
over the logging interval, lr, grad_norm, time = cumulative training seconds) and
``summary.json`` (their content: :mod:`smdnets.engine.train_log`). Under ``torchrun`` (env
RANK / WORLD_SIZE) the global batch is split across ranks (gloo on CPU, nccl on CUDA), BatchNorm
uses global-batch statistics (SyncBatchNorm on CUDA, an all-reduce BatchNorm on CPU) so the loss
curve matches one process with the same global batch, and only rank 0 writes.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm  # text bars everywhere: tqdm.auto warns in kernels without ipywidgets

from smdnets.engine.builders import build_loss, build_model, build_optimizer, sync_batchnorm
from smdnets.engine.config import (
    ExperimentConfig,
    config_hash,
    resolve_milestones,
    resolve_warmup,
    to_dict,
)
from smdnets.engine.runtime import (
    autocast_context,
    fp32_head,
    seed_everything,
    setup_distributed,
    train_device,
    worker_init,
)
from smdnets.engine.session import TrainingSession, maybe_checkpoint, resume_or_init, run_state
from smdnets.engine.train_log import (
    LOG_FIELDS,
    log_interval,
    session_summary,
    tensorboard_writer,
    truncate_log,
)
from smdnets.engine.training_data import ResumableSampler, build_dataset
from smdnets.files import atomic_write_json

__all__ = ["build_scheduler", "fit"]


# ---------------------------------------------------------------------------------------------
# The step module


class _Step(nn.Module):
    """model + objective in one module, so DDP sees the loss computation as its forward."""

    def __init__(self, model: nn.Module, objective: nn.Module) -> None:
        super().__init__()
        self.model, self.objective = model, objective

    def forward(self, batch: dict) -> torch.Tensor:
        return self.objective(self.model, batch)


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
        on_state: called with the decision of :func:`~smdnets.engine.session.run_state`
            (``"new"``, ``"resume"`` or ``"cached"``) before any training: the one decision,
            which ``smdnets train`` reports.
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
    resume_or_init(session, model, optimizer, scheduler, init_checkpoint=init_checkpoint)
    if session.is_main:
        truncate_log(session.log_path, session.step)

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
                log_interval(session, writer, log_file, bar, board, lr=lr, grad_norm=grad_norm)
            maybe_checkpoint(session, model, optimizer, scheduler)
    finally:
        bar.close()
        del batches  # shuts the loader's worker processes down, also on errors
        if log_file:
            log_file.close()
        if board is not None:
            board.close()
    summary = session_summary(
        session, seconds=time.perf_counter() - session.start_time, amp=amp_dtype
    )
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


def _collate():
    from smdnets.data import collate

    return collate
