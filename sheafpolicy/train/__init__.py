"""Training: run configs, the trainer, checkpoints (safetensors + JSON), metrics."""

from sheafpolicy.train.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, save_checkpoint
from sheafpolicy.train.config import TrainConfig, load_config
from sheafpolicy.train.trainer import Trainer, seed_everything

__all__ = [
    "CheckpointError",
    "TrainConfig",
    "Trainer",
    "latest_checkpoint",
    "load_checkpoint",
    "load_config",
    "save_checkpoint",
    "seed_everything",
]
