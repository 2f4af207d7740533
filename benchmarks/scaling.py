"""Compute against N, no simulation: training step, batched inference latency and peak memory.

    .venv/bin/python benchmarks/scaling.py [--agents 2 4 8 16 32 64] [--graphs chain ring complete star]
        [--obs lowdim|image] [--methods latenttom latenttom_sl] [--repeats 3] [--case-timeout 120]
        [--recipe mlp_h16_abs_long_to_end] [--threads 1] [--out benchmarks/results/scaling_lowdim_ring_star.json]

LatentToM and LatentToM+SL with batched agents (one vmapped call for the N members), the default
small network (U-Net heads, horizon 16) or with ``--recipe`` a training recipe's network (its
``policy`` section: the protocol's is a residual-MLP head), DDIM 10; a training step at batch 8 (low-dim) or 2 (96x96 images) and a
``predict_action`` at batch 1, best of ``--repeats`` after a warm-up. Each case runs in a fresh
process under ``--case-timeout`` seconds, so its peak RSS is the case's and a case that runs too
long is recorded as such and the rest go on. ``--threads`` torch threads per case (default 1, the
trainings' setting; more lets the N members' batched matmuls share the cores). ``--out`` (default
``benchmarks/results/scaling_<obs>[_<recipe>].json``; another file keeps a later run's cases apart) is rewritten
after every case (a kill keeps what finished; a rerun with the same settings skips them) and the
``.png`` beside it plots the latency against N on log-log axes.

Targets (issue 12): with batched agents, LatentToM+SL's inference latency at N = 16 <= 2x that at
N = 2, and at N = 64 <= 8x. What grows super-linearly, by construction: a complete graph has
N(N-1)/2 edges, so LatentToM's per-edge ToM predictors are N(N-1) networks and each SL round sends
N(N-1) messages; chain, ring and star have N-1 or N edges.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import sys
import time
from pathlib import Path

from sheafpolicy.train.checkpoint import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"


def run_case(method: str, n: int, graph: str, obs: str, repeats: int, network: dict, threads: int = 1) -> dict:
    """One case, in its own process: parameters, edges, training step, inference latency, peak RSS.
    ``network``: PolicyConfig fields over the small network's (a recipe's ``policy`` section)."""
    import torch

    from sheafpolicy.evaluate.sweep import peak_rss_mb
    from sheafpolicy.graph import parse_graph
    from sheafpolicy.policy import LatentToMPolicy, PolicyConfig

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    agents = [f"arm{i}" for i in range(n)]
    shapes = {a: ({"ego/eef": (7,), "con/state": (10,)} if obs == "lowdim" else
                  {"ego/eef": (7,), "ego/wrist_rgb": (96, 96, 3), "con/camera_rgb": (96, 96, 3)}) for a in agents}
    edges = parse_graph(graph, n)[0].edges.T.tolist()
    cfg = PolicyConfig(method=method, agents=agents, edges=edges, obs_shapes=shapes, action_dims={a: 2 for a in agents},
                       **{"horizon": 16, "n_obs_steps": 2, "n_action_steps": 8, **network},
                       batched_agents=True, num_inference_steps=10)
    policy = LatentToMPolicy(cfg)

    def batch(b: int) -> dict:
        o = {a: {k: torch.randint(0, 256, (b, 2, *s), dtype=torch.uint8) if k.endswith("rgb") else torch.randn(b, 2, *s)
                 for k, s in shapes[a].items()} for a in agents}
        return {"obs": o, "action": {a: torch.randn(b, cfg.horizon, 2) for a in agents}}

    def best(fn) -> float:
        fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    train_batch = batch(8 if obs == "lowdim" else 2)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

    def step():
        loss = policy.compute_loss(train_batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    policy.train()
    train_s = best(step)
    policy.eval()
    infer_obs = batch(1)["obs"]
    infer_s = best(lambda: policy.predict_action(infer_obs))
    return {"edges": len(edges), "parameters": sum(p.numel() for p in policy.parameters()),
            "train_step_ms": 1e3 * train_s, "infer_ms": 1e3 * infer_s,
            "peak_rss_mb": peak_rss_mb()}


def _plot(payload: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    lines: dict[tuple, list] = {}
    for c in payload["cases"]:
        if "infer_ms" in c:
            lines.setdefault((c["method"], c["graph"]), []).append((c["agents"], c["infer_ms"]))
    for (method, graph), pts in sorted(lines.items()):
        ax.plot(*zip(*sorted(pts)), marker="o", label=f"{method} {graph}")
    ns = sorted({c["agents"] for c in payload["cases"]})
    if ns:
        base = min((c["infer_ms"] for c in payload["cases"] if c.get("agents") == ns[0] and "infer_ms" in c), default=None)
        if base:
            ax.plot(ns, [base * n / ns[0] for n in ns], "k:", label="linear in N")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("agents N")
    ax.set_ylabel("predict_action, batch 1 (ms)")
    threads = payload["settings"].get("threads", 1)
    ax.set_title(f"inference latency against N ({payload['obs']}, {payload['settings'].get('recipe', 'small network')}, "
                 f"{threads} thread{'s' if threads > 1 else ''})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8, 16, 32, 64])
    parser.add_argument("--graphs", nargs="+", default=["chain", "ring", "complete", "star"])
    parser.add_argument("--methods", nargs="+", default=["latenttom", "latenttom_sl"])
    parser.add_argument("--obs", default="lowdim", choices=("lowdim", "image"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--case-timeout", type=float, default=120.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per case (default 1)")
    parser.add_argument("--recipe", default=None, help="time this training recipe's network (default: the small U-Net one)")
    parser.add_argument("--out", type=Path, default=None,
                        help="results file (default: benchmarks/results/scaling_<obs>[_<recipe>].json); the plot beside it")
    args = parser.parse_args(argv)
    if not 1 <= args.threads <= (os.cpu_count() or 1):
        parser.error(f"--threads must be between 1 and the {os.cpu_count()} cores, got {args.threads}")
    network = {}
    if args.recipe is not None:
        from sheafpolicy.train.recipes import get_recipe

        network = dict(get_recipe(args.recipe).train.get("policy", {}))
    out = args.out or RESULTS / f"scaling_{args.obs}{'_' + args.recipe if args.recipe else ''}.json"
    settings = {"obs": args.obs, "repeats": args.repeats, "case_timeout_s": args.case_timeout,
                **({"threads": args.threads} if args.threads != 1 else {}),
                **({"recipe": args.recipe, "network": network} if args.recipe else {})}
    payload = json.loads(out.read_text()) if out.is_file() else {}
    if payload.get("settings") != settings:
        payload = {"settings": settings, "obs": args.obs, "cases": []}
    payload["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, {args.threads} torch thread(s), no GPU"
    payload["command"] = "benchmarks/scaling.py " + " ".join(sys.argv[1:] if argv is None else argv)
    done = {(c["method"], c["agents"], c["graph"]) for c in payload["cases"]}
    context = multiprocessing.get_context("spawn")
    for n in args.agents:
        for graph in args.graphs:
            for method in args.methods:
                if (method, n, graph) in done:
                    continue
                # the machine's 1-minute load as the case starts: other jobs on the cores slow it
                case = {"method": method, "agents": n, "graph": graph, "load_1min": round(os.getloadavg()[0], 2)}
                pool = context.Pool(1)
                try:
                    case.update(pool.apply_async(run_case, (method, n, graph, args.obs, args.repeats, network, args.threads))
                                .get(args.case_timeout))
                except multiprocessing.TimeoutError:
                    case["timeout_s"] = args.case_timeout
                except ValueError as exc:  # a graph the family does not define at this N
                    case["error"] = str(exc)
                finally:
                    pool.terminate()
                    pool.join()
                payload["cases"].append(case)
                atomic_write_text(out, json.dumps(payload, indent=1))
                print(json.dumps(case), flush=True)
    _plot(payload, out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
