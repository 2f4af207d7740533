"""Seeded evaluation of a trained policy: many episodes, optionally in worker processes.

Episode ``k`` uses seed ``seed + k`` for the env's initial state, the policy's sampling noise
and the faults, so results do not depend on how episodes are spread over workers. Workers
(``spawn``, one torch thread each) each load the checkpoint once.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from sheafpolicy.envs.video import save_video
from sheafpolicy.evaluate.faults import AgentFaults, parse_faults
from sheafpolicy.evaluate.loading import load_run
from sheafpolicy.evaluate.rollout import run_episode
from sheafpolicy.train.checkpoint import latest_checkpoint, load_checkpoint
from sheafpolicy.train.device import resolve_device

__all__ = ["EVAL_SEED", "EvalJob", "evaluate_checkpoint", "evaluate_jobs", "evaluate_policy"]

#: evaluation seeds start here, far from the seeds data collection uses (0, 1, ...).
EVAL_SEED = 100_000


def _episode(env, policy, index: int, seed: int, faults, video_dir: Path | None, n_videos: int) -> dict[str, Any]:
    n_obs, n_act = policy.cfg.n_obs_steps, policy.cfg.n_action_steps
    record = video_dir is not None and index < n_videos
    row, frames = run_episode(env, policy, seed + index, n_obs, n_act, faults=faults, record=record)
    row = {"episode": index, **row}
    if record:
        video_dir.mkdir(parents=True, exist_ok=True)
        row["video"] = str(save_video(frames, video_dir / f"episode_{index:03d}.mp4", env.metadata.get("render_fps", 10)))
    return row


def evaluate_policy(
    policy: Any,
    env: Any,
    episodes: int,
    faults: dict[str, AgentFaults] | None = None,
    seed: int = EVAL_SEED,
    video_dir: str | Path | None = None,
    n_videos: int = 1,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run ``episodes`` episodes in this process; one row of metrics per episode."""
    policy.eval()
    video_dir = None if video_dir is None else Path(video_dir)
    rows = []
    for index in tqdm(range(episodes), desc="eval", unit="episode", disable=not progress):
        rows.append(_episode(env, policy, index, seed, faults, video_dir, n_videos))
    return rows


@dataclasses.dataclass(frozen=True)
class EvalJob:
    """One evaluation of one checkpoint: ``episodes`` seeded episodes under ``faults_spec``."""

    checkpoint: str
    episodes: int
    faults_spec: str | None = None
    seed: int = EVAL_SEED
    video_dir: str | None = None
    n_videos: int = 1
    use_ema: bool = True
    env_overrides: tuple[tuple[str, Any], ...] = ()  # sorted (option, value) pairs
    device: str = "auto"  # where the policy runs (auto: CUDA when present); the simulator stays on the CPU

    @classmethod
    def make(cls, checkpoint: str | Path, episodes: int, env_overrides: dict[str, Any] | None = None, **kwargs: Any) -> "EvalJob":
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        video_dir = kwargs.pop("video_dir", None)
        return cls(str(checkpoint), episodes, video_dir=None if video_dir is None else str(video_dir),
                   env_overrides=tuple(sorted((env_overrides or {}).items())), **kwargs)


#: per process: (checkpoint, use_ema, env_overrides, device) -> (policy, env), loaded on first use.
_LOADED: dict[tuple, tuple[Any, Any]] = {}


def _loaded(job: EvalJob) -> tuple[Any, Any]:
    key = (job.checkpoint, job.use_ema, job.env_overrides, job.device)
    if key not in _LOADED:
        policy, env, _ = load_run(job.checkpoint, use_ema=job.use_ema, env_overrides=dict(job.env_overrides),
                                  device=job.device)
        _LOADED[key] = (policy.eval(), env)
    return _LOADED[key]


def _run_task(task: tuple[str, EvalJob, int, dict[str, AgentFaults]]) -> tuple[str, dict[str, Any]]:
    name, job, index, faults = task
    policy, env = _loaded(job)
    video_dir = None if job.video_dir is None else Path(job.video_dir)
    return name, _episode(env, policy, index, job.seed, faults, video_dir, job.n_videos)


def _worker_init() -> None:
    torch.set_num_threads(1)


def evaluate_jobs(jobs: dict[str, EvalJob], workers: int = 1, progress: bool = True) -> dict[str, list[dict[str, Any]]]:
    """Run every job's episodes (over ``workers`` spawned processes when > 1); rows per job name.

    Fault specs are checked against each checkpoint's agents, and devices against the machine,
    before any episode runs.
    """
    tasks = []
    for name, job in jobs.items():
        resolve_device(job.device)
        agents = load_checkpoint(latest_checkpoint(job.checkpoint))[1]["policy_config"]["agents"]
        faults = parse_faults(job.faults_spec, agents)
        tasks += [(name, job, k, faults) for k in range(job.episodes)]
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in jobs}
    bar = tqdm(total=len(tasks), desc="eval", unit="episode", disable=not progress)
    if workers <= 1 or len(tasks) <= 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as in the workers: batch-1 inference gains nothing from threads
        try:
            for task in tasks:
                name, row = _run_task(task)
                results[name].append(row)
                bar.update(1)
        finally:
            torch.set_num_threads(threads)
    else:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(tasks)), _worker_init) as pool:
            for name, row in pool.imap_unordered(_run_task, tasks):
                results[name].append(row)
                bar.update(1)
    bar.close()
    return {name: sorted(rows, key=lambda r: r["episode"]) for name, rows in results.items()}


def evaluate_checkpoint(
    checkpoint: str | Path,
    episodes: int,
    workers: int = 1,
    progress: bool = True,
    env_overrides: dict[str, Any] | None = None,
    **kwargs: Any,
) -> list[dict[str, Any]]:
    """Evaluate one run directory or checkpoint (``kwargs``: the fields of :class:`EvalJob`)."""
    job = EvalJob.make(checkpoint, episodes, env_overrides=env_overrides, **kwargs)
    return evaluate_jobs({"run": job}, workers=workers, progress=progress)["run"]
