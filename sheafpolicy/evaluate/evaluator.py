"""Seeded evaluation of a trained policy: many episodes, in lockstep, optionally in worker processes.

Episode ``k`` uses seed ``seed + k`` for the env's initial state, the policy's sampling noise
and the faults, so results do not depend on how episodes are spread over workers or batched
(batched matmuls round differently, ~1e-6 in the actions: floats agree to rounding, discrete
outcomes agreed in every test). Where that holds (``rollout.lockstep_exact``: DDIM, low-dim
observations, no message drops), up to ``lockstep`` episodes run together in one process, K envs
with one batched ``predict_action`` per control step (``rollout.run_episodes``); ``lockstep=1``
runs them one at a time. Workers (``spawn``, one torch thread each) each load the checkpoint once.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from sheafpolicy.envs.video import save_video
from sheafpolicy.evaluate.faults import AgentFaults, parse_faults
from sheafpolicy.evaluate.loading import make_env_for
from sheafpolicy.evaluate.rollout import lockstep_exact, run_episodes
from sheafpolicy.policy.config import PolicyConfig
from sheafpolicy.train.build import load_policy
from sheafpolicy.train.checkpoint import latest_checkpoint, load_checkpoint
from sheafpolicy.train.device import resolve_device

__all__ = ["EVAL_SEED", "LOCKSTEP", "EvalJob", "evaluate_checkpoint", "evaluate_jobs", "evaluate_policy"]

#: evaluation seeds start here, far from the seeds data collection uses (0, 1, ...).
EVAL_SEED = 100_000
#: default number of episodes run in lockstep (docs/benchmarks.md: 25 episodes together)
LOCKSTEP = 25


def _episodes(envs, policy, indices: list[int], seed: int, faults, video_dir: Path | None, n_videos: int) -> list[dict[str, Any]]:
    """Episodes ``indices`` (seeds ``seed + index``) in lockstep, one env each; one row each."""
    n_obs, n_act = policy.cfg.n_obs_steps, policy.cfg.n_action_steps
    record = video_dir is not None and indices[0] < n_videos
    results = run_episodes(envs[: len(indices)], policy, [seed + i for i in indices], n_obs, n_act, faults=faults, record=record)
    rows = []
    for index, env, (row, frames) in zip(indices, envs, results):
        row = {"episode": index, **row}
        if record:
            video_dir.mkdir(parents=True, exist_ok=True)
            row["video"] = str(save_video(frames, video_dir / f"episode_{index:03d}.mp4", env.metadata.get("render_fps", 10)))
        rows.append(row)
    return rows


def _lockstep_groups(episodes: int, lockstep: int, exact: bool, n_videos: int, filming: bool) -> list[list[int]]:
    """Episode indices split into groups run together: ``lockstep`` at a time where that is exact,
    else one by one; filmed episodes (the first ``n_videos``) always one by one (one renderer)."""
    size = max(1, lockstep) if exact else 1
    first = min(n_videos, episodes) if filming else 0
    singles = [[k] for k in range(first)]
    rest = list(range(first, episodes))
    return singles + [rest[i : i + size] for i in range(0, len(rest), size)]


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
    """Run ``episodes`` episodes in this process; one row of metrics per episode. ``env`` is one env
    or a list of them: with K envs, up to K episodes run in lockstep where that is exact."""
    policy.eval()
    envs = list(env) if isinstance(env, (list, tuple)) else [env]
    video_dir = None if video_dir is None else Path(video_dir)
    groups = _lockstep_groups(episodes, len(envs), lockstep_exact(policy.cfg, faults), n_videos, video_dir is not None)
    rows = []
    with tqdm(total=episodes, desc="eval", unit="episode", disable=not progress) as bar:
        for indices in groups:
            rows += _episodes(envs, policy, indices, seed, faults, video_dir, n_videos)
            bar.update(len(indices))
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
    lockstep: int = LOCKSTEP  # episodes run together where exact; 1 = one at a time
    device: str = "auto"  # where the policy runs (auto: CUDA when present); the simulator stays on the CPU
    #: actions executed per plan (None: the run's ``policy.n_action_steps``); training never uses it,
    #: so any value with ``n_obs_steps - 1 + n_action_steps <= horizon`` fits a trained run
    n_action_steps: int | None = None
    #: run a ``latenttom`` checkpoint as ``latenttom_sl`` (:func:`~sheafpolicy.train.build.with_consensus_at_inference`)
    consensus_at_inference: bool = False
    #: SL's step with ``consensus_at_inference``: a number or "auto" (None: the run's ``policy.sl_eta``)
    sl_eta: float | str | None = None

    @classmethod
    def make(cls, checkpoint: str | Path, episodes: int, env_overrides: dict[str, Any] | None = None, **kwargs: Any) -> "EvalJob":
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        if kwargs.get("lockstep", LOCKSTEP) < 1:
            raise ValueError(f"lockstep must be >= 1, got {kwargs['lockstep']}")
        video_dir = kwargs.pop("video_dir", None)
        return cls(str(checkpoint), episodes, video_dir=None if video_dir is None else str(video_dir),
                   env_overrides=tuple(sorted((env_overrides or {}).items())), **kwargs)


#: per process, loaded on first use: (checkpoint, use_ema, device, n_action_steps, consensus_at_inference, sl_eta) ->
#: (policy, dataset meta), and
#: (task and options, env_overrides) -> envs, shared by the checkpoints of one task.
_POLICIES: dict[tuple, tuple[Any, dict]] = {}
_ENVS: dict[tuple, list[Any]] = {}


def _loaded(job: EvalJob, n_envs: int = 1) -> tuple[Any, list[Any]]:
    """The job's policy and at least ``n_envs`` envs of its task (made on demand, kept)."""
    key = (job.checkpoint, job.use_ema, job.device, job.n_action_steps, job.consensus_at_inference, job.sl_eta)
    if key not in _POLICIES:
        policy, state = load_policy(job.checkpoint, use_ema=job.use_ema, device=job.device,
                                    consensus_at_inference=job.consensus_at_inference, sl_eta=job.sl_eta)
        if job.n_action_steps is not None:
            policy.cfg = dataclasses.replace(policy.cfg, n_action_steps=job.n_action_steps)
        _POLICIES[key] = (policy.eval(), state["dataset_meta"])
    policy, meta = _POLICIES[key]
    envs = _ENVS.setdefault((json.dumps([meta["task"], meta.get("options", {})], sort_keys=True), job.env_overrides), [])
    while len(envs) < n_envs:
        envs.append(make_env_for(meta, **dict(job.env_overrides)))
    return policy, envs


def _run_task(task: tuple[str, EvalJob, list[int], dict[str, AgentFaults]]) -> tuple[str, list[dict[str, Any]]]:
    name, job, indices, faults = task
    policy, envs = _loaded(job, len(indices))
    video_dir = None if job.video_dir is None else Path(job.video_dir)
    return name, _episodes(envs, policy, indices, job.seed, faults, video_dir, job.n_videos)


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
        policy_config = PolicyConfig.from_dict(load_checkpoint(latest_checkpoint(job.checkpoint))[1]["policy_config"])
        faults = parse_faults(job.faults_spec, policy_config.agents)
        exact = lockstep_exact(policy_config, faults)
        size = min(job.lockstep, -(-job.episodes // max(1, workers)))  # at least one group per worker
        groups = _lockstep_groups(job.episodes, size, exact, job.n_videos, job.video_dir is not None)
        tasks += [(name, job, indices, faults) for indices in groups]
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in jobs}
    bar = tqdm(total=sum(len(t[2]) for t in tasks), desc="eval", unit="episode", disable=not progress)
    if workers <= 1 or len(tasks) <= 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as in the workers: batch-1 inference gains nothing from threads
        try:
            for task in tasks:
                name, rows = _run_task(task)
                results[name] += rows
                bar.update(len(rows))
        finally:
            torch.set_num_threads(threads)
    else:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(tasks)), _worker_init) as pool:
            for name, rows in pool.imap_unordered(_run_task, tasks):
                results[name] += rows
                bar.update(len(rows))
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
