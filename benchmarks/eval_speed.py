"""Evaluation throughput: K episodes in lockstep against the serial loop (episodes/s, one process).

The demo's NDDP network (two ``[32, 64]`` U-Nets, horizon 8, 4 executed steps, DDIM 10; or
``--head mlp``) with random weights and a fitted normaliser, pusht2 with low-dim observations
(``obs_mode=state``), one torch thread. Untrained, every episode runs to ``max_steps`` (120), the
slowest case. Serial and lockstep runs alternate ``--rounds`` times, so load from other jobs hits
both alike; the ratio of episodes/s is given per round and as the median::

    nice -n 10 .venv/bin/python benchmarks/eval_speed.py [--lockstep 25] [--serial-episodes 4] [--rounds 2]

Writes ``benchmarks/results/eval_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from sheafpolicy.envs import make
from sheafpolicy.evaluate.rollout import run_episode, run_episodes
from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.train.checkpoint import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "eval_speed.json"


def demo_policy(env, head: str, method: str) -> LatentToMPolicy:
    shapes = {a: {k: sp.shape for k, sp in env.observation_space(a).items()} for a in env.possible_agents}
    cfg = PolicyConfig(method=method, agents=list(shapes), edges=[[0, 1]], obs_shapes=shapes, action_dims={a: 2 for a in shapes},
                       horizon=8, n_obs_steps=2, n_action_steps=4, down_dims=(32, 64), num_inference_steps=10, head=head)
    torch.manual_seed(0)
    policy = LatentToMPolicy(cfg).eval()
    g = torch.Generator().manual_seed(0)
    policy.fit_normalizer({"obs": {a: {k: 2 * torch.rand(100, *s, generator=g) - 1 for k, s in shapes[a].items()} for a in shapes},
                           "action": {a: 0.2 * torch.rand(100, 2, generator=g) - 0.1 for a in shapes}})
    return policy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lockstep", type=int, default=25)
    parser.add_argument("--serial-episodes", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--head", default="unet", choices=["unet", "mlp"])
    parser.add_argument("--method", default="nddp")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    envs = [make("pusht2", obs_mode="state") for _ in range(args.lockstep)]
    policy = demo_policy(envs[0], args.head, args.method)
    n_obs, n_act = policy.cfg.n_obs_steps, policy.cfg.n_action_steps
    rounds = []
    for r in range(args.rounds):
        seeds = [500_000 + 1000 * r + k for k in range(args.lockstep)]
        start = time.perf_counter()
        for seed in seeds[: args.serial_episodes]:
            run_episode(envs[0], policy, seed, n_obs, n_act)
        serial = args.serial_episodes / (time.perf_counter() - start)
        start = time.perf_counter()
        run_episodes(envs, policy, seeds, n_obs, n_act)
        lockstep = args.lockstep / (time.perf_counter() - start)
        rounds.append({"serial_episodes_per_s": serial, "lockstep_episodes_per_s": lockstep, "ratio": lockstep / serial})
        print(f"round {r}: serial {serial:.3f} episodes/s, lockstep (K={args.lockstep}) {lockstep:.3f} episodes/s, {lockstep / serial:.1f}x")
    ratios = [r["ratio"] for r in rounds]
    print(f"lockstep / serial: median {statistics.median(ratios):.1f}x (range {min(ratios):.1f}-{max(ratios):.1f}x over {len(ratios)} rounds)")
    payload = {"machine": {"description": f"{os.cpu_count()}-core CPU, no GPU (shared with other jobs)", "platform": platform.platform(),
                           "torch": torch.__version__, "threads": 1},
               "setup": {"method": args.method, "head": args.head, "task": "pusht2", "obs_mode": "state", "max_steps": envs[0].max_steps,
                         "lockstep": args.lockstep, "serial_episodes": args.serial_episodes},
               "command": "benchmarks/eval_speed.py " + " ".join(argv if argv is not None else sys.argv[1:]),
               "rounds": rounds, "median_ratio": statistics.median(ratios)}
    atomic_write_text(args.out, json.dumps(payload, indent=1))
    for env in envs:
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
