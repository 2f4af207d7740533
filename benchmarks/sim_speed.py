"""Simulation speed; writes benchmarks/results/sim_speed.json.

    MUJOCO_GL=egl .venv/bin/python benchmarks/sim_speed.py

The experts' success rates (and seconds per episode) are the task property table's
(benchmarks/task_properties.py, docs/tasks.md).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import mujoco
import numpy as np

from sheafpolicy.envs import Scene, SceneSpec, make, ring_bases
from sheafpolicy.train.checkpoint import atomic_write_text


def physics_rate(n_arms: int, seconds: float = 1.0) -> float:
    """Physics steps per second of N arms on a ring, folded (tips above their bases): no contacts."""
    scene = Scene(SceneSpec(bases=ring_bases(n_arms, 0.5)))
    for i, (x, y, yaw) in enumerate(scene.base_pose):
        scene.set_arm(i, np.array([x + 0.15 * np.cos(yaw), y + 0.15 * np.sin(yaw), 0.3]), -np.pi / 2)
    mujoco.mj_forward(scene.model, scene.data)
    if scene.data.ncon:
        raise RuntimeError(f"the folded {n_arms}-arm pose has {scene.data.ncon} contacts")
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            mujoco.mj_step(scene.model, scene.data)
        steps += 100
    return steps / (time.perf_counter() - t0)


def env_rate(task: str, obs_mode: str, steps: int = 60, **options) -> float:
    env = make(task, obs_mode=obs_mode, **options)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    t0, done = time.perf_counter(), 0
    while done < steps:
        if not env.agents:
            env.reset(seed=done)
        env.step({a: rng.uniform(-0.3, 0.3, env.action_dim) for a in env.agents})
        done += 1
    return done / (time.perf_counter() - t0)


def main() -> None:
    argparse.ArgumentParser(description=__doc__).parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, no GPU "
                         f"(MuJoCo {mujoco.__version__}, software EGL rendering)",
              "physics_steps_per_s": {}, "env_steps_per_s": {}}
    for n in (2, 4, 8, 16):
        result["physics_steps_per_s"][f"bare_scene_n{n}"] = physics_rate(n)
    scenes = [("pusht2", {}), ("pour2", {}), ("transport_n", {"n_arms": 4}), ("transport_n", {"n_arms": 8}),
              ("transport_n", {"n_arms": 16})]
    for task, opts in scenes:
        name = task + (f"_n{opts['n_arms']}" if opts else "")
        for mode in ("state", "both"):
            result["env_steps_per_s"][f"{name}/{mode}"] = env_rate(task, mode, **opts)
            print(name, mode, round(result["env_steps_per_s"][f"{name}/{mode}"], 1), flush=True)
    out = Path(__file__).parent / "results" / "sim_speed.json"
    atomic_write_text(out, json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
