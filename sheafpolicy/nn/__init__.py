"""Neural building blocks: Diffusion Policy's U-Net, observation encoders, normaliser, EMA,
diffusers schedulers, a residual-MLP denoiser, and ``ModuleStack`` (N agents' networks as one vmapped call)."""

from sheafpolicy.nn.ema import EMA
from sheafpolicy.nn.mlp_head import ConditionalResidualMLP
from sheafpolicy.nn.encoders import MLP, ObservationEncoder, ResNet18GN, SpatialSoftmax, crop_images
from sheafpolicy.nn.normalizer import Normalizer, is_image_key
from sheafpolicy.nn.schedulers import SCHEDULER_KINDS, make_noise_scheduler, sample_with_scheduler
from sheafpolicy.nn.stacking import ModuleStack
from sheafpolicy.nn.unet import ConditionalUnet1D, SinusoidalPosEmb

__all__ = [
    "EMA",
    "MLP",
    "ConditionalResidualMLP",
    "ConditionalUnet1D",
    "ModuleStack",
    "Normalizer",
    "ObservationEncoder",
    "ResNet18GN",
    "SCHEDULER_KINDS",
    "SinusoidalPosEmb",
    "SpatialSoftmax",
    "crop_images",
    "is_image_key",
    "make_noise_scheduler",
    "sample_with_scheduler",
]
