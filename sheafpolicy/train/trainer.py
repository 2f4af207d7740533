"""The training loop: AdamW + cosine warm-up schedule + EMA + gradient clipping, resumable.

One optimizer step ``s`` (0-based) does::

    batch  = dataset[sampler.batch(s)]              # StepBatchSampler: a function of (seed, s)
    loss   = policy.compute_loss(batch)["loss"]
    loss.backward(); clip_grad_norm_(grad_clip); AdamW.step(); lr_scheduler.step(); ema.update(policy)

Checkpoints (every ``checkpoint_every`` steps and at the end) hold the model, EMA and
optimizer tensors (safetensors) and the step, config, scheduler state and RNG states (JSON),
so ``fit(resume=True)`` continues with bit-identical losses on CPU.

Nothing is lost: ``fit`` holds an exclusive lock on ``run_dir`` (a second writer gets
``LockedError`` at once), a fresh run refuses a directory that holds any run, a resumed run
refuses another config or another dataset (``extra_state["dataset_fingerprint"]``), and
SIGINT / SIGTERM finish the current step, write a checkpoint and raise
:class:`TrainingInterrupted`. A non-finite loss stops the run before its update, naming the step
and the loss terms; the last checkpoint stays the last good one.

Periodic evaluation: given ``on_evaluate(step, policy) -> {name: value}`` and
``config.eval_every > 0``, the trainer calls it every ``eval_every`` steps and at the end with the
EMA weights (the raw ones without EMA), logs the values as ``eval/<name>`` rows of
``eval_metrics.csv`` and prints them above the progress bar. The global RNG states are restored
afterwards, so evaluating does not change the training numbers. The trainer does not know what
an evaluation is (rollouts live in the evaluate layer, ``sheafpolicy.evaluate.train_command``).
The policy is anything with ``compute_loss(batch) -> {"loss": tensor, ...}`` (the policy
layer's ``LatentToMPolicy``; tests use a small stand-in).
"""

from __future__ import annotations

import json
import random
import shutil
import signal
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from sheafpolicy.data.lock import RUN_LOCK, exclusive_lock
from sheafpolicy.nn.ema import EMA
from sheafpolicy.train.checkpoint import (
    CheckpointError,
    checkpoint_dir,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    require_state,
    save_checkpoint,
)
from sheafpolicy.train.config import TrainConfig, save_config
from sheafpolicy.train.metrics import MetricsLogger
from sheafpolicy.train.sampler import StepBatchSampler
from sheafpolicy.train.state import (
    capture_rng_state,
    optimizer_from_payload,
    optimizer_to_payload,
    restore_rng_state,
)

__all__ = ["RUN_FILES", "Trainer", "TrainingInterrupted", "config_changes", "seed_everything"]

#: config keys a resumed run may change (they do not change the numbers it computes).
RESUMABLE_CHANGES = frozenset(
    {"progress", "num_workers", "log_every", "checkpoint_every", "keep_checkpoints", "eval_every", "eval_episodes"}
)
#: what a run leaves in its directory; a fresh run refuses a directory holding any of them.
RUN_FILES = ("config.json", "metrics.csv", "eval_metrics.csv", "checkpoints")
#: ``extra_state`` entries a resumed run must share with its checkpoint.
MATCH_ON_RESUME = ("dataset_fingerprint",)

#: ``on_evaluate(step, policy) -> {metric: value}``: the periodic evaluation callback.
EvaluateFn = Callable[[int, nn.Module], dict[str, float]]


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU) global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped ``fit`` after a step; a checkpoint of that step was written."""

    def __init__(self, signum: int, step: int, checkpoint: Path):
        self.signum, self.step, self.checkpoint = signum, step, checkpoint
        super().__init__(f"{signal.Signals(signum).name} at step {step}: wrote {checkpoint}; continue with --resume")


def config_changes(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """``"key: saved -> current"`` for every key (outside RESUMABLE_CHANGES) whose value differs."""
    keys = sorted(k for k in current.keys() | saved.keys() if current.get(k) != saved.get(k) and k not in RESUMABLE_CHANGES)
    return [f"{k}: {_describe_difference(saved.get(k), current.get(k))}" for k in keys]


def _plain(value: Any) -> Any:
    """``value`` as JSON would read it back (tuples -> lists)."""
    return json.loads(json.dumps(value))


def _describe_difference(saved: Any, current: Any) -> str:
    if isinstance(saved, dict) and isinstance(current, dict):
        keys = sorted(k for k in saved.keys() | current.keys() if saved.get(k) != current.get(k))
        return ", ".join(f"{k} {saved.get(k)!r} -> {current.get(k)!r}" for k in keys)
    return f"{saved!r} -> {current!r}"


class _StopSignals:
    """While active (main thread only), SIGINT / SIGTERM set ``received`` instead of killing the step;
    a second signal stops at once (``KeyboardInterrupt``)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_first: Callable[[int], None]):
        self.received: int | None = None
        self.on_first = on_first
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.received is not None:
            self.restore()
            raise KeyboardInterrupt
        self.received = signum
        self.on_first(signum)

    def __enter__(self) -> "_StopSignals":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def __exit__(self, *exc: Any) -> None:
        self.restore()



class Trainer:
    """Trains ``policy`` on ``dataset`` into ``run_dir`` (``config.json``, ``metrics.csv``, ``checkpoints/``).

    extra_state: JSON-able facts stored in every checkpoint (e.g. the policy config and the
    dataset's meta) so that evaluation can rebuild the policy without the training script.
    on_evaluate: the periodic evaluation callback (module docstring); None: no evaluation.
    """

    def __init__(
        self,
        config: TrainConfig,
        policy: nn.Module,
        dataset: Dataset,
        run_dir: str | Path,
        extra_state: dict[str, Any] | None = None,
        collate_fn: Callable | None = None,
        on_evaluate: EvaluateFn | None = None,
    ):
        if not callable(getattr(policy, "compute_loss", None)):
            raise TypeError(f"{type(policy).__name__} has no compute_loss(batch) method")
        self.config = config
        self.policy = policy
        self.dataset = dataset
        self.run_dir = Path(run_dir)
        self.extra_state = dict(extra_state or {})
        self.collate_fn = collate_fn
        self.on_evaluate = on_evaluate
        self.optimizer = torch.optim.AdamW(
            policy.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
        )
        self.lr_scheduler = get_cosine_schedule_with_warmup(self.optimizer, config.warmup_steps, config.steps)
        self.ema = EMA(policy, power=config.ema_power, max_value=config.ema_max_decay) if config.ema else None
        self.step = 0

    # ------------------------------------------------------------------ checkpoints

    def save(self) -> Path:
        """Write the checkpoint of the current step; keeps the newest ``keep_checkpoints``."""
        opt_tensors, opt_json = optimizer_to_payload(self.optimizer.state_dict())
        tensors = {"model": self.policy.state_dict(), "optimizer": opt_tensors}
        state: dict[str, Any] = {
            "step": self.step,
            "config": self.config.to_dict(),
            "optimizer": opt_json,
            "lr_scheduler": self.lr_scheduler.state_dict(),
            "rng": capture_rng_state(),
            **self.extra_state,
        }
        if self.ema is not None:
            tensors["ema"] = self.ema.state_dict()
        path = save_checkpoint(checkpoint_dir(self.run_dir, self.step), tensors, state)
        for _, old in list_checkpoints(self.run_dir)[: -self.config.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)
        return path

    def load(self, path: str | Path | None = None) -> Path:
        """Restore everything from a checkpoint (default: the run's newest)."""
        path = latest_checkpoint(self.run_dir) if path is None else Path(path)
        tensors, state = load_checkpoint(path)
        require_state(path, state, "step", "config", "optimizer", "lr_scheduler", "rng")
        for group in ("model", "optimizer"):
            if group not in tensors:
                raise CheckpointError(f"checkpoint {path}: no {group}.safetensors")
        saved, current = TrainConfig.from_dict(state["config"]).to_dict(), self.config.to_dict()
        if "policy_config" in state and "policy_config" in self.extra_state:
            # the built networks decide: a config.json from before the policy section was written
            # resolved names the same network by its preset and a few overrides, and its graph
            # (None: the dataset's) by the edges the policy config holds
            saved["policy"], current["policy"] = state["policy_config"], _plain(self.extra_state["policy_config"])
            saved["graph"] = current["graph"] = None
        changed = config_changes(saved, current)
        if changed:
            raise ValueError(f"cannot resume {path}: the config differs in {', '.join(changed)}")
        for key in MATCH_ON_RESUME:
            if key in self.extra_state and state.get(key) != self.extra_state[key]:
                if key not in state:
                    raise ValueError(f"cannot resume {path}: it records no {key}, so its data cannot be checked")
                raise ValueError(
                    f"cannot resume {path}: the dataset differs from the one the run was trained on "
                    f"({_describe_difference(state[key], self.extra_state[key])})"
                )
        self.policy.load_state_dict(tensors["model"], strict=True)
        self.optimizer.load_state_dict(optimizer_from_payload(tensors["optimizer"], state["optimizer"]))
        self.lr_scheduler.load_state_dict(state["lr_scheduler"])
        if self.ema is not None:
            if "ema" not in tensors:
                raise ValueError(f"cannot resume {path}: it has no EMA weights but the config asks for EMA")
            self.ema.load_state_dict(tensors["ema"], strict=True)
        restore_rng_state(state["rng"])
        self.step = int(state["step"])
        return path

    # ------------------------------------------------------------------ the loop

    def _loader(self) -> DataLoader:
        sampler = StepBatchSampler(
            len(self.dataset), self.config.batch_size, self.config.seed, self.config.steps, start_step=self.step
        )
        kwargs = {} if self.collate_fn is None else {"collate_fn": self.collate_fn}
        # Its own generator: a DataLoader otherwise draws its workers' base seed from the global
        # RNG, which would shift the training noise of a resumed run.
        generator = torch.Generator().manual_seed(self.config.seed * 1_000_003 + self.step)
        return DataLoader(
            self.dataset, batch_sampler=sampler, num_workers=self.config.num_workers, generator=generator, **kwargs
        )

    def fit(self, resume: bool = False, stop_at: int | None = None) -> list[float]:
        """Train to ``config.steps`` (or stop after step ``stop_at``); returns the losses of the steps run.

        resume: continue from the newest checkpoint in ``run_dir`` instead of starting fresh (a run
        that stopped before its first checkpoint starts over, if its ``config.json`` matches).
        Raises ``LockedError`` if another process writes ``run_dir``, ``FileExistsError`` for a
        fresh run in a directory holding a run, :class:`TrainingInterrupted` after SIGINT / SIGTERM.
        """
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with exclusive_lock(self.run_dir / RUN_LOCK, f"run directory {self.run_dir}"):
            return self._fit(resume, stop_at)

    def _start(self, resume: bool) -> None:
        if resume:
            if list_checkpoints(self.run_dir):
                self.load()
                return
            # stopped before its first checkpoint: nothing to restore, the same run starts over
            saved = self.run_dir / "config.json"
            if not saved.is_file():
                raise CheckpointError(f"cannot resume: {self.run_dir} holds no run (no checkpoint, no config.json)")
            changed = config_changes(TrainConfig.from_dict(json.loads(saved.read_text())).to_dict(), self.config.to_dict())
            if changed:
                raise ValueError(f"cannot resume {self.run_dir}: the config differs in {', '.join(changed)}")
            seed_everything(self.config.seed)
            return
        found = [name for name in RUN_FILES if (self.run_dir / name).exists()]
        if found:
            raise FileExistsError(
                f"{self.run_dir} already holds a run ({', '.join(found)}); pass resume=True (--resume) to continue it "
                "or use a new directory"
            )
        seed_everything(self.config.seed)

    def _warn_about_budget(self) -> None:
        config = self.config
        if config.warmup_steps >= config.steps:
            warnings.warn(f"warmup_steps={config.warmup_steps} >= steps={config.steps}: the learning rate never "
                          f"reaches lr={config.lr:g} (it warms up for the whole run)", stacklevel=4)
        if config.batch_size > len(self.dataset):
            warnings.warn(f"batch_size={config.batch_size} exceeds the dataset's {len(self.dataset)} windows: "
                          "every batch repeats windows", stacklevel=4)

    def _fit(self, resume: bool, stop_at: int | None) -> list[float]:
        config = self.config
        torch.set_num_threads(config.torch_threads)
        self._start(resume)
        self._warn_about_budget()
        save_config(config, self.run_dir / "config.json")
        end = config.steps if stop_at is None else min(stop_at, config.steps)
        logger = MetricsLogger(self.run_dir / "metrics.csv", resume_step=self.step if resume else None)
        evaluates = self.on_evaluate is not None and config.eval_every > 0
        eval_logger = (
            MetricsLogger(self.run_dir / "eval_metrics.csv", resume_step=self.step if resume else None, tensorboard=False)
            if evaluates
            else None
        )
        losses: list[float] = []
        bar = tqdm(total=end, initial=self.step, disable=not config.progress, desc=f"train {config.method}", unit="step")
        notice = lambda signum: bar.write(  # noqa: E731
            f"{signal.Signals(signum).name}: stopping after this step and writing a checkpoint (again: stop at once)"
        )
        self.policy.train()
        try:
            with _StopSignals(notice) as stop:
                loader = iter(self._loader()) if self.step < end else iter(())
                while self.step < end:
                    started = time.perf_counter()
                    batch = next(loader)
                    values = self.train_step(batch)
                    rate = config.batch_size / max(time.perf_counter() - started, 1e-9)
                    losses.append(values["loss"])
                    if self.step % config.log_every == 0 or self.step == end:
                        logger.log(self.step, {**values, "samples_per_s": rate})
                    bar.update(1)
                    bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}", samples_s=f"{rate:.0f}")
                    if stop.received is not None:
                        raise TrainingInterrupted(stop.received, self.step, self.save())
                    if evaluates and (self.step % config.eval_every == 0 or self.step == end):
                        metrics = {f"eval/{k}": float(v) for k, v in self.evaluate().items()}
                        eval_logger.log(self.step, metrics)
                        if config.progress:
                            bar.write(f"step {self.step}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
                    if self.step % config.checkpoint_every == 0 or self.step == end:
                        self.save()
        finally:
            bar.close()
            logger.close()
            if eval_logger is not None:
                eval_logger.close()
        return losses

    def evaluate(self) -> dict[str, float]:
        """``on_evaluate(step, EMA policy or policy)`` with the RNG states kept and train mode restored."""
        if self.on_evaluate is None:
            raise ValueError("this Trainer has no on_evaluate callback")
        rng = capture_rng_state()
        try:
            return dict(self.on_evaluate(self.step, self.ema.model if self.ema is not None else self.policy))
        finally:
            restore_rng_state(rng)
            self.policy.train()

    def train_step(self, batch: Any) -> dict[str, float]:
        """One optimizer step on ``batch``; returns the loss terms and the lr it used."""
        lr = self.optimizer.param_groups[0]["lr"]
        out = self.policy.compute_loss(batch)
        loss = out["loss"]
        if not torch.isfinite(loss):
            bad = [f"{name}={float(v.detach()):g}" for name, v in out.items() if name != "loss" and not torch.isfinite(v).all()]
            found = list_checkpoints(self.run_dir)
            kept = f"the last good checkpoint is {found[-1][1]}" if found else "no checkpoint was written yet"
            raise FloatingPointError(
                f"the loss is {loss.item()} at step {self.step + 1} (non-finite terms: {', '.join(bad) or 'loss only'}); "
                f"no update was made and {kept}; lower lr or check the data"
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        values = {name: float(v.detach()) for name, v in out.items()}
        if self.config.grad_clip is not None:
            values["grad_norm"] = float(nn.utils.clip_grad_norm_(self.policy.parameters(), self.config.grad_clip))
        self.optimizer.step()
        self.lr_scheduler.step()
        if self.ema is not None:
            self.ema.update(self.policy)
        self.step += 1
        values["lr"] = lr
        return values
