"""Training: run configs, the trainer, checkpoints (safetensors + JSON), metrics."""

from sheafpolicy.train.build import build_policy, load_policy
from sheafpolicy.train.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, save_checkpoint
from sheafpolicy.train.cli import train_run
from sheafpolicy.train.config import TrainConfig, load_config
from sheafpolicy.train.trainer import Trainer, TrainingInterrupted, seed_everything

__all__ = [
    "CheckpointError",
    "TrainConfig",
    "Trainer",
    "TrainingInterrupted",
    "build_policy",
    "latest_checkpoint",
    "load_checkpoint",
    "load_config",
    "load_policy",
    "save_checkpoint",
    "seed_everything",
    "train_run",
]
