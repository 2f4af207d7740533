"""Batch-1 inference latency of our ``predict_action`` against Diffusion Policy's reference U-Net.

In one process, side by side (interleaved repeats, one torch thread): NDDP's ``predict_action``
for two agents (``[32, 64]`` U-Nets, horizon 8, DDIM 10, the demo's low-dim pusht2 shapes) against
two of Diffusion Policy's own ``ConditionalUnet1D`` (same sizes: input 2, the same global-condition
width, step embedding 64, kernel 5, 8 groups, FiLM scale + bias) each sampled with diffusers'
``DDIMScheduler`` the way ``DiffusionUnetLowdimPolicy.conditional_sample`` does it. The reference
is not part of this project: fetch ``real-stanford/diffusion_policy`` and pass the directory that
holds its ``diffusion_policy/`` package (it needs ``einops``: ``pip install -e ".[bench]"``)::

    .venv/bin/python benchmarks/reference_latency.py --dp-path /path/to/diffusion_policy [--repeats 30]

Prints the median latencies with their interquartile ranges, the ratio ours / reference (with
the 2.5-97.5% range of the per-repeat ratios), a breakdown of our call, and writes
``benchmarks/results/reference_latency.json``.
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

import numpy as np
import torch

from sheafpolicy.nn.schedulers import make_noise_scheduler
from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.train.checkpoint import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "reference_latency.json"
SHAPES = {a: {"ego/eef": (2,), "con/state": (8,)} for a in ("arm0", "arm1")}  # pusht2, obs_mode=state


def our_policy(method: str, head: str) -> LatentToMPolicy:
    cfg = PolicyConfig(method=method, agents=list(SHAPES), edges=[[0, 1]], obs_shapes=SHAPES,
                       action_dims={a: 2 for a in SHAPES}, horizon=8, n_obs_steps=2, n_action_steps=4,
                       down_dims=(32, 64), num_inference_steps=10, sampler="ddim", head=head)
    policy = LatentToMPolicy(cfg).eval()
    data = {"obs": {a: {k: torch.randn(64, *s) for k, s in SHAPES[a].items()} for a in SHAPES},
            "action": {a: torch.randn(64, 2) for a in SHAPES}}
    policy.fit_normalizer(data)
    return policy


class ReferencePolicy:
    """Two agents, each Diffusion Policy's ConditionalUnet1D sampled as in its low-dim policy
    (``conditional_sample`` with ``obs_as_global_cond``), min-max normalisation around it."""

    def __init__(self, unet_cls, cond_dim: int, horizon: int = 8, action_dim: int = 2, steps: int = 10):
        self.models = [unet_cls(input_dim=action_dim, global_cond_dim=cond_dim, diffusion_step_embed_dim=64,
                                down_dims=[32, 64], kernel_size=5, n_groups=8, cond_predict_scale=True).eval()
                       for _ in SHAPES]
        self.scheduler = make_noise_scheduler("ddim", 100)  # diffusers' DDIMScheduler, Diffusion Policy's settings
        self.horizon, self.action_dim, self.steps, self.cond_dim = horizon, action_dim, steps, cond_dim
        self.scale, self.offset = torch.rand(cond_dim) + 0.5, torch.randn(cond_dim)

    @torch.no_grad()
    def predict_action(self, global_cond: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for model in self.models:
            cond = global_cond * self.scale + self.offset  # the normaliser
            trajectory = torch.randn(1, self.horizon, self.action_dim)
            condition_mask = torch.zeros_like(trajectory, dtype=torch.bool)
            self.scheduler.set_timesteps(self.steps)
            for t in self.scheduler.timesteps:
                trajectory[condition_mask] = trajectory[condition_mask]
                eps = model(trajectory, t, global_cond=cond)
                trajectory = self.scheduler.step(eps, t, trajectory).prev_sample
            out.append((trajectory - self.offset[: self.action_dim]) / self.scale[: self.action_dim])
        return out


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def breakdown(policy: LatentToMPolicy, obs: dict, repeats: int) -> dict[str, float]:
    """Median ms of the parts of one ``predict_action``: observation preparation, encoders, one
    denoising call of the heads, one scheduler step (each called alone)."""
    c = policy.cfg
    prepared = policy._prepare(obs, train=False)
    h_ego, h_con = policy._encode(prepared)
    cond = policy._conditions(h_ego, h_con, prepared)
    x = [torch.randn(1, c.horizon, 2) for _ in cond]
    k = torch.tensor(50)
    scheduler = policy.sample_scheduler
    scheduler.set_timesteps(c.num_inference_steps)
    flat = torch.randn(1, 2 * c.horizon * 2)
    parts = {
        "prepare": lambda: policy._prepare(obs, train=False),
        "encode": lambda: policy._encode(prepared),
        "heads (one denoising step, all agents)": lambda: policy.heads([(xi, k, g) for xi, g in zip(x, cond)], c.batched_agents),
        "scheduler.step": lambda: scheduler.step(flat, scheduler.timesteps[3], flat),
    }
    with torch.no_grad():
        return {name: 1e3 * statistics.median(timed(fn) for _ in range(repeats)) for name, fn in parts.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dp-path", required=True, type=Path, help="directory holding Diffusion Policy's diffusion_policy/ package")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--method", default="nddp")
    parser.add_argument("--head", default="unet", choices=["unet", "mlp"])
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if not (args.dp_path / "diffusion_policy" / "model" / "diffusion" / "conditional_unet1d.py").is_file():
        print(f"reference_latency: error: {args.dp_path} has no diffusion_policy/model/diffusion/conditional_unet1d.py", file=sys.stderr)
        return 2
    sys.path.insert(0, str(args.dp_path))
    from diffusion_policy.model.diffusion.conditional_unet1d import ConditionalUnet1D as ReferenceUnet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    ours = our_policy(args.method, args.head)
    cond_dim = sum(ours.ego_dims[:1]) + ours.con_dims[0]  # the heads' observation condition [h_ego, h_con]
    reference = ReferencePolicy(ReferenceUnet, cond_dim)
    obs = {a: {k: torch.randn(1, 2, *s) for k, s in SHAPES[a].items()} for a in SHAPES}
    global_cond = torch.randn(1, cond_dim)
    for _ in range(3):  # warm-up
        ours.predict_action(obs), reference.predict_action(global_cond)
    times = {"ours": [], "reference": []}
    for _ in range(args.repeats):  # interleaved, so load from other jobs hits both alike
        times["ours"].append(timed(lambda: ours.predict_action(obs)))
        times["reference"].append(timed(lambda: reference.predict_action(global_cond)))
    ratios = np.array(times["ours"]) / np.array(times["reference"])
    summary = {
        name: {"median_ms": 1e3 * float(np.median(t)), "q25_ms": 1e3 * float(np.quantile(t, 0.25)),
               "q75_ms": 1e3 * float(np.quantile(t, 0.75))}
        for name, t in times.items()
    }
    summary["ratio"] = {"median": float(np.median(ratios)), "p2.5": float(np.quantile(ratios, 0.025)),
                        "p97.5": float(np.quantile(ratios, 0.975))}
    summary["breakdown_ms"] = breakdown(ours, obs, args.repeats)
    payload = {
        "machine": {"description": f"{os.cpu_count()}-core CPU, no GPU (shared with other jobs)", "platform": platform.platform(),
                    "processor": platform.processor(), "torch": torch.__version__, "threads": 1},
        "setup": {"method": args.method, "head": args.head, "agents": 2, "down_dims": [32, 64], "horizon": 8, "ddim_steps": 10,
                  "cond_dim": cond_dim, "batch": 1, "repeats": args.repeats},
        "command": "benchmarks/reference_latency.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        **summary,
    }
    atomic_write_text(args.out, json.dumps(payload, indent=1))
    for name in ("ours", "reference"):
        s = summary[name]
        print(f"{name:9s} {s['median_ms']:7.2f} ms (IQR {s['q25_ms']:.2f}-{s['q75_ms']:.2f})")
    r = summary["ratio"]
    print(f"ours / reference: {r['median']:.2f}x (2.5-97.5%: {r['p2.5']:.2f}-{r['p97.5']:.2f}x)")
    for part, ms in summary["breakdown_ms"].items():
        print(f"  {part}: {ms:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
