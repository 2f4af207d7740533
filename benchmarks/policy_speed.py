"""Policy speed: training-step time and per-control-step inference latency.

For N = 2, 4, 8 agents on a chain graph, low-dim and 96x96 image observations, the N agents'
networks batched (one vmapped call) or looped; LatentToM vs NDDP at the same backbone
(the default small config); inference with DDIM 10 and 16 steps at batch 1.
Writes benchmarks/results/policy_speed.json and prints a markdown table.

    .venv/bin/python benchmarks/policy_speed.py            # ~6 min on the shared 2-core CPU
    .venv/bin/python benchmarks/policy_speed.py --repeats 1 --agents 2 4   # quicker
    .venv/bin/python benchmarks/policy_speed.py --device cuda --precision bf16 [--compile]

``--device`` / ``--precision`` / ``--compile`` apply to every case (the training step under
autocast, fp16 with a GradScaler; inference under autocast; ``--compile``: torch.compile of the
per-agent stacks, warmed up before timing). benchmarks/gpu_check.py uses these functions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch
from tqdm import tqdm

from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.train.device import PRECISIONS, autocast, compile_stacks, grad_scaler, resolve_device

RESULTS = Path(__file__).resolve().parent / "results" / "policy_speed.json"


def make_config(method: str, n: int, image: bool, batched: bool, ddim_steps: int = 10) -> PolicyConfig:
    agents = [f"arm{i}" for i in range(n)]
    shapes = {a: {"ego/eef": (7,), "con/state": (10,)} for a in agents}
    if image:
        for a in agents:
            shapes[a] = {"ego/eef": (7,), "ego/wrist_rgb": (96, 96, 3), "con/camera_rgb": (96, 96, 3)}
    return PolicyConfig(method=method, agents=agents, edges=[[i, i + 1] for i in range(n - 1)], obs_shapes=shapes,
                        action_dims={a: 2 for a in agents}, horizon=16, n_obs_steps=2, n_action_steps=8,
                        batched_agents=batched, num_inference_steps=ddim_steps)


def make_batch(cfg: PolicyConfig, b: int, device: torch.device = torch.device("cpu")) -> dict:
    obs = {
        a: {k: torch.randint(0, 256, (b, cfg.n_obs_steps, *s), dtype=torch.uint8, device=device) if k.endswith("rgb")
            else torch.randn(b, cfg.n_obs_steps, *s, device=device)
            for k, s in cfg.obs_shapes[a].items()}
        for a in cfg.agents
    }
    return {"obs": obs, "action": {a: torch.randn(b, cfg.horizon, cfg.action_dims[a], device=device) for a in cfg.agents}}


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, repeats: int, device: torch.device = torch.device("cpu"), warmup: int = 1) -> dict:
    """Wall-clock seconds of ``fn()`` (kernels finished: CUDA is synchronised), after ``warmup`` calls;
    ``first_s`` is the first warm-up call (with ``--compile``: the compilation)."""
    first = None
    for _ in range(warmup):
        t = time.perf_counter()
        fn()
        _synchronize(device)
        first = time.perf_counter() - t if first is None else first
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _synchronize(device)
        times.append(time.perf_counter() - t)
    return {"median_s": statistics.median(times), "min_s": min(times), "first_s": first, "repeats": repeats}


def train_step_fn(policy: LatentToMPolicy, batch: dict, precision: str = "fp32"):
    """One AdamW step as the trainer takes it (autocast; fp16 with a GradScaler)."""
    device = policy.device
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    scaler = grad_scaler(device, precision)

    def step():
        with autocast(device, precision):
            loss = policy.compute_loss(batch)["loss"]
        opt.zero_grad(set_to_none=True)
        if scaler is None:
            loss.backward()
            opt.step()
        else:
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()

    return step


def infer_fn(policy: LatentToMPolicy, obs: dict, precision: str = "fp32"):
    """One control step's action chunk (``predict_action``) under autocast."""

    def act():
        with autocast(policy.device, precision):
            policy.predict_action(obs)

    return act


def prepared_policy(cfg: PolicyConfig, device: torch.device, compile: bool, train: bool) -> LatentToMPolicy:
    policy = LatentToMPolicy(cfg).to(device).train(train)
    if compile:
        compile_stacks(policy)
    return policy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--train-batch-lowdim", type=int, default=32)
    parser.add_argument("--train-batch-image", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu", help="auto, cpu, cuda, cuda:K or mps")
    parser.add_argument("--precision", default="fp32", choices=PRECISIONS)
    parser.add_argument("--compile", action="store_true", help="torch.compile the per-agent stacks (warmed up first)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cases = []
    for obs in ("lowdim", "image"):
        for n in args.agents:
            for batched in (True, False):
                for method in ("nddp", "latenttom"):
                    cases.append(("train", obs, n, batched, method, None))
                for steps in (10, 16):
                    cases.append(("infer", obs, n, batched, "latenttom_sl", steps))
    rows = []
    for kind, obs, n, batched, method, steps in tqdm(cases, desc="policy_speed"):
        cfg = make_config(method, n, obs == "image", batched, steps or 10)
        policy = prepared_policy(cfg, device, args.compile, train=kind == "train")
        if kind == "train":
            b = args.train_batch_image if obs == "image" else args.train_batch_lowdim
            result = timed(train_step_fn(policy, make_batch(cfg, b, device), args.precision), args.repeats, device)
        else:
            b = 1
            result = timed(infer_fn(policy, make_batch(cfg, 1, device)["obs"], args.precision), args.repeats, device)
        rows.append({"kind": kind, "obs": obs, "agents": n, "batched": batched, "method": method, "ddim_steps": steps,
                     "batch": b, **result})

    machine = {**machine_facts(device), "threads": args.threads, "precision": args.precision, "compile": args.compile}
    payload = {"machine": machine, "config": "PolicyConfig defaults (small)", "rows": rows,
               "command": "benchmarks/policy_speed.py " + " ".join(argv or [])}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=args.out.parent, delete=False, suffix=".tmp") as f:
        json.dump(payload, f, indent=1)
    os.replace(f.name, args.out)
    print(table(rows))
    return 0


def machine_facts(device: torch.device) -> dict:
    """What the numbers were measured on (the GPU named when there is one)."""
    facts = {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
             "torch": torch.__version__, "device": str(device)}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        facts.update(gpu=props.name, gpu_memory_gib=round(props.total_memory / 2**30, 1), cuda=torch.version.cuda)
        facts["description"] = f"{props.name}, {os.cpu_count()} CPU cores"
    else:
        facts["description"] = f"{os.cpu_count()}-core CPU, no GPU (shared with other jobs)"
    return facts


def _lookup(rows, **key):
    found = [r for r in rows if all(r[k] == v for k, v in key.items())]
    return found[0]["min_s"] if found else float("nan")


def table(rows: list[dict]) -> str:
    """Markdown tables of the best-of-``repeats`` times (the least disturbed by other jobs on a shared
    machine): training step (ms) and inference latency (ms), with the two target ratios."""
    agents = sorted({r["agents"] for r in rows})
    lines = ["| obs | N | NDDP train (batched / looped) | LatentToM train (batched / looped) | LatentToM / NDDP (batched) |",
             "|---|---|---|---|---|"]
    for obs in ("lowdim", "image"):
        for n in agents:
            t = {(m, bt): _lookup(rows, kind="train", obs=obs, agents=n, method=m, batched=bt) * 1e3
                 for m in ("nddp", "latenttom") for bt in (True, False)}
            lines.append(f"| {obs} | {n} | {t['nddp', True]:.0f} / {t['nddp', False]:.0f} ms | "
                         f"{t['latenttom', True]:.0f} / {t['latenttom', False]:.0f} ms | {t['latenttom', True] / t['nddp', True]:.2f}x |")
    lines += ["", "| obs | N | DDIM 10 (batched / looped) | DDIM 16 (batched / looped) | vs N=2, DDIM 10 batched |",
              "|---|---|---|---|---|"]
    for obs in ("lowdim", "image"):
        base = _lookup(rows, kind="infer", obs=obs, agents=agents[0], batched=True, ddim_steps=10)
        for n in agents:
            t = {(s, bt): _lookup(rows, kind="infer", obs=obs, agents=n, batched=bt, ddim_steps=s) * 1e3
                 for s in (10, 16) for bt in (True, False)}
            lines.append(f"| {obs} | {n} | {t[10, True]:.0f} / {t[10, False]:.0f} ms | {t[16, True]:.0f} / {t[16, False]:.0f} ms | "
                         f"{t[10, True] / (base * 1e3):.2f}x |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
