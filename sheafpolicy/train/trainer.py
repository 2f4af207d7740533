"""The training loop: AdamW + cosine warm-up schedule + EMA + gradient clipping, resumable.

One optimizer step ``s`` (0-based) does::

    batch  = dataset[sampler.batch(s)]              # StepBatchSampler: a function of (seed, s)
    loss   = policy.compute_loss(batch)["loss"]
    loss.backward(); clip_grad_norm_(grad_clip); AdamW.step(); lr_scheduler.step(); ema.update(policy)

Checkpoints (every ``checkpoint_every`` steps and at the end) hold the model, EMA and
optimizer tensors (safetensors) and the step, config, scheduler state and RNG states (JSON),
so ``fit(resume=True)`` continues with bit-identical losses on CPU. Beside them, ``train_time.json``
holds the training steps' seconds up to the newest checkpoint, which a resumed fit adds to.

Nothing is lost: ``fit`` holds an exclusive lock on ``run_dir`` (a second writer gets
``LockedError`` at once), a fresh run refuses a directory that holds any run, a resumed run
refuses another config or another dataset (``extra_state["dataset_fingerprint"]``), and
SIGINT / SIGTERM finish the current step, write a checkpoint and raise
:class:`TrainingInterrupted`. A non-finite loss stops the run before its update, naming the step
and the loss terms; the last checkpoint stays the last good one.

Devices (``config.device``, ``precision``, ``compile``; :mod:`sheafpolicy.train.device`): the
policy moves to the device, and so does a low-dimensional dataset, once (:class:`DeviceDataset`;
each step gathers its batch there). Image datasets go through a ``DataLoader`` with pinned
memory and workers, each batch copied asynchronously; the random crop runs on the device.
``bf16`` / ``fp16`` run the loss under autocast, ``fp16`` with a ``GradScaler`` (saved in the
checkpoint). Distributed (torchrun, :mod:`sheafpolicy.train.distributed`): every rank trains on
its shard of the global batch ``batch_size`` inside ``DistributedDataParallel``; the loss terms
are averaged over ranks before the update (so the log shows the global batch, and a non-finite
loss on one rank stops all of them at the same step); only rank 0 holds the lock and writes the
config, metrics, checkpoints (with every rank's RNG state) and evaluations.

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

import contextlib
import json
import math
import os
import random
import re
import shutil
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from sheafpolicy.data.device_dataset import DeviceDataset
from sheafpolicy.data.lock import RUN_LOCK, exclusive_lock
from sheafpolicy.nn.ema import EMA
from sheafpolicy.train.checkpoint import (
    CheckpointError,
    atomic_write_text,
    checkpoint_dir,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    require_state,
    save_checkpoint,
)
from sheafpolicy.train.config import TrainConfig, save_config
from sheafpolicy.train.device import autocast, compile_stacks, grad_scaler, resolve_device, to_device
from sheafpolicy.train.distributed import Distributed, rank_seed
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
#: ``device`` and ``compile`` change where and how, not what: the numbers agree to float rounding.
RESUMABLE_CHANGES = frozenset(
    {"progress", "num_workers", "log_every", "checkpoint_every", "keep_checkpoints", "keep_every", "eval_every",
     "eval_episodes", "device", "compile"}
)
#: what a run leaves in its directory; a fresh run refuses a directory holding any of them.
RUN_FILES = ("config.json", "metrics.csv", "eval_metrics.csv", "checkpoints")
#: ``extra_state`` entries a resumed run must share with its checkpoint.
MATCH_ON_RESUME = ("dataset_fingerprint",)
#: ``{"step": s, "seconds": t}``: the training steps' wall seconds up to the newest checkpoint ``s``, over every
#: fit of the run. Beside the checkpoints, not in them: a checkpoint's bytes do not depend on the machine's speed.
TRAIN_TIME = "train_time.json"

def recorded_train_seconds(run_dir: str | Path, step: int) -> float | None:
    """The training seconds ``run_dir``'s ``TRAIN_TIME`` holds up to checkpoint ``step``; None if it holds
    another step (that checkpoint was lost) or none (a run trained before the trainer kept its time)."""
    try:
        recorded = json.loads((Path(run_dir) / TRAIN_TIME).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(recorded, dict) or recorded.get("step") != step:
        return None
    return recorded.get("seconds")


#: ``on_evaluate(step, policy) -> {metric: value}``: the periodic evaluation callback.
EvaluateFn = Callable[[int, nn.Module], dict[str, float]]


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU) global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class _LossForward(nn.Module):
    """``forward(batch) = policy.compute_loss(batch)``: DistributedDataParallel all-reduces the
    gradients of what its ``forward`` computed, and a policy's loss is not its ``forward``."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        return self.policy.compute_loss(batch)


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
    on_evaluate: the periodic evaluation callback (module docstring); None: no evaluation. Under
    torchrun only rank 0 calls it.

    The policy is moved to the run's device here; ``self.config`` is ``config`` with ``device``
    resolved (``cpu``, ``cuda:0``, ...; ``cuda`` under torchrun, where each rank uses its own).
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
        self.dist = Distributed.from_env()
        if config.batch_size % self.dist.world_size:
            raise ValueError(f"batch_size={config.batch_size} is the global batch and must be divisible by the "
                             f"{self.dist.world_size} processes (each takes batch_size / {self.dist.world_size})")
        self.device = resolve_device(config.device, self.dist.local_rank)
        self.config = config.replace(device=self.device.type if self.dist.enabled else str(self.device))
        self.policy = policy.to(self.device)
        self.dataset = dataset
        self.run_dir = Path(run_dir)
        self.extra_state = dict(extra_state or {})
        self.collate_fn = collate_fn
        self.on_evaluate = on_evaluate
        self.optimizer = torch.optim.AdamW(
            policy.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
        )
        self.lr_scheduler = get_cosine_schedule_with_warmup(self.optimizer, config.warmup_steps, config.steps)
        self.scaler = grad_scaler(self.device, config.precision)
        self.ema = EMA(policy, power=config.ema_power, max_value=config.ema_max_decay) if config.ema else None
        if config.compile:
            compile_stacks(self.policy)  # after the EMA's copy: evaluation runs the plain modules
        self.model: nn.Module | None = None  # the DistributedDataParallel wrapper while a distributed fit runs
        self.step = 0
        #: wall seconds spent in training steps (and their logging) over every fit of the run, resumed ones
        #: included; None after resuming a checkpoint whose time ``TRAIN_TIME`` does not hold
        self.train_seconds: float | None = 0.0

    # ------------------------------------------------------------------ checkpoints

    def save(self) -> Path:
        """Write the checkpoint of the current step; keeps the newest ``keep_checkpoints`` and those
        at multiples of ``keep_every``.

        Distributed: every rank calls it (their RNG states are gathered), rank 0 writes."""
        path = checkpoint_dir(self.run_dir, self.step)
        rng = capture_rng_state(self.device)
        every_rank = self.dist.all_gather_json(rng)
        if self.dist.is_main:
            opt_tensors, opt_json = optimizer_to_payload(self.optimizer.state_dict())
            tensors = {"model": self.policy.state_dict(), "optimizer": opt_tensors}
            state: dict[str, Any] = {
                "step": self.step,
                "config": self.config.to_dict(),
                "optimizer": opt_json,
                "lr_scheduler": self.lr_scheduler.state_dict(),
                "rng": rng,
                "world_size": self.dist.world_size,
                **self.extra_state,
            }
            if self.dist.enabled:
                state["rng_per_rank"] = every_rank
            if self.scaler is not None:
                state["grad_scaler"] = self.scaler.state_dict()
            if self.ema is not None:
                tensors["ema"] = self.ema.state_dict()
            save_checkpoint(path, tensors, state)
            atomic_write_text(self.run_dir / TRAIN_TIME, json.dumps({"step": self.step, "seconds": self.train_seconds}) + "\n")
            every = self.config.keep_every
            for step, old in list_checkpoints(self.run_dir)[: -self.config.keep_checkpoints]:
                if not (every and step % every == 0):
                    shutil.rmtree(old, ignore_errors=True)
        self.dist.barrier()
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
        if self.scaler is not None and "grad_scaler" in state:
            self.scaler.load_state_dict(state["grad_scaler"])
        self._restore_rng(path, state)
        self.step = int(state["step"])
        self.train_seconds = recorded_train_seconds(self.run_dir, self.step)
        return path

    def _restore_rng(self, path: Path, state: dict[str, Any]) -> None:
        """This rank's RNG states from the checkpoint; on another number of ranks, rank 0 takes the
        saved rank 0's and the others fresh streams (the batches stay those of the saved run)."""
        per_rank = state.get("rng_per_rank") or [state["rng"]]
        if len(per_rank) == self.dist.world_size:
            restore_rng_state(per_rank[self.dist.rank], self.device)
            return
        if self.dist.is_main:
            warnings.warn(f"resuming {path}, written by {len(per_rank)} process(es), on {self.dist.world_size}: the "
                          "batches are the same, the training noise is not that of an uninterrupted run", stacklevel=4)
            restore_rng_state(per_rank[0], self.device)
        else:  # a stream of its own, which also depends on the step resumed at
            seed_everything(rank_seed(self.config.seed + self.step, self.dist.rank))

    # ------------------------------------------------------------------ the loop

    def _batches(self) -> Iterator[Any]:
        """This rank's batches of steps ``self.step, ..., config.steps - 1``, on the device."""
        sampler = StepBatchSampler(
            len(self.dataset), self.config.batch_size, self.config.seed, self.config.steps, start_step=self.step,
            rank=self.dist.rank, world_size=self.dist.world_size,
        )
        if self.collate_fn is None and DeviceDataset.suits(self.dataset[0]):
            on_device = self.dataset if isinstance(self.dataset, DeviceDataset) else DeviceDataset(self.dataset, self.device)
            return (on_device.batch(indices) for indices in sampler)
        kwargs = {} if self.collate_fn is None else {"collate_fn": self.collate_fn}
        workers = self.config.num_workers
        if workers is None:  # automatic: workers feed a GPU; on the CPU they would take the training's cores
            workers = min(4, max((os.cpu_count() or 1) - 1, 0)) if self.device.type == "cuda" else 0
        # Its own generator: a DataLoader otherwise draws its workers' base seed from the global
        # RNG, which would shift the training noise of a resumed run.
        generator = torch.Generator().manual_seed(self.config.seed * 1_000_003 + self.step)
        loader = DataLoader(
            self.dataset, batch_sampler=sampler, num_workers=workers, generator=generator,
            pin_memory=self.device.type == "cuda", **kwargs,
        )
        return (to_device(batch, self.device, non_blocking=True) for batch in loader)

    def fit(self, resume: bool = False, stop_at: int | None = None) -> list[float]:
        """Train to ``config.steps`` (or stop after step ``stop_at``); returns the losses of the steps run.

        resume: continue from the newest checkpoint in ``run_dir`` instead of starting fresh (a run
        that stopped before its first checkpoint starts over, if its ``config.json`` matches).
        Raises ``LockedError`` if another process writes ``run_dir``, ``FileExistsError`` for a
        fresh run in a directory holding a run, :class:`TrainingInterrupted` after SIGINT / SIGTERM.
        Distributed: every rank calls it; rank 0 takes the lock and decides how the run starts.
        """
        self.dist.join(self.device)
        with contextlib.ExitStack() as held:

            def lock_and_plan() -> dict[str, Any]:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                held.enter_context(exclusive_lock(self.run_dir / RUN_LOCK, f"run directory {self.run_dir}"))
                return self._plan_start(resume)

            return self._fit(self.dist.from_main(lock_and_plan), resume, stop_at)

    def _plan_start(self, resume: bool) -> dict[str, Any]:
        """How the run starts: ``{"load": checkpoint}``, or ``{"load": None}`` (from step 0); refuses
        a fresh run in a directory holding a run and a resume with another config."""
        if resume:
            if list_checkpoints(self.run_dir):
                return {"load": str(latest_checkpoint(self.run_dir))}
            # stopped before its first checkpoint: nothing to restore, the same run starts over
            saved = self.run_dir / "config.json"
            if not saved.is_file():
                raise CheckpointError(f"cannot resume: {self.run_dir} holds no run (no checkpoint, no config.json)")
            changed = config_changes(TrainConfig.from_dict(json.loads(saved.read_text())).to_dict(), self.config.to_dict())
            if changed:
                raise ValueError(f"cannot resume {self.run_dir}: the config differs in {', '.join(changed)}")
            return {"load": None}
        found = [name for name in RUN_FILES if (self.run_dir / name).exists()]
        if found:
            raise FileExistsError(
                f"{self.run_dir} already holds a run ({', '.join(found)}); pass resume=True (--resume) to continue it "
                "or use a new directory"
            )
        return {"load": None}

    def _warn_about_budget(self) -> None:
        config = self.config
        if config.warmup_steps >= config.steps:
            warnings.warn(f"warmup_steps={config.warmup_steps} >= steps={config.steps}: the learning rate never "
                          f"reaches lr={config.lr:g} (it warms up for the whole run)", stacklevel=4)
        if config.batch_size > len(self.dataset):
            warnings.warn(f"batch_size={config.batch_size} exceeds the dataset's {len(self.dataset)} windows: "
                          "every batch repeats windows", stacklevel=4)

    def _fit(self, plan: dict[str, Any], resume: bool, stop_at: int | None) -> list[float]:
        config, main = self.config, self.dist.is_main
        torch.set_num_threads(config.torch_threads)
        if plan["load"] is not None:
            self.load(plan["load"])
        else:
            seed_everything(rank_seed(config.seed, self.dist.rank))
        if main:
            self._warn_about_budget()
            save_config(config, self.run_dir / "config.json")
        end = config.steps if stop_at is None else min(stop_at, config.steps)
        logger = MetricsLogger(self.run_dir / "metrics.csv", resume_step=self.step if resume else None) if main else None
        evaluates = self.on_evaluate is not None and config.eval_every > 0 and main
        eval_logger = (
            MetricsLogger(self.run_dir / "eval_metrics.csv", resume_step=self.step if resume else None, tensorboard=False)
            if evaluates
            else None
        )
        losses: list[float] = []
        bar = tqdm(total=end, initial=self.step, disable=not (config.progress and main), desc=f"train {config.method}",
                   unit="step")
        notice = lambda signum: bar.write(  # noqa: E731
            f"{signal.Signals(signum).name}: stopping after this step and writing a checkpoint (again: stop at once)"
        )
        self.policy.train()
        if self.dist.enabled:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DistributedDataParallel(_LossForward(self.policy), device_ids=ids)
        try:
            with _StopSignals(notice) as stop:
                batches = self._batches() if self.step < end else iter(())
                while self.step < end:
                    started = time.perf_counter()
                    values = self.train_step(next(batches))
                    rate = config.batch_size / max(time.perf_counter() - started, 1e-9)
                    losses.append(values["loss"])
                    if logger is not None and (self.step % config.log_every == 0 or self.step == end):
                        logger.log(self.step, {**values, "samples_per_s": rate})
                    if self.train_seconds is not None:
                        self.train_seconds += time.perf_counter() - started
                    bar.update(1)
                    bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}", samples_s=f"{rate:.0f}")
                    signum = self.dist.max_int(stop.received or 0)  # a signal to any rank stops every rank
                    if signum:
                        raise TrainingInterrupted(signum, self.step, self.save())
                    if evaluates and (self.step % config.eval_every == 0 or self.step == end):
                        metrics = {f"eval/{k}": float(v) for k, v in self.evaluate().items()}
                        eval_logger.log(self.step, metrics)
                        if config.progress:
                            bar.write(f"step {self.step}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
                    if self.step % config.checkpoint_every == 0 or self.step == end:
                        self.save()
        finally:
            self.model = None
            bar.close()
            for open_logger in (logger, eval_logger):
                if open_logger is not None:
                    open_logger.close()
        return losses

    def evaluate(self) -> dict[str, float]:
        """``on_evaluate(step, EMA policy or policy)`` with the RNG states kept and train mode restored."""
        if self.on_evaluate is None:
            raise ValueError("this Trainer has no on_evaluate callback")
        rng = capture_rng_state(self.device)
        try:
            return dict(self.on_evaluate(self.step, self.ema.model if self.ema is not None else self.policy))
        finally:
            restore_rng_state(rng, self.device)
            self.policy.train()

    def train_step(self, batch: Any) -> dict[str, float]:
        """One optimizer step on ``batch`` (this rank's shard, on the device); returns the loss terms
        (means over the global batch) and the lr it used."""
        lr = self.optimizer.param_groups[0]["lr"]
        with autocast(self.device, self.config.precision):
            out = self.model(batch) if self.model is not None else self.policy.compute_loss(batch)
        loss = out["loss"]
        names = list(out)
        terms = self.dist.mean(torch.stack([out[name].detach().float() for name in names]))
        values = dict(zip(names, terms.tolist()))
        if not math.isfinite(values["loss"]):
            bad = [f"{name}={v:g}" for name, v in values.items() if name != "loss" and not math.isfinite(v)]
            found = list_checkpoints(self.run_dir)
            kept = f"the last good checkpoint is {found[-1][1]}" if found else "no checkpoint was written yet"
            raise FloatingPointError(
                f"the loss is {values['loss']} at step {self.step + 1} (non-finite terms: {', '.join(bad) or 'loss only'}); "
                f"no update was made and {kept}; lower lr or check the data"
            )
        self.optimizer.zero_grad(set_to_none=True)
        (loss if self.scaler is None else self.scaler.scale(loss)).backward()
        if self.scaler is not None:
            self.scaler.unscale_(self.optimizer)  # clip the true gradients
        if self.config.grad_clip is not None:
            values["grad_norm"] = float(nn.utils.clip_grad_norm_(self.policy.parameters(), self.config.grad_clip))
        if self.scaler is None:
            self.optimizer.step()
            self.lr_scheduler.step()
        else:
            self.scaler.step(self.optimizer)  # skipped when a gradient is inf / nan (fp16 overflow)
            self.scaler.update()
            values["grad_scale"] = float(self.scaler.get_scale())
            with warnings.catch_warnings():  # the schedule follows the steps taken, skipped ones included
                warnings.filterwarnings("ignore", re.escape("Detected call of `lr_scheduler.step()` before"), UserWarning)
                self.lr_scheduler.step()
        if self.ema is not None:
            self.ema.update(self.policy)
        self.step += 1
        values["lr"] = lr
        return values
