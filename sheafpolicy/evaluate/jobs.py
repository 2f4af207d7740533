"""The protocol's unit of work: one (method, seed) training and the evaluations of its checkpoint.

    job = RunJob("latenttom", 0, "runs/rep/latenttom/seed_0", config.to_dict(), (Evaluation("nominal", 50, 2),))
    run_training(job)                         # train, resume or skip (finished) into job.run_dir; its seconds
    run_evaluation(job, job.evaluations[0])   # evaluate the newest checkpoint, or read back its summary.json
    done = run_locally(jobs)                  # the local backend: {(method, seed): {"train_seconds", "eval": {name: summary}}}

A backend runs these two functions on every job and returns ``done``: :func:`run_locally` one
job after the other in this process, :func:`sheafpolicy.evaluate.cluster.run_on_ray` as Ray
tasks. Everything a job makes lives in its run directory (the train CLI's layout, plus
``eval/<name>/episodes.csv`` and ``summary.json`` per evaluation),
so whichever backend wrote a directory, either resumes it. Two jobs may share a run directory
(``latenttom_sl`` evaluates the ``latenttom`` run of its seed with ``consensus_at_inference``):
each keeps its evaluations in its own ``eval_dir``, and a backend trains the run once. Each result is keyed by what made
it: a run directory by its full config (``config.json``; a different one is refused), an
evaluation by its episodes, faults, env options, seed, weights and the checkpoint it evaluated
(a different one is refused; a ``summary.json`` that names no checkpoint is evaluated again).
Jobs are frozen dataclasses of plain values: Ray sends them to other nodes as they are.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from sheafpolicy.evaluate.evaluator import EVAL_SEED, evaluate_checkpoint
from sheafpolicy.evaluate.report import summarize, write_csv
from sheafpolicy.train.checkpoint import atomic_write_text, checkpoint_identity, latest_checkpoint, list_checkpoints
from sheafpolicy.train.config import TrainConfig

__all__ = ["Evaluation", "RunJob", "run_evaluation", "run_locally", "run_training", "training_method"]


def training_method(method: str, own_run_dir: Path) -> str:
    """The method whose run a job of ``method`` evaluates: for ``latenttom_sl`` the ``latenttom`` run of
    the same config (the two train identically, so one training serves both), unless ``own_run_dir``
    holds a run trained as ``latenttom_sl`` (written before 2026-12-17), which it keeps."""
    if method == "latenttom_sl" and not (own_run_dir / "config.json").is_file():
        return "latenttom"
    return method


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One evaluation of a run's newest checkpoint, cached in ``RUN_DIR/eval/<name>/``."""

    name: str
    episodes: int
    workers: int
    faults: str | None = None
    env_overrides: tuple[tuple[str, Any], ...] = ()  # sorted (option, value) pairs


@dataclasses.dataclass(frozen=True)
class RunJob:
    """One (method, seed) of the protocol: its run directory, training config and evaluations.

    ``config["device"]`` is where the training and the evaluations compute."""

    method: str
    seed: int
    run_dir: str
    config: dict[str, Any]  # TrainConfig.to_dict()
    evaluations: tuple[Evaluation, ...]
    #: where the evaluations are cached (None: ``RUN_DIR/eval``); jobs that share a run keep their own
    eval_dir: str | None = None
    #: evaluate a ``latenttom`` run as ``latenttom_sl`` (:func:`~sheafpolicy.train.build.with_consensus_at_inference`)
    consensus_at_inference: bool = False
    #: SL's step with ``consensus_at_inference``: a number or "auto" (None: the run's ``policy.sl_eta``)
    sl_eta: float | str | None = None

    @property
    def evaluations_dir(self) -> Path:
        return Path(self.eval_dir) if self.eval_dir is not None else Path(self.run_dir) / "eval"

    @property
    def inference_settings(self) -> dict[str, Any]:
        """How the job infers, as its cached results record it: empty for the run's own method, else
        ``consensus_at_inference`` and ``sl_eta`` (None too, so that a result made at another step is refused,
        not read back as the run's own)."""
        return {"consensus_at_inference": True, "sl_eta": self.sl_eta} if self.consensus_at_inference else {}


def run_training(job: RunJob) -> float | None:
    """Train (or resume, or skip) the job's run; the seconds its training steps took over all its fits
    (an interrupted and resumed run counts every part), as the trainer records them beside the newest
    checkpoint (``TRAIN_TIME``); None where that record is missing.

    A run directory holding a run with another config (anything but the resumable keys) is
    refused.
    """
    from sheafpolicy.data import ReplayBuffer
    from sheafpolicy.train.build import resolve_config
    from sheafpolicy.train.cli import train_run
    from sheafpolicy.train.trainer import config_changes, recorded_train_seconds

    run_dir = Path(job.run_dir)
    meta = ReplayBuffer.open(job.config["data"]).attrs
    config = resolve_config(TrainConfig.from_dict(job.config), meta)
    saved = run_dir / "config.json"
    if saved.is_file():
        # resolved on both sides: a config.json from before the policy section was resolved compares by its network
        previous = resolve_config(TrainConfig.from_dict(json.loads(saved.read_text())), meta)
        changes = config_changes(previous.to_dict(), config.to_dict())
        if changes:
            raise ValueError(f"{run_dir} holds a run with another config ({'; '.join(changes)}): "
                             "remove it or use another --out")
    done = [step for step, _ in list_checkpoints(run_dir)]
    if not (done and done[-1] >= config.steps):
        return train_run(config, run_dir, resume=saved.is_file())["train_seconds"]
    return recorded_train_seconds(run_dir, done[-1])


def run_evaluation(job: RunJob, evaluation: Evaluation) -> dict[str, Any]:
    """Evaluate the job's newest checkpoint (or return the cached summary made with the same settings)."""
    run_dir, out = Path(job.run_dir), job.evaluations_dir / evaluation.name
    env = dict(evaluation.env_overrides)
    settings = {"episodes": evaluation.episodes, "faults": evaluation.faults or "none", "env": env, "seed": EVAL_SEED,
                "weights": "ema", **checkpoint_identity(latest_checkpoint(run_dir)), **job.inference_settings}
    if (out / "summary.json").is_file():
        summary = json.loads((out / "summary.json").read_text())
        if "manifest_sha256" not in summary:  # written before results were keyed: it cannot be checked, so it is redone
            print(f"   {out}: an evaluation that does not name its checkpoint; evaluating again")
        else:
            differ = [f"{k} {summary.get(k)!r} -> {v!r}" for k, v in settings.items() if summary.get(k) != v]
            if differ:
                raise ValueError(f"{out} holds an evaluation with other settings ({'; '.join(differ)}): "
                                 "remove it or pass the settings it was made with")
            return summary
    rows = evaluate_checkpoint(run_dir, evaluation.episodes, faults_spec=evaluation.faults, workers=evaluation.workers,
                               env_overrides=env, device=job.config["device"],
                               consensus_at_inference=job.consensus_at_inference, sl_eta=job.sl_eta)
    summary = {**settings, **summarize(rows)}
    write_csv(rows, out / "episodes.csv")
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def run_locally(jobs: list[RunJob]) -> dict[tuple[str, int], dict[str, Any]]:
    """The local backend: every job in this process, one after the other."""
    done = {}
    for job in jobs:
        print(f"== {job.method} seed {job.seed}: train ({job.config['steps']} steps) -> {job.run_dir}")
        entry = {"train_seconds": run_training(job), "eval": {}}
        for evaluation in job.evaluations:
            print(f"   evaluate {evaluation.name}: {evaluation.faults or 'no faults'} ({evaluation.episodes} episodes)")
            entry["eval"][evaluation.name] = run_evaluation(job, evaluation)
        done[job.method, job.seed] = entry
    return done
