"""A robosuite task's expert (``lift2``, ``handover2``): success over seeds and seconds per episode;
writes benchmarks/results/<task>_expert.json.

    MUJOCO_GL=egl .venv/bin/python benchmarks/robosuite_expert.py [--task lift2] [--episodes 100] [--seed 0]
        [--warmup-seed 999999] [--json PATH] [--<task option> VALUE ...]

One warm-up episode (``--warmup-seed``, not counted) runs first, so robosuite's numba compile and
caches never land in the timed episodes; each episode is timed from ``reset`` to its last step.
The results go to ``--json`` (default ``benchmarks/results/<task>_expert.json``).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from sheafpolicy.data.collect import parse_task_options
from sheafpolicy.envs import make, run_expert_episode
from sheafpolicy.envs.properties import wilson_interval

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
TASKS = ("lift2", "handover2")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", choices=TASKS, default="lift2")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warmup-seed", type=int, default=999999)
    ap.add_argument("--json", type=Path)
    args, rest = ap.parse_known_args()
    path = args.json or RESULTS / f"{args.task}_expert.json"
    env = make(args.task, **parse_task_options(rest))
    t0 = time.perf_counter()
    run_expert_episode(env, args.warmup_seed)
    warmup = time.perf_counter() - t0
    seconds, outcomes, steps, failed = [], collections.Counter(), [], []
    sums: collections.defaultdict = collections.defaultdict(float)
    for s in range(args.seed, args.seed + args.episodes):
        t0 = time.perf_counter()
        info = run_expert_episode(env, s)
        seconds.append(time.perf_counter() - t0)
        outcomes[info["outcome"]] += 1
        steps.append(env.t)
        floats = {k: float(v) for k, v in info.items() if isinstance(v, (float, np.floating))}
        for k, v in floats.items():
            sums[k] += v
        if not info["success"]:
            failed.append(s)
        print(f"seed {s}: {info['outcome']}, {env.t} steps, {seconds[-1]:.1f} s, "
              + ", ".join(f"{k} {v:.3f}" for k, v in floats.items()), flush=True)
    k, n = outcomes["success"], args.episodes
    lo, hi = wilson_interval(k, n)
    result = {"task": args.task, "options": env.config, "seed": args.seed, "episodes": n, "successes": k,
              "rate": k / n, "ci95": [lo, hi], "outcomes": dict(outcomes), "failed_seeds": failed,
              "warmup_seconds": warmup, "seconds_per_episode": float(np.mean(seconds)),
              "median_seconds_per_episode": float(np.median(seconds)), "steps_per_episode": float(np.mean(steps)),
              "env_steps_per_s": float(np.sum(steps) / np.sum(seconds)),
              "metric_means": {key: v / n for key, v in sums.items()},
              "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    print(f"{args.task} expert {k}/{n} = {100 * k / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}], "
          f"{result['seconds_per_episode']:.2f} s/episode ({result['env_steps_per_s']:.1f} env steps/s), "
          f"warm-up {warmup:.1f} s, outcomes {dict(outcomes)}")


if __name__ == "__main__":
    main()
