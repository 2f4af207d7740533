"""Noise schedulers from ``diffusers`` (we do not write our own).

``make_noise_scheduler("ddpm" | "ddim", ...)`` with Diffusion Policy's defaults:
``squaredcos_cap_v2`` betas, epsilon prediction, ``clip_sample`` to [-1, 1].
Training adds noise with ``add_noise(x0, eps, k)``: ``x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) eps``;
sampling calls ``set_timesteps(n)`` then ``step(eps_hat, k, x_k).prev_sample`` for each ``k``.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler, DDPMScheduler

__all__ = ["make_noise_scheduler", "move_scheduler", "sample_with_scheduler", "SCHEDULER_KINDS"]

SCHEDULER_KINDS = ("ddpm", "ddim")


def make_noise_scheduler(
    kind: str = "ddpm",
    num_train_timesteps: int = 100,
    beta_schedule: str = "squaredcos_cap_v2",
    prediction_type: str = "epsilon",
    clip_sample: bool = True,
) -> DDPMScheduler | DDIMScheduler:
    """A fresh diffusers scheduler of ``kind`` (``"ddpm"`` for training/ancestral sampling, ``"ddim"`` for few-step sampling)."""
    if num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")
    common = dict(
        num_train_timesteps=num_train_timesteps,
        beta_schedule=beta_schedule,
        prediction_type=prediction_type,
        clip_sample=clip_sample,
    )
    if kind == "ddpm":
        return DDPMScheduler(variance_type="fixed_small", **common)
    if kind == "ddim":
        return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **common)
    raise ValueError(f"unknown scheduler kind {kind!r}; expected one of {SCHEDULER_KINDS}")


def move_scheduler(scheduler, device: torch.device | str) -> None:
    """Move every tensor a scheduler holds (``alphas_cumprod``, ``betas``, ...; they are not module
    buffers) to ``device``, in place. A module holding schedulers calls it from its ``_apply``, so
    that ``module.to(device)`` carries them."""
    for name, value in vars(scheduler).items():
        if isinstance(value, torch.Tensor):
            setattr(scheduler, name, value.to(device))


def sample_with_scheduler(scheduler, denoise, x, num_inference_steps: int, generator=None):
    """Reverse diffusion from noise ``x``: for each ``k`` of ``set_timesteps(num_inference_steps)``,
    ``x <- scheduler.step(denoise(x, k), k, x).prev_sample``; ``denoise(x, k)`` predicts the noise."""
    scheduler.set_timesteps(num_inference_steps)
    for k in scheduler.timesteps:
        x = scheduler.step(denoise(x, k), k, x, generator=generator).prev_sample
    return x
