"""Observation encoders: an MLP for low-dim keys, a GroupNorm ResNet-18 with spatial-softmax
pooling for images, and ``ObservationEncoder`` that turns a dict of ``n_obs_steps`` frames into one
embedding.

The ResNet is written in plain torch because torchvision cannot be imported beside the CPU
torch build used here; it is trained from scratch (no pretrained weights), with GroupNorm in
place of BatchNorm as in Diffusion Policy. Images are cropped by ``crop_images`` before encoding:
a random crop in training, the centre crop in evaluation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from sheafpolicy.nn.normalizer import is_image_key

__all__ = ["MLP", "ResNet18GN", "SpatialSoftmax", "ObservationEncoder", "crop_images"]


class MLP(nn.Sequential):
    """``Linear -> Mish`` for each hidden width, then a final ``Linear``: ``[..., in] -> [..., out]``."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int):
        dims = (in_dim, *hidden)
        layers: list[nn.Module] = []
        for i, o in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(i, o), nn.Mish()]
        layers.append(nn.Linear(dims[-1], out_dim))
        super().__init__(*layers)


def _group_norm(channels: int) -> nn.GroupNorm:
    # Diffusion Policy's replacement of BatchNorm: one group per 16 channels.
    return nn.GroupNorm(max(1, channels // 16), channels)


class _BasicBlock(nn.Module):
    """ResNet basic block: ``relu(GN(conv(relu(GN(conv(x))))) + shortcut(x))``."""

    def __init__(self, in_channels: int, out_channels: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(out_channels)
        self.shortcut = (
            nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), _group_norm(out_channels))
            if stride != 1 or in_channels != out_channels
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.relu(self.norm1(self.conv1(x)))
        return torch.relu(self.norm2(self.conv2(out)) + self.shortcut(x))


class SpatialSoftmax(nn.Module):
    """Keypoints ``(E[x], E[y])`` under ``softmax`` over pixels of ``K`` 1x1-conv maps: ``[B, C, H, W] -> [B, 2K]``."""

    def __init__(self, in_channels: int, num_keypoints: int):
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.keypoints(x)
        h, w = maps.shape[-2:]
        attention = torch.softmax(maps.flatten(-2), dim=-1)  # [B, K, H*W]
        ys, xs = torch.meshgrid(
            torch.linspace(-1.0, 1.0, h, device=x.device), torch.linspace(-1.0, 1.0, w, device=x.device), indexing="ij"
        )
        expected_x = (attention * xs.reshape(-1)).sum(-1)
        expected_y = (attention * ys.reshape(-1)).sum(-1)
        return torch.cat([expected_x, expected_y], dim=-1)


class ResNet18GN(nn.Module):
    """ResNet-18 (4 stages of 2 basic blocks, widths ``w, 2w, 4w, 8w``) with GroupNorm and
    spatial-softmax pooling, then a Linear: ``[B, 3, H, W] -> [B, feature_dim]``. ``w=64`` is the
    standard ResNet-18."""

    def __init__(self, width: int = 64, num_keypoints: int = 32, feature_dim: int = 64):
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, 2, 3, bias=False), _group_norm(width), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        stages, channels = [], width
        for n, out in enumerate((width, 2 * width, 4 * width, 8 * width)):
            stride = 1 if n == 0 else 2
            stages += [_BasicBlock(channels, out, stride), _BasicBlock(out, out, 1)]
            channels = out
        self.stages = nn.Sequential(*stages)
        self.pool = SpatialSoftmax(channels, num_keypoints)
        self.project = nn.Linear(2 * num_keypoints, feature_dim)
        self.feature_dim = feature_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(self.pool(self.stages(self.stem(x))))


def crop_images(x: torch.Tensor, size: tuple[int, int], random: bool, generator: torch.Generator | None = None) -> torch.Tensor:
    """Crop ``x [..., C, H, W]`` to ``[..., C, h, w]``: an independent random window per image, or the centre."""
    h, w = size
    H, W = x.shape[-2:]
    if h > H or w > W:
        raise ValueError(f"crop {size} is larger than the image {(H, W)}")
    if not random:
        top, left = (H - h) // 2, (W - w) // 2
        return x[..., top : top + h, left : left + w]
    lead = x.shape[:-3]
    flat = x.reshape(-1, *x.shape[-3:])
    m = flat.shape[0]
    top = torch.randint(0, H - h + 1, (m,), generator=generator, device=x.device)
    left = torch.randint(0, W - w + 1, (m,), generator=generator, device=x.device)
    rows = (top[:, None] + torch.arange(h, device=x.device))[:, :, None]  # [m, h, 1]
    cols = (left[:, None] + torch.arange(w, device=x.device))[:, None, :]  # [m, 1, w]
    picked = flat.permute(0, 2, 3, 1)[torch.arange(m, device=x.device)[:, None, None], rows, cols]  # [m, h, w, C]
    return picked.permute(0, 3, 1, 2).reshape(*lead, x.shape[-3], h, w)


class ObservationEncoder(nn.Module):
    """``{key: [B, T, ...]} -> [B, out_dim]``.

    Per frame: each image key (``[3, h, w]``, already normalised and cropped) gets its own
    ``ResNet18GN``; low-dim keys (``[D]``) are used as they are; the per-frame features are
    concatenated, the ``T = n_obs_steps`` frames flattened, and an MLP plus a LayerNorm without
    affine parameters gives the embedding (fixed scale, so a loss on it cannot shrink it away).
    """

    def __init__(
        self,
        shapes: Mapping[str, Sequence[int]],
        n_obs_steps: int,
        out_dim: int,
        hidden: Sequence[int] = (128,),
        image_width: int = 64,
        image_features: int = 64,
        num_keypoints: int = 32,
    ):
        super().__init__()
        if not shapes:
            raise ValueError("ObservationEncoder needs at least one observation key")
        self.keys = tuple(sorted(shapes))
        self.image_keys = tuple(k for k in self.keys if is_image_key(k))
        self.lowdim_keys = tuple(k for k in self.keys if not is_image_key(k))
        for k in self.lowdim_keys:
            if len(shapes[k]) != 1:
                raise ValueError(f"low-dim key {k!r} must have shape (D,), got {tuple(shapes[k])}")
        self.cameras = nn.ModuleDict(
            {k.replace("/", "|"): ResNet18GN(image_width, num_keypoints, image_features) for k in self.image_keys}
        )
        per_frame = len(self.image_keys) * image_features + sum(int(shapes[k][0]) for k in self.lowdim_keys)
        self.n_obs_steps = n_obs_steps
        self.mlp = MLP(n_obs_steps * per_frame, hidden, out_dim)
        self.norm = nn.LayerNorm(out_dim, elementwise_affine=False)
        self.out_dim = out_dim

    def extra_repr(self) -> str:
        return f"keys={list(self.keys)}, n_obs_steps={self.n_obs_steps}"

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        missing = [k for k in self.keys if k not in obs]
        if missing:
            raise ValueError(f"observation lacks keys {missing}")
        feats = []
        for k in self.image_keys:
            x = obs[k]
            b, t = x.shape[:2]
            feats.append(self.cameras[k.replace("/", "|")](x.reshape(b * t, *x.shape[2:])).reshape(b, t, -1))
        feats += [obs[k] for k in self.lowdim_keys]
        x = torch.cat(feats, dim=-1)
        if x.shape[1] != self.n_obs_steps:
            raise ValueError(f"expected {self.n_obs_steps} observation steps, got {x.shape[1]}")
        return self.norm(self.mlp(x.flatten(1)))
