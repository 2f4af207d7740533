"""Does ``torch.compile`` pay on this CPU? Compile time against the time it saves.

Two cases, each eager and compiled in one process (one torch thread), the demo's NDDP network
(two ``[32, 64]`` U-Nets, horizon 8, low-dim pusht2 shapes):

* training: one step (``compute_loss`` + backward + AdamW) at batch 32, ``torch.compile`` of
  ``compute_loss``;
* inference: ``predict_action`` at batch 1 (DDIM 10), each agent's head compiled
  (``torch.compile`` of the standalone member modules that inference runs).

For each: the first compiled call (compile time included), the steady-state median of both, and the
break-even count ``compile_s / (eager - compiled)`` of steps or calls after which compiling pays.
Writes ``benchmarks/results/compile_speed.json``::

    nice -n 10 .venv/bin/python benchmarks/compile_speed.py [training] [inference]   # 5-20 min, mostly compiling
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_latency import SHAPES, our_policy  # noqa: E402

from sheafpolicy.train.checkpoint import atomic_write_text  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "compile_speed.json"


def batch(b: int) -> dict:
    return {"obs": {a: {k: torch.randn(b, 2, *s) for k, s in SHAPES[a].items()} for a in SHAPES},
            "action": {a: torch.randn(b, 8, 2) for a in SHAPES}}


def measure(fn, repeats: int) -> dict:
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"first_s": first, "median_s": statistics.median(times)}


def training(repeats: int) -> dict:
    out = {}
    for mode in ("eager", "compiled"):
        torch.manual_seed(0)
        policy = our_policy("nddp", "unet").train()
        loss_fn = torch.compile(policy.compute_loss) if mode == "compiled" else policy.compute_loss
        optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
        data = batch(32)

        def step():
            loss = loss_fn(data)["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        out[mode] = measure(step, repeats)
    return out


def inference(repeats: int) -> dict:
    """Eager and compiled policies called alternately (load from other jobs hits both alike)."""
    obs = batch(1)["obs"]
    policies = {}
    for mode in ("eager", "compiled"):
        torch.manual_seed(0)
        policies[mode] = our_policy("nddp", "unet")
        with torch.no_grad():
            policies[mode].predict_action(obs)  # builds the standalone member copies
    for group in policies["compiled"].heads.groups:
        group._cache = [torch.compile(m) for m in group._cache]
    start = time.perf_counter()
    policies["compiled"].predict_action(obs)
    first = time.perf_counter() - start
    times = {mode: [] for mode in policies}
    for _ in range(repeats):
        for mode, policy in policies.items():
            start = time.perf_counter()
            policy.predict_action(obs)
            times[mode].append(time.perf_counter() - start)
    return {"eager": {"median_s": statistics.median(times["eager"])},
            "compiled": {"first_s": first, "median_s": statistics.median(times["compiled"])}}


def main(argv: list[str] | None = None) -> int:
    parts = set(argv if argv is not None else sys.argv[1:]) or {"training", "inference"}
    # a fresh inductor cache, so that the first call counts the whole compile
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="inductor_")
    torch.set_num_threads(1)
    results = {}
    if "training" in parts:
        results["training step (batch 32)"] = training(30)
    if "inference" in parts:
        results["predict_action (batch 1)"] = inference(30)
    for name, r in results.items():
        saved = r["eager"]["median_s"] - r["compiled"]["median_s"]
        compile_s = r["compiled"]["first_s"] - r["compiled"]["median_s"]
        r["speedup"] = r["eager"]["median_s"] / r["compiled"]["median_s"]
        r["compile_s"] = compile_s
        r["break_even_calls"] = compile_s / saved if saved > 0 else None
        print(f"{name}: eager {1e3 * r['eager']['median_s']:.1f} ms, compiled {1e3 * r['compiled']['median_s']:.1f} ms "
              f"({r['speedup']:.2f}x), compile {compile_s:.0f} s, pays after "
              + (f"{r['break_even_calls']:.0f} calls" if r["break_even_calls"] else "never"))
    payload = {"machine": {"description": f"{os.cpu_count()}-core CPU, no GPU (shared with other jobs)",
                           "platform": platform.platform(), "torch": torch.__version__, "threads": 1},
               "command": "benchmarks/compile_speed.py " + " ".join(sorted(parts))}
    previous = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    payload = {**previous, **payload, **results}  # a run of one part keeps the other's numbers
    atomic_write_text(RESULTS, json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
