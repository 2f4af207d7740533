"""Where and how a run computes: the device, the numeric precision, compiled per-agent stacks.

    device = resolve_device("auto")            # cuda (cuda:<LOCAL_RANK> under torchrun) if present, else cpu
    with autocast(device, "bf16"):             # matmuls and convolutions in bfloat16, the rest fp32
        loss = policy.compute_loss(to_device(batch, device))["loss"]
    scaler = grad_scaler(device, "fp16")       # a GradScaler for fp16 (gradients scaled by s, unscaled
                                               # before clipping; a step with inf/nan gradients is skipped)
    compile_stacks(policy)                     # torch.compile every ModuleStack, in place

Device names: ``auto``, ``cpu``, ``cuda``, ``cuda:K``, ``mps``. :func:`check_device_name` checks the
spelling (a config may be written on one machine and run on another); :func:`resolve_device`
checks that the device exists here. Weights are saved from the CPU (safetensors) and loaded
onto the CPU first, so a checkpoint written on one device loads on any other.
"""

from __future__ import annotations

import contextlib
import re
from typing import Any

import torch
from torch import nn
from torch.utils._pytree import tree_map

from sheafpolicy.nn.stacking import ModuleStack

__all__ = [
    "DEVICE_NAMES",
    "PRECISIONS",
    "RECOMPILE_LIMIT",
    "autocast",
    "check_device_name",
    "compile_stacks",
    "grad_scaler",
    "resolve_device",
    "to_device",
]

DEVICE_NAMES = "auto, cpu, cuda, cuda:K or mps"
PRECISIONS = ("fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
_PATTERN = re.compile(r"auto|cpu|mps|cuda(:[0-9]+)?")


def check_device_name(name: str, where: str = "device") -> None:
    """``ValueError`` unless ``name`` is one of :data:`DEVICE_NAMES` (availability is not checked)."""
    if not isinstance(name, str) or not _PATTERN.fullmatch(name):
        raise ValueError(f"{where} must be {DEVICE_NAMES}; got {name!r}")


def resolve_device(name: str, local_rank: int | None = None) -> torch.device:
    """The ``torch.device`` for ``name`` on this machine; ``ValueError`` naming the problem if it has none.

    local_rank: under torchrun, the process's ``LOCAL_RANK``: ``auto`` and ``cuda`` then mean
    ``cuda:<local_rank>`` (one GPU per process), and a fixed ``cuda:K`` is refused.
    """
    check_device_name(name)
    if name == "auto":  # MPS only when asked for: it lacks float64 and some of torch's ops
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if name == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError("device=mps: this machine has no MPS (Apple GPU) backend; use device=cpu or device=auto")
        if local_rank is not None:
            raise ValueError("device=mps cannot run under torchrun (no collective backend for MPS); use device=cpu")
        return torch.device("mps")
    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, but no GPU is visible"
        raise ValueError(f"device={name}: CUDA is not available here (torch {torch.__version__}, {build}); "
                         "use device=cpu or device=auto")
    count = torch.cuda.device_count()
    if name == "cuda":
        index = local_rank or 0
    else:
        if local_rank is not None:
            raise ValueError(f"device={name} under torchrun: every process uses cuda:<LOCAL_RANK>; pass device=cuda")
        index = int(name.split(":")[1])
    if index >= count:
        raise ValueError(f"device=cuda:{index}: this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
    return torch.device("cuda", index)


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}; got {precision!r}")


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """``torch.autocast`` for ``bf16`` / ``fp16`` on ``device``; a no-op context for ``fp32``.

    Under autocast, matmuls and convolutions run in the low precision and reductions, norms and
    losses in float32 (torch's per-op lists); the parameters and their gradients stay float32.
    """
    _check_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ValueError(f"precision=bf16: {torch.cuda.get_device_name(device)} has no bfloat16 support; use fp16 or fp32")
    return torch.autocast(device.type, dtype=_DTYPES[precision])


def grad_scaler(device: torch.device, precision: str) -> torch.amp.GradScaler | None:
    """A ``GradScaler`` for ``fp16`` (its 5-bit exponent underflows small gradients), else ``None``."""
    _check_precision(precision)
    return torch.amp.GradScaler(device.type) if precision == "fp16" else None


def to_device(batch: Any, device: torch.device, non_blocking: bool = False) -> Any:
    """Every tensor of a nested batch (dicts, lists, tuples) on ``device``; a tensor already there is kept."""
    return tree_map(lambda x: x.to(device, non_blocking=non_blocking) if isinstance(x, torch.Tensor) else x, batch)


#: compiled graphs allowed per function: every stack (and every input structure: training batch,
#: batch-1 inference) compiles ``ModuleStack.forward`` anew, and torch's default of 8 would send a
#: policy's 5 stacks x 2 uses back to eager mode.
RECOMPILE_LIMIT = 64


def compile_stacks(module: nn.Module, **options: Any) -> int:
    """``torch.compile`` every :class:`~sheafpolicy.nn.stacking.ModuleStack` in ``module`` (the per-agent
    encoders, heads and predictors) in place (``nn.Module.compile``: the ``state_dict`` keys do not
    change, so checkpoints of compiled and plain runs are interchangeable); returns how many.
    The first call of each stack compiles it (minutes on a CPU, see docs/benchmarks.md)."""
    config = torch._dynamo.config
    limit = "recompile_limit" if hasattr(config, "recompile_limit") else "cache_size_limit"  # the name before torch 2.6
    setattr(config, limit, max(getattr(config, limit), RECOMPILE_LIMIT))
    stacks = [m for m in module.modules() if isinstance(m, ModuleStack)]
    for stack in stacks:
        stack.compile(**options)
    return len(stacks)

