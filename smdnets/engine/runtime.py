"""Process and device set-up of a training run: torchrun ranks, global RNG states, the CPU
kernels (:func:`pin_cpu_isa`), the CUDA settings, autocast and the fp32 head (used by
:mod:`smdnets.engine.train`).
"""

from __future__ import annotations

import os
import platform
import random
import warnings
from contextlib import nullcontext

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "CPU_ISA_ENV",
    "DETERMINISTIC_ENV",
    "PINNED_CPU_ISA",
    "autocast_context",
    "check_device",
    "configure_cuda",
    "fp32_head",
    "numerics_tag",
    "pin_cpu_isa",
    "REFERENCE_NUMERICS",
    "rng_state",
    "seed_everything",
    "set_rng_state",
    "setup_distributed",
    "train_device",
    "worker_init",
]

#: Set to ``1`` to trade CUDA speed for run-to-run agreement (see :func:`configure_cuda`).
DETERMINISTIC_ENV = "SMDNETS_DETERMINISTIC"


def setup_distributed() -> tuple[int, int, bool]:
    """(rank, world_size, initialised here) from torchrun's environment."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, False
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), False
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend)
    return dist.get_rank(), dist.get_world_size(), True


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (1 << 32))  # noqa: NPY002 (the global state is what we pin)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """Global RNG states as plain lists (picklable for all_gather_object and weights_only)."""
    np_state = np.random.get_state()  # noqa: NPY002
    py_version, py_internal, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state().tolist(),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": [py_version, list(py_internal), py_gauss],
    }
    if torch.cuda.is_available():
        state["cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))  # noqa: NPY002
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])


def worker_init(worker_id: int) -> None:
    # Items are seeded by their draw index; this only pins stray global randomness in workers.
    seed = torch.initial_seed() % (1 << 32)
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002


#: ``native`` lets PyTorch pick the widest CPU kernels (faster, numbers differ by machine).
CPU_ISA_ENV = "SMDNETS_CPU_ISA"
#: The x86 CPU kernels the committed reference numbers were computed with: oneDNN's
#: convolutions and ATen's vectorised loops at AVX2 width.
PINNED_CPU_ISA = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}


def pin_cpu_isa() -> str:
    """Pin PyTorch's x86 CPU kernels to AVX2 so that trainings agree bit for bit across machines.

    PyTorch picks its CPU kernels by what the processor offers: on an AVX-512 machine oneDNN's
    convolutions and ATen's reductions use 16-float vectors instead of 8, which changes the
    order of float additions. The first logged loss of a ``cpu`` PSMNet training then differs
    in the 5th digit, and 1000 steps later a seed may have left the regression plateau on one
    machine and not on the other. Pinned, an AVX-512 machine reproduces the numbers of an
    AVX2-only one to the last bit (about 15-20 % slower per step). The book build, ``make
    reproduce``, the rebuilds, the ``smdnets`` commands that train or evaluate
    (:data:`smdnets.cli.PINNED_COMMANDS`) and the test suite call this first; ``predict`` and
    ``bench`` keep the machine's own kernels unless ``SMDNETS_CPU_ISA=avx2`` (bfloat16 on an
    AVX-512 machine is 12x slower pinned). ``SMDNETS_CPU_ISA=native`` opts out everywhere.
    Variables the caller set already are kept. Not x86 (e.g. aarch64): nothing is pinned.

    Returns:
        The CPU capability PyTorch uses (``torch.backends.cpu.get_cpu_capability()``).
    """
    native = os.environ.get(CPU_ISA_ENV, "").strip().lower() == "native"
    if not native and platform.machine().lower() in ("x86_64", "amd64"):
        for key, value in PINNED_CPU_ISA.items():
            os.environ.setdefault(key, value)
    capability = torch.backends.cpu.get_cpu_capability()
    wanted = os.environ.get("ATEN_CPU_CAPABILITY", "").upper()
    if not native and wanted and capability != wanted:
        # the capability is fixed at the first CPU kernel call of the process
        warnings.warn(
            f"PyTorch already chose its {capability} CPU kernels before pin_cpu_isa() ran, so "
            f"numbers may differ in the last bits from the reference ({wanted}); call it before "
            "any tensor operation, or start the process with "
            + " ".join(f"{k}={v}" for k, v in PINNED_CPU_ISA.items()),
            RuntimeWarning,
            stacklevel=2,
        )
    return capability


#: What the committed ``cpu`` reference was trained on: one process, one thread, AVX2 kernels.
#: Two threads split some reductions in another order (the first logged losses of a ``cpu``
#: PSMNet training differ in the 5th digit), so the thread count is part of it.
REFERENCE_NUMERICS = {"cpu_capability": "AVX2", "threads": 1, "world_size": 1}


def numerics_tag() -> str:
    """How a CPU training in this process would differ from :data:`REFERENCE_NUMERICS`.

    ``""`` on the reference numerics (and on CUDA, which has no reference), else e.g.
    ``"avx512-t2"`` (the kernels' capability, the thread count, ``w<N>`` for N torchrun ranks).
    :func:`smdnets.engine.experiments.run_dir_for` appends it to the run key, so a run trained
    on other kernels or threads can never be taken for a reference run.
    """
    if torch.cuda.is_available():
        return ""
    capability = torch.backends.cpu.get_cpu_capability()
    threads = torch.get_num_threads()
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    ref = REFERENCE_NUMERICS
    parts = []
    if capability != ref["cpu_capability"]:
        parts.append(capability.lower())
    if threads != ref["threads"]:
        parts.append(f"t{threads}")
    if world != ref["world_size"]:
        parts.append(f"w{world}")
    return "-".join(parts)


def configure_cuda(*, deterministic: bool = False) -> None:
    """The documented CUDA settings of a training run (recorded in ``summary.json``).

    Default (fast): cuDNN autotuning on (crops have a fixed size, so the tuned kernels pay
    off), TF32 as PyTorch defaults it. ``deterministic=True`` (``SMDNETS_DETERMINISTIC=1``):
    autotuning off, deterministic cuDNN/cuBLAS algorithms (``CUBLAS_WORKSPACE_CONFIG``), TF32
    off, and :func:`torch.use_deterministic_algorithms` in warn-only mode. Warn-only because
    the backward passes of ``grid_sample`` (the head's feature queries) and trilinear
    interpolation (PSMNet's logits) accumulate with atomic adds on CUDA and have no
    deterministic kernel: even then runs agree to float rounding, not bit for bit; the stated
    tolerance is checked by ``tests/test_determinism.py::test_cuda_run_to_run`` on a GPU.
    """
    if deterministic:
        # must be set before the first cuBLAS handle is created; harmless if already set
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.use_deterministic_algorithms(True, warn_only=True)
    else:
        torch.backends.cudnn.benchmark = True
        torch.backends.cudnn.deterministic = False


def check_device(device) -> torch.device:
    """``device`` as a :class:`torch.device`, if this machine has it; ValueError saying which
    device is missing otherwise (not a later, misleading load error)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(
            f"device {device!r} is not a device name (e.g. cpu, cuda, cuda:1): {err}"
        ) from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else "no CUDA device found"
            raise ValueError(
                f"device {device!r}: CUDA is not available on this machine "
                f"(torch {torch.__version__}, {build}); use --device cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {device!r}: MPS is not available on this machine")
    return dev


def train_device() -> torch.device:
    """This rank's CUDA device (configured by :func:`configure_cuda`), else the CPU."""
    if torch.cuda.is_available():
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        configure_cuda(deterministic=os.environ.get(DETERMINISTIC_ENV, "") == "1")
        return device
    return torch.device("cpu")


def autocast_context(device: torch.device, enabled: bool, *, cpu_bf16: bool = False):
    """(context, dtype) of the training forward.

    Args:
        device: the training device.
        enabled: ``optim.amp``: on CUDA, bf16 autocast where supported, else fp16.
        cpu_bf16: ``optim.cpu_amp``: on CPU, bf16 autocast (off by default).

    Returns:
        (autocast context or nullcontext, the autocast dtype or None).
    """
    if device.type == "cuda" and enabled:
        dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.autocast(device_type="cuda", dtype=dtype), dtype
    if device.type == "cpu" and cpu_bf16:
        return torch.autocast(device_type="cpu", dtype=torch.bfloat16), torch.bfloat16
    return nullcontext(), None


def fp32_head(model: nn.Module, device_type: str = "cuda") -> None:
    """Run the SMD head outside autocast: in bf16, mu = max_disp * sigmoid would be quantized
    to ~1 px at max_disp 256 (8-bit mantissa). Instance attribute: the state dict is unchanged.

    Args:
        model: an SMDNet; device_type: the autocast backend to disable ("cuda" or "cpu").
    """
    forward = model.head.forward

    def head_forward(features: torch.Tensor):
        with torch.autocast(device_type=device_type, enabled=False):
            return forward(features.float())

    model.head.forward = head_forward
