"""Simulation speed and expert success rates; writes benchmarks/results/sim_speed.json.

    MUJOCO_GL=egl .venv/bin/python benchmarks/sim_speed.py [--episodes 100] [--pour-episodes 100]
        [--pour-large-episodes 100] [--transport-episodes 100]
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

from sheafpolicy.envs import Scene, SceneSpec, make, ring_bases, run_expert_episode


def physics_rate(n_arms: int, seconds: float = 1.0) -> float:
    scene = Scene(SceneSpec(bases=ring_bases(n_arms, 0.5)))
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


def expert_success(task: str, episodes: int, **options) -> dict:
    env = make(task, **options)
    ok, lengths, outcomes, t0 = 0, [], {}, time.perf_counter()
    for seed in range(episodes):
        info = run_expert_episode(env, seed)
        ok += int(info["success"])
        lengths.append(env.t)
        if "outcome" in info:
            outcomes[info["outcome"]] = outcomes.get(info["outcome"], 0) + 1
    out = {"episodes": episodes, "success_rate": ok / episodes, "mean_length": float(np.mean(lengths)),
           "seconds_per_episode": (time.perf_counter() - t0) / episodes}
    if outcomes:
        out["outcomes"] = outcomes
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--pour-episodes", type=int, default=100)
    parser.add_argument("--pour-large-episodes", type=int, default=100, help="pour2 with 48 beans")
    parser.add_argument("--transport-episodes", type=int, default=100)
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, no GPU "
                         f"(MuJoCo {mujoco.__version__}, software EGL rendering)",
              "physics_steps_per_s": {}, "env_steps_per_s": {}, "experts": {}}
    for n in (2, 4, 8):
        result["physics_steps_per_s"][f"bare_scene_n{n}"] = physics_rate(n)
    scenes = [("pusht2", {}), ("pour2", {}), ("transport_n", {"n_arms": 4}), ("transport_n", {"n_arms": 8})]
    for task, opts in scenes:
        name = task + (f"_n{opts['n_arms']}" if opts else "")
        for mode in ("state", "both"):
            result["env_steps_per_s"][f"{name}/{mode}"] = env_rate(task, mode, **opts)
            print(name, mode, round(result["env_steps_per_s"][f"{name}/{mode}"], 1), flush=True)
    for key, task, n, opts in [("pusht2", "pusht2", args.episodes, {}),
                               ("pusht2_asymmetric", "pusht2", args.episodes, {"friction": "asymmetric"}),
                               ("pour2", "pour2", args.pour_episodes, {}),
                               ("pour2_48beans", "pour2", args.pour_large_episodes, {"n_beans": 48}),
                               ("transport_n3", "transport_n", args.transport_episodes, {"n_arms": 3}),
                               ("transport_n4", "transport_n", args.transport_episodes, {"n_arms": 4}),
                               ("transport_n8", "transport_n", args.transport_episodes, {"n_arms": 8})]:
        if n > 0:
            result["experts"][key] = expert_success(task, n, **opts)
            print(key, result["experts"][key], flush=True)
    out = Path(__file__).parent / "results" / "sim_speed.json"
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
