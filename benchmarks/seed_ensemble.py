"""Several seeds of one method in one process as one vmapped ensemble: does it pay on 2 cores?

Issue 10 lands such an ensemble only if it trains at >= 1.5x the samples/s of separate processes
on the 2 cores. This measures it before anything is built into the trainer: the demo's NDDP
network (two ``[32, 64]`` U-Nets, horizon 8, low-dim pusht2 shapes), batch 32 per seed, one
training step = ``compute_loss`` + backward + AdamW. The ensemble stacks S copies of the policy's
parameters and runs ``vmap(functional_call(policy.compute_loss))`` over them (nested in the
agents' own vmap), one AdamW over the stacked tensors. Layouts, each timed as the wall time of
its processes running together, alternating ``--rounds`` times:

* ``separate``: 2 processes x 1 seed, 1 thread each (the baseline);
* ``ensemble S=4, 1 process x 2 threads``;
* ``ensemble S=2 x 2 processes, 1 thread each``.

    nice -n 10 .venv/bin/python benchmarks/seed_ensemble.py [--steps 20] [--rounds 2]

Writes ``benchmarks/results/seed_ensemble.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from sheafpolicy.train.checkpoint import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "seed_ensemble.json"
LAYOUTS = {  # name -> (processes, seeds per process, threads per process)
    "separate (2 processes x 1 seed)": (2, 1, 1),
    "ensemble (1 process x 4 seeds, 2 threads)": (1, 4, 2),
    "ensemble (2 processes x 2 seeds)": (2, 2, 1),
}


def worker(seeds: int, steps: int, threads: int) -> None:
    """Train ``seeds`` seeds for ``steps`` steps after 2 warm-up steps and a go on stdin; print the seconds."""
    from torch.func import functional_call, stack_module_state, vmap

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from reference_latency import SHAPES, our_policy

    torch.set_num_threads(threads)
    policies = []
    for s in range(seeds):
        torch.manual_seed(s)
        policies.append(our_policy("nddp", "unet").train())
    batch = {"obs": {a: {k: torch.randn(seeds, 32, 2, *sh) for k, sh in SHAPES[a].items()} for a in SHAPES},
             "action": {a: torch.randn(seeds, 32, 8, 2) for a in SHAPES}}
    if seeds == 1:
        policy = policies[0]
        one = {"obs": {a: {k: v[0] for k, v in o.items()} for a, o in batch["obs"].items()}, "action": {a: v[0] for a, v in batch["action"].items()}}
        optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)

        def step():
            loss = policy.compute_loss(one)["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    else:
        wrappers = [_Loss(p) for p in policies]
        params, buffers = stack_module_state(wrappers)
        params = {k: torch.nn.Parameter(v.detach().clone()) for k, v in params.items()}
        template = wrappers[0]
        optimizer = torch.optim.AdamW(params.values(), lr=1e-4)
        losses = vmap(lambda p, b, x: functional_call(template, (p, b), (x,)), randomness="different")

        def step():
            loss = losses(params, buffers, batch).sum()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    for _ in range(2):
        step()
    print("ready", flush=True)
    sys.stdin.readline()  # all processes of a layout start timing together
    start = time.perf_counter()
    for _ in range(steps):
        step()
    print(time.perf_counter() - start, flush=True)


class _Loss(torch.nn.Module):
    """``policy.compute_loss(batch)["loss"]`` as a module's forward, for ``functional_call``."""

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, batch):
        return self.policy.compute_loss(batch)["loss"]


def run_layout(processes: int, seeds: int, threads: int, steps: int) -> float:
    """Samples/s of the layout: its processes set up and warm up, then time ``steps`` steps
    together; the slowest one's time counts (start-up excluded)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", str(seeds), str(steps), str(threads)], env=env,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(processes)]
    for p in procs:
        if p.stdout.readline().strip() != "ready":
            raise RuntimeError("a worker failed during set-up")
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    seconds = []
    for p in procs:
        out, _ = p.communicate()
        if p.returncode:
            raise RuntimeError(f"worker failed with status {p.returncode}")
        seconds.append(float(out.strip().splitlines()[-1]))
    return processes * seeds * steps * 32 / max(seconds)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "--worker":
        worker(int(argv[1]), int(argv[2]), int(argv[3]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    rates = {name: [] for name in LAYOUTS}
    for r in range(args.rounds):
        for name, layout in LAYOUTS.items():
            rates[name].append(run_layout(*layout, args.steps))
            print(f"round {r}: {name}: {rates[name][-1]:.0f} samples/s")
    base = statistics.median(rates["separate (2 processes x 1 seed)"])
    summary = {name: {"samples_per_s": r, "median": statistics.median(r), "vs_separate": statistics.median(r) / base}
               for name, r in rates.items()}
    for name, s in summary.items():
        print(f"{name}: median {s['median']:.0f} samples/s, {s['vs_separate']:.2f}x separate processes")
    payload = {"machine": {"description": f"{os.cpu_count()}-core CPU, no GPU (shared with other jobs)",
                           "platform": platform.platform(), "torch": torch.__version__},
               "command": "benchmarks/seed_ensemble.py " + " ".join(argv), "steps": args.steps, "layouts": summary}
    atomic_write_text(RESULTS, json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
