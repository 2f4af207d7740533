"""Turning one agent's raw observation dict into the policy's normalised tensors.

Raw (env / dataset): low-dim ``float [B, T, D]``; images ``uint8 [B, T, H, W, 3]`` (or float
``[B, T, 3, H, W]`` in [0, 1]). Prepared: low-dim min-max normalised; images ``float [B, n_obs, 3, h, w]``
in [-1, 1], randomly cropped in training and centre-cropped otherwise. Only the first
``n_obs_steps`` frames are used (Diffusion Policy's convention when a sampler returns more).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from sheafpolicy.nn.encoders import crop_images
from sheafpolicy.nn.normalizer import Normalizer, is_image_key

__all__ = ["image_hw", "crop_size", "observation_batch", "prepare_observation", "member_lowdim_keys", "lowdim_condition"]


def image_hw(shape: tuple[int, ...]) -> tuple[int, int]:
    """``(H, W)`` of an image shape given as ``(H, W, 3)`` or ``(3, H, W)``."""
    return (shape[0], shape[1]) if shape[-1] == 3 and shape[0] != 3 else (shape[1], shape[2])


def crop_size(shape: tuple[int, ...], fraction: float) -> tuple[int, int]:
    h, w = image_hw(shape)
    return max(1, round(h * fraction)), max(1, round(w * fraction))


def observation_batch(history, n_obs_steps: int | None = None) -> dict[str, dict[str, Tensor]]:
    """The ``predict_action`` batch of one episode: ``history`` is the env's observations
    ``[{agent: {key: array}}, ...]`` (what ``reset`` / ``step`` return), oldest first; returns
    ``{agent: {key: [1, T, ...]}}`` (images stay uint8). ``n_obs_steps`` keeps the newest ``T`` and,
    like the sampler, repeats the oldest frame when the episode has fewer.
    """
    frames = list(history)
    if not frames or not all(isinstance(f, Mapping) for f in frames):
        raise ValueError("observation_batch: history must be a non-empty list of env observations {agent: {key: array}}")
    if n_obs_steps is not None:
        if n_obs_steps < 1:
            raise ValueError(f"observation_batch: n_obs_steps must be >= 1, got {n_obs_steps}")
        frames = [frames[0]] * max(0, n_obs_steps - len(frames)) + frames[-n_obs_steps:]
    return {agent: {key: torch.from_numpy(np.stack([np.asarray(f[agent][key]) for f in frames]))[None]
                    for key in frames[0][agent]} for agent in frames[0]}


def _as_tensor(x, key: str) -> Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, Tensor):
        raise TypeError(f"observation {key!r} must be a tensor or numpy array, got {type(x).__name__}")
    return x


def prepare_observation(
    obs: Mapping[str, Tensor],
    shapes: Mapping[str, tuple[int, ...]],
    normalizer: Normalizer,
    prefix: str,
    n_obs_steps: int,
    crop_fraction: float,
    train: bool,
    device: torch.device | None = None,
) -> dict[str, Tensor]:
    """Prepare ``obs`` (one agent's ``{subkey: [B, T, ...]}``) for its encoders; ``prefix`` names the
    agent's normaliser keys (``"<prefix>/<subkey>"``)."""
    if not isinstance(obs, Mapping):
        raise TypeError(f"observation of {prefix!r} must be a dict of arrays, got {type(obs).__name__}")
    missing = [k for k in shapes if k not in obs]
    if missing:
        raise ValueError(f"observation of {prefix!r} lacks keys {missing}")
    out = {}
    for key, shape in shapes.items():
        x = _as_tensor(obs[key], f"{prefix}/{key}")
        if device is not None:
            x = x.to(device)
        if x.ndim != (5 if is_image_key(key) else 3):
            raise ValueError(f"observation {prefix}/{key} must be [B, T, ...] with shape {shape} per frame, got "
                             f"{tuple(x.shape)} (observation_batch(history) stacks an env's observations into one)")
        if x.shape[1] < n_obs_steps:
            raise ValueError(f"observation {prefix}/{key} has {x.shape[1]} steps, the policy needs n_obs_steps={n_obs_steps}")
        x = x[:, :n_obs_steps]
        if is_image_key(key):
            h, w = image_hw(shape)
            if tuple(x.shape[-3:]) == (h, w, 3):
                x = x.permute(0, 1, 4, 2, 3)
            elif tuple(x.shape[-3:]) != (3, h, w):
                raise ValueError(f"image {prefix}/{key} must be [B, T, {h}, {w}, 3] or [B, T, 3, {h}, {w}], got {tuple(x.shape)}")
            x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
            x = crop_images(normalizer.normalize(key, x), crop_size(shape, crop_fraction), random=train)
        else:
            if tuple(x.shape[2:]) != tuple(shape):
                raise ValueError(f"observation {prefix}/{key} must be [B, T, {shape[0]}], got {tuple(x.shape)}")
            x = normalizer.normalize(f"{prefix}/{key}", x.float())
        out[key] = x
    return out


def member_lowdim_keys(cfg) -> list[list[tuple[str, str]]]:
    """Per member of a ``PolicyConfig``'s policy (agent; the one joint network for ``cdp``) the sorted
    ``(agent, subkey)`` low-dim observations that condition its head with ``raw_lowdim_to_head``."""
    per_agent = [[(a, k) for k in sorted(cfg.obs_shapes[a]) if not is_image_key(k)] for a in cfg.agents]
    return [sorted(x for keys in per_agent for x in keys)] if cfg.method == "cdp" else per_agent


def lowdim_condition(prepared: Mapping[str, Mapping[str, Tensor]], keys: list[tuple[str, str]]) -> Tensor:
    """``{agent: prepared observation}`` -> the ``keys``' normalised ``[B, n_obs, D]`` values, each
    flattened and concatenated: ``[B, sum n_obs * D]``."""
    return torch.cat([prepared[a][k].flatten(1) for a, k in keys], dim=-1)
