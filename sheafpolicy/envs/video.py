"""Episode videos (GIF or MP4, by the file's suffix) through imageio."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np


def save_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 10) -> Path:
    """Write ``uint8 [H, W, 3]`` frames to ``path`` (``.gif`` or ``.mp4``), atomically."""
    import imageio.v2 as imageio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"video path must end in .gif or .mp4, got {path.name!r}")
    if len(frames) == 0:
        raise ValueError("no frames to write")
    tmp = path.with_name(f".{path.stem}.tmp{suffix}")
    if suffix == ".gif":
        imageio.mimsave(tmp, list(frames), duration=1.0 / fps, loop=0)
    else:
        imageio.mimsave(tmp, list(frames), fps=fps, macro_block_size=1)
    os.replace(tmp, path)
    return path


def record_episode(env, act: Callable[[dict], dict], path: str | os.PathLike, seed: int | None = None,
                   fps: int | None = None) -> dict:
    """Run one episode with ``act(obs) -> actions``, write its ``env.render()`` frames to ``path``.

    Returns the last step's info of ``arm0`` (the task metrics).
    """
    obs, infos = env.reset(seed=seed)
    frames, info = [env.render()], infos[env.possible_agents[0]]
    while env.agents:
        obs, _, _, _, infos = env.step(act(obs))
        info = infos[env.possible_agents[0]]
        frames.append(env.render())
    save_video(frames, path, fps or env.control_hz)
    return info
