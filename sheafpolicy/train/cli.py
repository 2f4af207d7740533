"""The parts of ``sheafpolicy train`` below the evaluate layer: its flags, its config, the run.

The command itself (``main``) is ``sheafpolicy.evaluate.train_command``, which adds the
periodic evaluation rollouts (``eval_every=N``) that this layer may not import.

    sheafpolicy train --task pusht2 --method latenttom --data data/pusht2.zarr --out runs/lt \\
        [--config cfg.yaml] [steps=2000 batch_size=32 policy.horizon=16 ...] [--resume]

Several GPUs (or processes): ``torchrun --nproc-per-node K -m sheafpolicy train ...`` with the
same flags; ``batch_size`` is the global batch (each process takes ``batch_size / K``) and only
rank 0 writes. ``device=cuda|cpu|...``, ``precision=bf16`` and ``compile=true`` pick where and how
the run computes (docs/training.md).

The run directory gets ``config.json`` (the full config), ``metrics.csv``, ``eval_metrics.csv``
(with ``eval_every``) and ``checkpoints/step_*/``. ``--resume`` continues from the newest
checkpoint with the saved config (only the keys of ``sheafpolicy.train.trainer.RESUMABLE_CHANGES``
may change: they change no number the run computes).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sheafpolicy.train.config import TrainConfig, load_config

__all__ = ["parser", "prepare_run", "train_run"]


def parser() -> argparse.ArgumentParser:
    """The flags of ``sheafpolicy train``."""
    parser = argparse.ArgumentParser(prog="sheafpolicy train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", help="task name, e.g. pusht2 (must match the dataset)")
    parser.add_argument("--method", help="cdp, nddp, ncddp, latenttom or latenttom_sl")
    parser.add_argument("--data", help="the zarr dataset written by `sheafpolicy collect`")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--config", help="a YAML / TOML / JSON file of config values")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. steps=500 policy.horizon=16")
    return parser


def prepare_run(args: argparse.Namespace) -> TrainConfig:
    """The run's config from the flags, the config file and the overrides (or the saved one on --resume)."""
    flags = {k: getattr(args, k) for k in ("task", "method", "data") if getattr(args, k) is not None}
    if args.resume:
        saved = Path(args.out) / "config.json"
        if not saved.is_file():
            raise FileNotFoundError(f"--resume: {saved} not found; is {args.out} a run directory?")
        base = json.loads(saved.read_text())
        for key, value in flags.items():
            if base.get(key) != value:
                raise ValueError(f"--resume: --{key} {value} differs from the run's {base.get(key)!r}")
        if args.config:
            raise ValueError("--resume uses the run's saved config; drop --config")
        return load_config(None, args.overrides, base=base)
    missing = [k for k in ("task", "method", "data") if k not in flags]
    if missing:
        raise ValueError(f"missing --{', --'.join(missing)}")
    config = load_config(args.config, args.overrides, base=flags)
    if config.task != args.task or config.method != args.method or config.data != args.data:
        raise ValueError("--task/--method/--data conflict with the config file or overrides; give them once")
    return config


def train_run(config: TrainConfig, out: str | Path, resume: bool = False,
              on_evaluate: Callable[[int, Any], dict[str, float]] | None = None) -> dict[str, Any]:
    """Load the dataset, build and fit the policy, train; returns a small summary: ``steps_run``,
    ``final_loss``, ``seconds`` (this call, setup included) and ``train_seconds`` (the run's training
    steps over all its fits, resumed ones included; None where the run's ``train_time.json`` does not
    hold the step it resumed from).

    The run's ``config.json`` gets the resolved policy (every ``PolicyConfig`` field in
    ``policy``), and every checkpoint the dataset's fingerprint, which ``resume`` must match.
    on_evaluate: ``(step, policy) -> {metric: value}``, called every ``config.eval_every`` steps
    (see :class:`~sheafpolicy.train.trainer.Trainer`).
    """
    data = Path(config.data)
    if not data.exists():
        raise FileNotFoundError(f"dataset not found: {data} (write one with `sheafpolicy collect`)")
    from sheafpolicy.data import SequenceDataset
    from sheafpolicy.train.build import build_policy, policy_window, resolve_config
    from sheafpolicy.train.distributed import Distributed
    from sheafpolicy.train.trainer import Trainer, seed_everything

    dataset = SequenceDataset(str(data), **policy_window(config), pad_to_end=config.windows_to_episode_end)
    meta = dataset.meta()
    if meta.get("task") != config.task:
        raise ValueError(f"the dataset {data} holds task {meta.get('task')!r}, not --task {config.task!r}")
    config = resolve_config(config, meta)
    if Distributed.from_env().is_main:  # under torchrun, once
        _warn_about_windows(config, dataset)
    seed_everything(config.seed)
    policy = build_policy(config, meta)
    policy.fit_normalizer(dataset.normalizer_data())
    extra = {"policy_config": policy.cfg.to_dict(), "dataset_meta": _jsonable(meta),
             "dataset_fingerprint": dataset.buffer.fingerprint()}
    started = time.perf_counter()
    trainer = Trainer(config, policy, dataset, out, extra_state=extra, on_evaluate=on_evaluate)
    losses = trainer.fit(resume=resume)
    return {"steps_run": len(losses), "final_loss": losses[-1] if losses else None, "seconds": time.perf_counter() - started,
            "train_seconds": trainer.train_seconds}


def _warn_about_windows(config: TrainConfig, dataset: Any) -> None:
    """Warn when every training window is padded: ``policy.horizon`` longer than every episode."""
    ends = dataset.buffer.episode_ends
    longest = int(max(b - a for a, b in zip([0, *ends[:-1]], ends)))
    horizon = int(config.policy["horizon"])
    if horizon > longest:
        warnings.warn(f"policy.horizon={horizon} is longer than every episode of {config.data} (the longest has "
                      f"{longest} steps): every training window is padded", stacklevel=3)


def _jsonable(value: Any) -> Any:
    """Meta values as plain JSON (tuples -> lists, numpy scalars/arrays -> Python)."""
    return json.loads(json.dumps(value, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)))
