"""One training over several processes (``torchrun``): the ranks, the process group, small collectives.

    torchrun --nproc-per-node K -m sheafpolicy train ...     # K processes, one GPU (or CPU share) each

torchrun gives every process ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and the rendezvous address;
:meth:`Distributed.from_env` reads them (a plain ``python -m sheafpolicy`` is rank 0 of 1). The
trainer joins the process group (``nccl`` on CUDA, ``gloo`` on the CPU; a script may join it
beforehand, then it is reused) and keeps it for the process (``leave()`` ends it), wraps the policy in ``DistributedDataParallel`` (gradients
all-reduced: every rank ends each step with the mean gradient of the global batch) and lets
only rank 0 write. The helpers here carry the little else the ranks must agree on: the start-up
verdict (:meth:`Distributed.from_main`, so that an error on rank 0 stops every rank instead of
leaving them waiting in a collective), loss means and stop signals, and every rank's RNG state
for the checkpoint. Values travel as JSON in uint8 tensors (nothing is pickled).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import torch
import torch.distributed as dist

from sheafpolicy.data.errors import USER_ERRORS

__all__ = ["Distributed", "PROCESS_GROUP_TIMEOUT", "leave", "rank_seed"]

T = TypeVar("T")

#: how long a rank waits in a collective (for example while rank 0 runs a periodic evaluation).
PROCESS_GROUP_TIMEOUT = datetime.timedelta(hours=1)


def rank_seed(seed: int, rank: int) -> int:
    """The global-RNG seed of ``rank``: ``seed`` itself on rank 0 (a 1-process torchrun run is the
    plain run), an independent stream on the others (their training noise must differ)."""
    return seed if rank == 0 else int(np.random.SeedSequence([seed, rank]).generate_state(1, np.uint64)[0])


def leave() -> None:
    """Leave the process group this process joined, if any (at the end of a torchrun job)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _exception_from(names: list[str], message: str) -> BaseException:
    """The error a peer raised, rebuilt as the first of its classes that the CLIs report (else RuntimeError)."""
    known = {cls.__name__: cls for cls in USER_ERRORS}
    for name in names:
        if name in known:
            return known[name](message)
    return RuntimeError(message)


@dataclasses.dataclass
class Distributed:
    """This process's place in a torchrun job (``world_size == 1``: no job, every method is local)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int | None = None  # None: not started by torchrun
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))  # where collectives' tensors live

    @classmethod
    def from_env(cls) -> "Distributed":
        """From torchrun's variables; a ``WORLD_SIZE`` of 1 (or none) is a single process."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        return cls(rank=int(os.environ["RANK"]), world_size=world, local_rank=int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes metrics, checkpoints, evaluations and the config."""
        return self.rank == 0

    def join(self, device: torch.device) -> None:
        """Join the process group (``nccl`` for CUDA, ``gloo`` otherwise) unless this process already has.

        The group stays for the rest of the process (torch cannot join one twice in a torchrun job),
        so that several trainings in one script share it; :func:`leave` ends it (the CLI does).
        """
        if not self.enabled:
            return
        self.device = device if device.type == "cuda" else torch.device("cpu")
        if not dist.is_initialized():
            if device.type == "cuda":
                torch.cuda.set_device(device)
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=PROCESS_GROUP_TIMEOUT)
        if dist.get_world_size() != self.world_size or dist.get_rank() != self.rank:
            raise RuntimeError(f"the process group has rank {dist.get_rank()} of {dist.get_world_size()}, "
                               f"the environment says {self.rank} of {self.world_size}")

    # ------------------------------------------------------------------ collectives
    def _broadcast_bytes(self, data: bytes | None) -> bytes:
        size = torch.tensor([len(data) if data is not None else 0], dtype=torch.int64, device=self.device)
        dist.broadcast(size, src=0)
        buffer = (torch.frombuffer(bytearray(data), dtype=torch.uint8).to(self.device) if self.is_main
                  else torch.empty(int(size), dtype=torch.uint8, device=self.device))
        dist.broadcast(buffer, src=0)
        return buffer.cpu().numpy().tobytes()

    def broadcast_json(self, value: Any = None) -> Any:
        """Rank 0's JSON-able ``value`` on every rank."""
        if not self.enabled:
            return value
        return json.loads(self._broadcast_bytes(json.dumps(value).encode() if self.is_main else None))

    def all_gather_json(self, value: Any) -> list[Any]:
        """Every rank's JSON-able ``value``, in rank order, on every rank."""
        if not self.enabled:
            return [value]
        data = torch.frombuffer(bytearray(json.dumps(value).encode()), dtype=torch.uint8).to(self.device)
        sizes = [torch.zeros(1, dtype=torch.int64, device=self.device) for _ in range(self.world_size)]
        dist.all_gather(sizes, torch.tensor([data.numel()], dtype=torch.int64, device=self.device))
        longest = max(int(s) for s in sizes)
        padded = torch.zeros(longest, dtype=torch.uint8, device=self.device)
        padded[: data.numel()] = data
        gathered = [torch.empty(longest, dtype=torch.uint8, device=self.device) for _ in range(self.world_size)]
        dist.all_gather(gathered, padded)
        return [json.loads(g[: int(s)].cpu().numpy().tobytes()) for g, s in zip(gathered, sizes)]

    def from_main(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on rank 0 only and give its JSON-able result to every rank. If it raises, every
        rank raises (the others an error of the same reported kind, with rank 0's message)."""
        if not self.enabled:
            return fn()
        if self.is_main:
            try:
                result = fn()
            except BaseException as exc:
                self.broadcast_json({"error": [c.__name__ for c in type(exc).__mro__], "message": str(exc)})
                raise
            return self.broadcast_json({"result": result})["result"]
        verdict = self.broadcast_json()
        if "error" in verdict:
            raise _exception_from(verdict["error"], f"rank 0: {verdict['message']}")
        return verdict["result"]

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The mean over ranks of ``values`` (a float tensor; NaN or inf on one rank reaches all)."""
        if not self.enabled:
            return values
        total = values.to(self.device, torch.float64)
        dist.all_reduce(total)
        return (total / self.world_size).to(values)

    def max_int(self, value: int) -> int:
        """The largest ``value`` over ranks (e.g. a signal number that reached any of them)."""
        if not self.enabled:
            return value
        t = torch.tensor([value], dtype=torch.int64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return int(t)

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()
