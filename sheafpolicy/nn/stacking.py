"""``ModuleStack``: many modules of one structure run as one batched call.

The members' parameters are stacked along a new leading axis (``torch.func.stack_module_state``)
and the stacked tensors are the trainable parameters. ``forward(inputs)`` runs the members
either batched -- ``torch.func.vmap`` over ``functional_call`` of one template, so N agents cost
one set of kernels -- or in a Python loop over parameter slices (the reference the batched path
is tested against). Members whose structures differ (heterogeneous agents) fall into separate
groups, each batched on its own.

Without autograd (``torch.no_grad``: inference), groups of at most ``cached_inference_max``
members run cached standalone copies of the members instead, one plain call each: ``vmap`` and
``functional_call`` re-bind every parameter and wrap every op on each call, which at batch 1
costs more than two small networks' own work (``benchmarks/reference_latency.py``), while one
vmapped call for more members costs about as much as for two (N = 4 and 8 agents ran faster
vmapped, N = 2 faster as copies: docs/benchmarks.md). The copies are rebuilt whenever a stacked
tensor changed (an optimiser or EMA step, ``load_state_dict``, a move to another device).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap
from torch.utils._pytree import tree_map

__all__ = ["ModuleStack"]


def _signature(module: nn.Module) -> tuple:
    shapes = tuple((name, tuple(t.shape)) for name, t in module.state_dict().items())
    return repr(module), shapes


def _slot(name: str) -> str:
    return name.replace(".", ":")  # parameter names may not contain "."


class _Group(nn.Module):
    """Members of one structure: stacked parameters ``[n, ...]`` and a meta-device template."""

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__()
        params, buffers = stack_module_state(list(members))
        self.param_names = tuple(params)
        self.buffer_names = tuple(buffers)
        for name, value in params.items():
            self.register_parameter(_slot(name), nn.Parameter(value.detach().clone()))
        for name, value in buffers.items():
            self.register_buffer(_slot(name), value.detach().clone())
        self._template = [copy.deepcopy(members[0]).to("meta")]  # a list hides it from nn.Module registration
        self.size = len(members)
        self._cache: list[nn.Module] = []  # standalone copies for inference (call_cached)
        self._cache_stamp: tuple | None = None

    def tensors(self) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        return (
            {n: getattr(self, _slot(n)) for n in self.param_names},
            {n: getattr(self, _slot(n)) for n in self.buffer_names},
        )

    def member_tensors(self, i: int) -> dict[str, torch.Tensor]:
        params, buffers = self.tensors()
        return {n: t[i] for n, t in {**params, **buffers}.items()}

    def call_one(self, i: int, args: tuple) -> Any:
        return functional_call(self._template[0], self.member_tensors(i), args)

    def call_all(self, args: tuple) -> Any:
        """``args``: a pytree whose tensors have a leading member axis ``[n, ...]``."""
        template = self._template[0]
        params, buffers = self.tensors()
        return vmap(lambda p, b, a: functional_call(template, (p, b), a))(params, buffers, args)

    def _stamp(self) -> tuple:
        params, buffers = self.tensors()
        return tuple((id(t), t._version) for t in (*params.values(), *buffers.values()))

    def call_cached(self, i: int, args: tuple) -> Any:
        """Member ``i`` as a standalone module, copied once per change of the stacked tensors."""
        stamp = self._stamp()
        if self._cache_stamp != stamp:
            self._cache = [self.materialize(j).eval() for j in range(self.size)]
            self._cache_stamp = stamp
        return self._cache[i](*args)

    def materialize(self, i: int) -> nn.Module:
        module = copy.deepcopy(self._template[0]).to_empty(device=next(iter(self.tensors()[0].values())).device)
        with torch.no_grad():
            module.load_state_dict({n: t.detach().clone() for n, t in self.member_tensors(i).items()})
        return module


class ModuleStack(nn.Module):
    """``ModuleStack(modules)``; ``forward(inputs, batched=True)`` with ``inputs[i]`` the argument tuple of member ``i``.

    Returns the list of the members' outputs, in member order. ``member(i)`` is a standalone
    module holding a copy of member ``i``'s current weights.
    """

    #: groups up to this size run cached standalone copies without autograd (module docstring)
    cached_inference_max = 2

    def __init__(self, modules: Sequence[nn.Module]):
        super().__init__()
        if not modules:
            raise ValueError("ModuleStack needs at least one module")
        order: dict[tuple, list[int]] = {}
        for i, m in enumerate(modules):
            order.setdefault(_signature(m), []).append(i)
        self.groups = nn.ModuleList(_Group([modules[i] for i in idx]) for idx in order.values())
        self.group_members = tuple(tuple(idx) for idx in order.values())
        self.where = {i: (g, j) for g, idx in enumerate(self.group_members) for j, i in enumerate(idx)}
        self.size = len(modules)

    def __len__(self) -> int:
        return self.size

    def forward(self, inputs: Sequence[tuple], batched: bool = True) -> list[Any]:
        if len(inputs) != self.size:
            raise ValueError(f"ModuleStack of {self.size} members got {len(inputs)} inputs")
        out: list[Any] = [None] * self.size
        for group, idx in zip(self.groups, self.group_members):
            if not torch.is_grad_enabled() and len(idx) <= self.cached_inference_max:
                for j, i in enumerate(idx):
                    out[i] = group.call_cached(j, tuple(inputs[i]))
            elif batched and len(idx) > 1:
                stacked = tree_map(lambda *xs: torch.stack(xs), *[tuple(inputs[i]) for i in idx])
                result = group.call_all(stacked)
                for j, i in enumerate(idx):
                    out[i] = tree_map(lambda t: t[j], result)
            else:
                for j, i in enumerate(idx):
                    out[i] = group.call_one(j, tuple(inputs[i]))
        return out

    def member(self, i: int) -> nn.Module:
        g, j = self.where[i]
        return self.groups[g].materialize(j)
