"""What a training writes as it goes: ``train_log.csv``, its TensorBoard scalars, ``summary.json``.

``train_log.csv`` has one row per logging interval (:data:`LOG_FIELDS`: step, loss = mean over
the interval and the ranks, lr, grad_norm, time = cumulative training seconds); a resumed run
first drops the rows after its checkpoint (:func:`truncate_log`), so that the log is the one
an uninterrupted run writes. ``summary.json`` (:func:`session_summary`) says where the run
stopped and how fast this session trained.
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import torch
import torch.distributed as dist

from smdnets.engine.session import TrainingSession
from smdnets.files import atomic_write_text

__all__ = ["LOG_FIELDS", "log_interval", "session_summary", "tensorboard_writer", "truncate_log"]

LOG_FIELDS = ("step", "loss", "lr", "grad_norm", "time")


def truncate_log(path: Path, step: int) -> None:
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


def log_interval(session: TrainingSession, writer, log_file, bar, board, *, lr, grad_norm):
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


def session_summary(session: TrainingSession, *, seconds: float, amp) -> dict:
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
