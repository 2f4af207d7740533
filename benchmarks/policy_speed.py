"""Policy speed: training-step time and per-control-step inference latency.

For N = 2, 4, 8 agents on a chain graph (``--graph``: any spec of ``sheafpolicy.parse_graph``),
low-dim and 96x96 image observations (``--obs``), the N agents' networks batched (one vmapped call)
or looped; LatentToM vs NDDP at the same backbone (the default small config); inference with DDIM
10 and 16 steps at batch 1. Writes benchmarks/results/policy_speed.json after every case (an
interrupted run keeps what finished) and prints a markdown table.

    .venv/bin/python benchmarks/policy_speed.py            # ~6 min on the shared 2-core CPU
    .venv/bin/python benchmarks/policy_speed.py --repeats 1 --agents 2 4   # quicker
    .venv/bin/python benchmarks/policy_speed.py --obs lowdim --agents 16 --graph complete
    .venv/bin/python benchmarks/policy_speed.py --device cuda --precision bf16 [--compile]

``--device`` / ``--precision`` / ``--compile`` apply to every case of the main table (the training
step under autocast, fp16 with a GradScaler; inference under autocast; ``--compile``:
torch.compile of the per-agent stacks, warmed up before timing). benchmarks/gpu_check.py uses
these functions.

``--heads`` instead compares the denoiser heads at the demo's sizes (NDDP, two agents, low-dim
pusht2 shapes, horizon 8, 4 executed steps, DDIM 10): the ``[32, 64]`` U-Net pair against
``head="mlp"`` (width 256, 3 blocks), training step at batch 32 and ``predict_action`` at batch 1,
the two heads' calls alternating; writes ``benchmarks/results/policy_speed_heads.json``.

``--inference-paths`` measures the two inference paths of ``ModuleStack`` (cached standalone
member copies against one vmapped call) for ``latenttom_sl`` at N = 2, 3, 4, 8 agents (low-dim,
batch 1, DDIM 10, the default small network), alternating; writes
``benchmarks/results/policy_speed_inference_paths.json``.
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
from tqdm import tqdm

from sheafpolicy.graph import parse_graph
from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.train.checkpoint import atomic_write_text
from sheafpolicy.train.device import PRECISIONS, autocast, compile_stacks, grad_scaler, resolve_device

RESULTS = Path(__file__).resolve().parent / "results" / "policy_speed.json"


def make_config(method: str, n: int, image: bool, batched: bool, ddim_steps: int = 10, graph: str = "chain") -> PolicyConfig:
    agents = [f"arm{i}" for i in range(n)]
    shapes = {a: {"ego/eef": (7,), "con/state": (10,)} for a in agents}
    if image:
        for a in agents:
            shapes[a] = {"ego/eef": (7,), "ego/wrist_rgb": (96, 96, 3), "con/camera_rgb": (96, 96, 3)}
    return PolicyConfig(method=method, agents=agents, edges=parse_graph(graph, n)[0].edges.T.tolist(), obs_shapes=shapes,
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


def head_comparison(repeats: int, out: Path, argv: list[str]) -> int:
    """The ``--heads`` case of the module docstring."""
    shapes = {a: {"ego/eef": (2,), "con/state": (8,)} for a in ("arm0", "arm1")}
    policies, batches = {}, {}
    for head in ("unet", "mlp"):
        torch.manual_seed(0)
        cfg = PolicyConfig(method="nddp", agents=list(shapes), edges=[[0, 1]], obs_shapes=shapes, action_dims={a: 2 for a in shapes},
                           horizon=8, n_obs_steps=2, n_action_steps=4, down_dims=(32, 64), head=head)
        policies[head] = LatentToMPolicy(cfg)
        batches[head] = make_batch(cfg, 32)
    steps = {h: train_step_fn(p.train(), batches[h]) for h, p in policies.items()}
    obs = {h: {a: {k: v[:1] for k, v in o.items()} for a, o in batches[h]["obs"].items()} for h in policies}
    times = {(kind, h): [] for kind in ("train", "infer") for h in policies}
    for h in policies:  # warm-up
        steps[h]()
    for _ in range(repeats):
        for h in policies:
            start = time.perf_counter()
            steps[h]()
            times["train", h].append(time.perf_counter() - start)
    for p in policies.values():  # inference after training: the weights stay fixed from here on
        p.eval()
    for _ in range(repeats):
        for h, p in policies.items():
            start = time.perf_counter()
            p.predict_action(obs[h])
            times["infer", h].append(time.perf_counter() - start)
    rows = []
    for kind in ("train", "infer"):
        ratios = [m / u for m, u in zip(times[kind, "mlp"], times[kind, "unet"])]
        row = {"kind": kind, **{f"{h}_median_ms": 1e3 * statistics.median(times[kind, h]) for h in policies},
               "mlp_over_unet_median": statistics.median(ratios), "mlp_over_unet_range": [min(ratios), max(ratios)]}
        rows.append(row)
        print(f"{kind}: unet {row['unet_median_ms']:.1f} ms, mlp {row['mlp_median_ms']:.1f} ms, "
              f"mlp / unet {row['mlp_over_unet_median']:.2f}x (range {min(ratios):.2f}-{max(ratios):.2f})")
    params = {h: sum(q.numel() for q in p.parameters()) for h, p in policies.items()}
    payload = {"machine": {"description": f"{os.cpu_count()}-core CPU, no GPU (shared with other jobs)",
                           "platform": platform.platform(), "torch": torch.__version__, "threads": torch.get_num_threads()},
               "config": "NDDP, 2 agents, horizon 8, U-Net (32, 64) vs mlp 256 x 3, train batch 32, inference batch 1, DDIM 10",
               "parameters": params, "repeats": repeats, "rows": rows, "command": "benchmarks/policy_speed.py " + " ".join(argv)}
    write_results(out, payload)
    return 0


def inference_paths(repeats: int, out: Path, argv: list[str]) -> int:
    """The ``--inference-paths`` case of the module docstring."""
    from sheafpolicy.nn.stacking import ModuleStack

    cases = {}
    for n in (2, 3, 4, 8):
        cfg = make_config("latenttom_sl", n, False, True, 10)
        cases[n] = (LatentToMPolicy(cfg).eval(), make_batch(cfg, 1)["obs"])
    paths = {"cached": 8, "vmapped": 1}  # ModuleStack.cached_inference_max for each path
    times = {(n, path): [] for n in cases for path in paths}
    default = ModuleStack.cached_inference_max
    try:
        for _ in range(repeats):
            for n, (policy, obs) in cases.items():
                for path, limit in paths.items():
                    ModuleStack.cached_inference_max = limit
                    policy.predict_action(obs)  # (re)builds the copies outside the timing
                    start = time.perf_counter()
                    policy.predict_action(obs)
                    times[n, path].append(time.perf_counter() - start)
    finally:
        ModuleStack.cached_inference_max = default
    rows = [{"agents": n, **{f"{path}_median_ms": 1e3 * statistics.median(times[n, path]) for path in paths}} for n in cases]
    for r in rows:
        print(f"N={r['agents']}: cached copies {r['cached_median_ms']:.0f} ms, vmapped {r['vmapped_median_ms']:.0f} ms")
    payload = {"machine": {"description": f"{os.cpu_count()}-core CPU, no GPU (shared with other jobs)",
                           "platform": platform.platform(), "torch": torch.__version__, "threads": torch.get_num_threads()},
               "config": "latenttom_sl, low-dim, batch 1, DDIM 10, PolicyConfig defaults (small)", "repeats": repeats,
               "rows": rows, "command": "benchmarks/policy_speed.py " + " ".join(argv)}
    write_results(out, payload)
    return 0


def write_results(out: Path, payload: dict) -> None:
    """``payload`` as JSON at ``out`` (parents created), atomically: a reader never sees half a file."""
    atomic_write_text(out, json.dumps(payload, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--obs", nargs="+", choices=("lowdim", "image"), default=["lowdim", "image"])
    parser.add_argument("--graph", default="chain", help="the agents' graph: complete, ring, chain, star, grid:RxC or an edge list")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--train-batch-lowdim", type=int, default=32)
    parser.add_argument("--train-batch-image", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu", help="auto, cpu, cuda, cuda:K or mps")
    parser.add_argument("--precision", default="fp32", choices=PRECISIONS)
    parser.add_argument("--compile", action="store_true", help="torch.compile the per-agent stacks (warmed up first)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--heads", action="store_true", help="compare the U-Net and MLP heads instead (module docstring)")
    parser.add_argument("--inference-paths", action="store_true", help="compare ModuleStack's two inference paths instead")
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.inference_paths:
        return inference_paths(args.repeats, args.out or RESULTS.with_name("policy_speed_inference_paths.json"), list(argv or sys.argv[1:]))
    if args.heads:
        return head_comparison(args.repeats, args.out or RESULTS.with_name("policy_speed_heads.json"), list(argv or sys.argv[1:]))
    args.out = args.out or RESULTS
    for n in args.agents:  # a graph the family does not define at this N is refused before any timing
        try:
            parse_graph(args.graph, n)
        except ValueError as exc:
            parser.error(str(exc))

    cases = []
    for obs in args.obs:
        for n in args.agents:
            for batched in (True, False):
                for method in ("nddp", "latenttom"):
                    cases.append(("train", obs, n, batched, method, None))
                for steps in (10, 16):
                    cases.append(("infer", obs, n, batched, "latenttom_sl", steps))
    machine = {**machine_facts(device), "threads": args.threads, "precision": args.precision, "compile": args.compile}
    payload = {"machine": machine, "config": "PolicyConfig defaults (small)", "graph": args.graph, "rows": [],
               "command": "benchmarks/policy_speed.py " + " ".join(argv or sys.argv[1:])}
    rows = payload["rows"]
    for kind, obs, n, batched, method, steps in tqdm(cases, desc="policy_speed"):
        cfg = make_config(method, n, obs == "image", batched, steps or 10, args.graph)
        policy = prepared_policy(cfg, device, args.compile, train=kind == "train")
        if kind == "train":
            b = args.train_batch_image if obs == "image" else args.train_batch_lowdim
            result = timed(train_step_fn(policy, make_batch(cfg, b, device), args.precision), args.repeats, device)
        else:
            b = 1
            result = timed(infer_fn(policy, make_batch(cfg, 1, device)["obs"], args.precision), args.repeats, device)
        rows.append({"kind": kind, "obs": obs, "agents": n, "batched": batched, "method": method, "ddim_steps": steps,
                     "batch": b, **result})
        write_results(args.out, payload)  # after every case: a timeout or a kill keeps what finished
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
    observations = [o for o in ("lowdim", "image") if any(r["obs"] == o for r in rows)]
    lines = ["| obs | N | NDDP train (batched / looped) | LatentToM train (batched / looped) | LatentToM / NDDP (batched) |",
             "|---|---|---|---|---|"]
    for obs in observations:
        for n in agents:
            t = {(m, bt): _lookup(rows, kind="train", obs=obs, agents=n, method=m, batched=bt) * 1e3
                 for m in ("nddp", "latenttom") for bt in (True, False)}
            lines.append(f"| {obs} | {n} | {t['nddp', True]:.0f} / {t['nddp', False]:.0f} ms | "
                         f"{t['latenttom', True]:.0f} / {t['latenttom', False]:.0f} ms | {t['latenttom', True] / t['nddp', True]:.2f}x |")
    lines += ["", f"| obs | N | DDIM 10 (batched / looped) | DDIM 16 (batched / looped) | vs N={agents[0]}, DDIM 10 batched |",
              "|---|---|---|---|---|"]
    for obs in observations:
        base = _lookup(rows, kind="infer", obs=obs, agents=agents[0], batched=True, ddim_steps=10)
        for n in agents:
            t = {(s, bt): _lookup(rows, kind="infer", obs=obs, agents=n, batched=bt, ddim_steps=s) * 1e3
                 for s in (10, 16) for bt in (True, False)}
            lines.append(f"| {obs} | {n} | {t[10, True]:.0f} / {t[10, False]:.0f} ms | {t[16, True]:.0f} / {t[16, False]:.0f} ms | "
                         f"{t[10, True] / (base * 1e3):.2f}x |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
