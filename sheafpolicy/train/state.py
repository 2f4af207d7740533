"""Training state <-> checkpoint payload: optimizer state as flat tensors, RNG states as JSON.

An optimizer ``state_dict`` is ``{"state": {param_index: {name: tensor | number}},
"param_groups": [...]}``; its tensors go to safetensors as ``"<index>/<name>"``, the rest
(numbers, param groups) to JSON. RNG states (Python ``random``, NumPy's global generator,
torch's CPU generator and, for a run on a GPU, that device's generator) are captured as JSON so
that a resumed run draws the same numbers.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

__all__ = ["capture_rng_state", "optimizer_from_payload", "optimizer_to_payload", "restore_rng_state"]


def optimizer_to_payload(state_dict: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split an optimizer ``state_dict`` into ``(tensors, json_part)``."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, entry in state_dict["state"].items():
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{index}/{name}"] = value
            else:
                scalars.setdefault(str(index), {})[name] = value
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in state_dict["param_groups"]]
    return tensors, {"param_groups": groups, "scalars": scalars}


def optimizer_from_payload(tensors: dict[str, torch.Tensor], payload: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`optimizer_to_payload`."""
    state: dict[int, dict[str, Any]] = {}
    for key, tensor in tensors.items():
        index, _, name = key.partition("/")
        state.setdefault(int(index), {})[name] = tensor
    for index, entry in payload["scalars"].items():
        state.setdefault(int(index), {}).update(entry)
    groups = []
    for group in payload["param_groups"]:
        group = dict(group)
        if "betas" in group:
            group["betas"] = tuple(group["betas"])
        groups.append(group)
    return {"state": state, "param_groups": groups}


def _accelerator(device: torch.device | None) -> Any:
    """``torch.cuda`` / ``torch.mps`` for a device with its own generator, else None (CPU, meta)."""
    return {"cuda": torch.cuda, "mps": getattr(torch, "mps", None)}.get(device.type) if device is not None else None


def capture_rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """The global RNG states as JSON-able values; ``device``: also its generator (``"device"``)."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": [version, list(internal), gauss],
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state().tolist(),
    }
    accelerator = _accelerator(device)
    if accelerator is not None:
        generator = accelerator.get_rng_state(device) if device.type == "cuda" else accelerator.get_rng_state()
        state["device"] = {"type": device.type, "state": generator.tolist()}
    return state


def restore_rng_state(state: dict[str, Any], device: torch.device | None = None) -> None:
    """Inverse of :func:`capture_rng_state`; a device generator state is restored on a device of its type
    (a run resumed on another kind of device continues with that device's seeded generator)."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    accelerator, saved = _accelerator(device), state.get("device")
    if accelerator is not None and saved is not None and saved["type"] == device.type:
        generator = torch.tensor(saved["state"], dtype=torch.uint8)
        if device.type == "cuda":
            accelerator.set_rng_state(generator, device)
        else:
            accelerator.set_rng_state(generator)
