"""Seeded evaluation of a trained policy: many episodes, optionally in worker processes.

Episode ``k`` uses seed ``seed + k`` for the env's initial state, the policy's sampling noise
and the faults, so results do not depend on how episodes are spread over workers. Workers
(``spawn``, one torch thread each) each load the checkpoint once.
"""

from __future__ import annotations

import multiprocessing
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from sheafpolicy.evaluate.faults import AgentFaults
from sheafpolicy.evaluate.rollout import run_episode

__all__ = ["EVAL_SEED", "evaluate_checkpoint", "evaluate_policy", "write_video"]

#: evaluation seeds start here, far from the seeds data collection uses (0, 1, ...).
EVAL_SEED = 100_000


def write_video(frames: list, path: str | Path, fps: int) -> Path:
    """Write RGB frames ``[H, W, 3]`` as MP4 (GIF when the suffix is ``.gif``)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    return path


def _episode(env, policy, index: int, seed: int, faults, video_dir: Path | None, n_videos: int) -> dict[str, Any]:
    n_obs, n_act = policy.cfg.n_obs_steps, policy.cfg.n_action_steps
    record = video_dir is not None and index < n_videos
    row, frames = run_episode(env, policy, seed + index, n_obs, n_act, faults=faults, record=record)
    row = {"episode": index, **row}
    if record:
        row["video"] = str(write_video(frames, video_dir / f"episode_{index:03d}.mp4", env.metadata.get("render_fps", 10)))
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


_WORKER: dict[str, Any] = {}


def _worker_init(checkpoint: str, env_overrides: dict[str, Any], use_ema: bool) -> None:
    from sheafpolicy.evaluate.loading import load_run

    torch.set_num_threads(1)
    policy, env, _ = load_run(checkpoint, use_ema=use_ema, env_overrides=env_overrides)
    _WORKER.update(policy=policy.eval(), env=env)


def _worker_episode(args: tuple) -> dict[str, Any]:
    index, seed, faults, video_dir, n_videos = args
    return _episode(_WORKER["env"], _WORKER["policy"], index, seed, faults, video_dir, n_videos)


def evaluate_checkpoint(
    checkpoint: str | Path,
    episodes: int,
    faults_spec: str | None = None,
    seed: int = EVAL_SEED,
    workers: int = 1,
    video_dir: str | Path | None = None,
    n_videos: int = 1,
    use_ema: bool = True,
    env_overrides: dict[str, Any] | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Evaluate a run directory or checkpoint; ``workers > 1`` spreads episodes over processes."""
    from sheafpolicy.evaluate.faults import parse_faults
    from sheafpolicy.evaluate.loading import load_run

    env_overrides = dict(env_overrides or {})
    video_dir = None if video_dir is None else Path(video_dir)
    policy, env, _ = load_run(checkpoint, use_ema=use_ema, env_overrides=env_overrides)
    faults = parse_faults(faults_spec, list(env.possible_agents))  # errors surface before any worker starts
    if workers <= 1 or episodes <= 1:
        try:
            return evaluate_policy(policy, env, episodes, faults, seed, video_dir, n_videos, progress)
        finally:
            env.close()
    env.close()
    del policy
    context = multiprocessing.get_context("spawn")
    jobs = [(k, seed, faults, video_dir, n_videos) for k in range(episodes)]
    with context.Pool(min(workers, episodes), _worker_init, (str(checkpoint), env_overrides, use_ema)) as pool:
        rows = list(tqdm(pool.imap_unordered(_worker_episode, jobs), total=episodes, desc="eval", unit="episode", disable=not progress))
    return sorted(rows, key=lambda r: r["episode"])
