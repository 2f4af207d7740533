"""One short device check (< 8 min on one GPU): what the CUDA path costs and gains, measured.

    .venv/bin/python benchmarks/gpu_check.py                      # on a machine with a GPU (device auto)
    .venv/bin/python benchmarks/gpu_check.py --device cpu --presets small --budget-s 3000 \\
        --out benchmarks/results/precision_cpu.json               # the same cases on the CPU

Cases, in this order, each written to ``--out`` as soon as it is measured (a case that would start
after ``--budget-s`` is recorded as skipped, one that fails as its error):

1. inference latency per control step (``predict_action``, batch 1, 2 agents, state observations,
   LatentToM+SL, DDIM 10) for each preset at fp32 and bf16;
2. training samples/s (one AdamW step on a batch of ``--batch``, LatentToM) for each preset at
   fp32 and bf16, eager;
3. the default budget of ``reproduce --task pusht2``: every method trained ``--budget-steps``
   steps with the default config (``small``, batch 32) by the real trainer on a collected pusht2
   store, and evaluated on ``--budget-episodes`` episodes; extrapolated to the protocol's
   15 runs x 20000 steps and 15 x 100 episodes;
4. training samples/s with ``torch.compile`` of the per-agent stacks, fp32 and bf16 (the
   compilation is timed on its own: ``first_s``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from policy_speed import infer_fn, machine_facts, make_batch, prepared_policy, timed, train_step_fn  # noqa: E402

from sheafpolicy.policy import PolicyConfig  # noqa: E402
from sheafpolicy.train.device import resolve_device  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "gpu_check.json"
#: the protocol's default budget (sheafpolicy reproduce's defaults on pusht2)
PROTOCOL = {"runs": 15, "steps": 20000, "episodes_per_run": 100, "demonstrations": 200}


def preset_config(preset: str, method: str, ddim_steps: int = 10) -> PolicyConfig:
    """Two agents on one edge with pusht2-sized state observations, at a size preset."""
    agents = ["arm0", "arm1"]
    return PolicyConfig.from_preset(
        preset, method=method, agents=agents, edges=[[0, 1]],
        obs_shapes={a: {"ego/eef": (7,), "con/state": (10,)} for a in agents}, action_dims={a: 2 for a in agents},
        horizon=16, n_obs_steps=2, n_action_steps=8, num_inference_steps=ddim_steps,
    )


class Check:
    """Runs the cases under one time budget and keeps the results file current."""

    def __init__(self, args: argparse.Namespace, device: torch.device):
        self.args, self.device = args, device
        self.deadline = time.monotonic() + args.budget_s
        self.payload = {"machine": machine_facts(device), "command": "benchmarks/gpu_check.py " + " ".join(sys.argv[1:]),
                        "budget_s": args.budget_s, "cases": []}

    def case(self, name: str, measure: Callable[[], dict], **key) -> None:
        row = {"case": name, **key}
        if time.monotonic() > self.deadline:
            row["skipped"] = f"out of the {self.args.budget_s:.0f} s budget"
        else:
            started = time.perf_counter()
            try:
                row.update(measure())
            except Exception as exc:  # noqa: BLE001 -- one failed case (out of memory, compile error) is a result too
                row["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
                traceback.print_exc()
            row["wall_s"] = round(time.perf_counter() - started, 1)
            if self.device.type == "cuda":
                row["peak_gib"] = round(torch.cuda.max_memory_allocated(self.device) / 2**30, 2)
                torch.cuda.reset_peak_memory_stats(self.device)
                torch.cuda.empty_cache()
        print(json.dumps(row), flush=True)
        self.payload["cases"].append(row)
        self.save()

    def save(self) -> None:
        out = self.args.out
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=out.parent, delete=False, suffix=".tmp") as f:
            json.dump(self.payload, f, indent=1)
        os.replace(f.name, out)

    # -------------------------------------------------------------- the cases
    def inference(self, preset: str, precision: str) -> dict:
        policy = prepared_policy(preset_config(preset, "latenttom_sl"), self.device, compile=False, train=False)
        obs = make_batch(policy.cfg, 1, self.device)["obs"]
        result = timed(infer_fn(policy, obs, precision), self.args.repeats, self.device, warmup=2)
        return {**result, "ms_per_control_step": round(1e3 * result["median_s"], 2)}

    def training(self, preset: str, precision: str, compile: bool) -> dict:
        policy = prepared_policy(preset_config(preset, "latenttom"), self.device, compile=compile, train=True)
        batch = make_batch(policy.cfg, self.args.batch, self.device)
        result = timed(train_step_fn(policy, batch, precision), self.args.repeats, self.device, warmup=2)
        params = sum(p.numel() for p in policy.heads.parameters()) // policy.num_members
        return {**result, "batch": self.args.batch, "samples_per_s": round(self.args.batch / result["median_s"], 1),
                "unet_params_per_agent": params}

    def default_budget(self) -> dict:
        """The real trainer and evaluator on a collected pusht2 store, every method, then extrapolated."""
        from sheafpolicy.data.collect import collect
        from sheafpolicy.evaluate.evaluator import evaluate_checkpoint
        from sheafpolicy.evaluate.reproduce import ALL_METHODS
        from sheafpolicy.train.cli import train_run
        from sheafpolicy.train.config import TrainConfig

        work = Path(tempfile.mkdtemp(prefix="gpu_check_"))
        t = time.perf_counter()
        collect("pusht2", 20, work / "data.zarr", workers=1, options={"obs_mode": "state"})
        collect_s_per_episode = (time.perf_counter() - t) / 20
        steps, episodes, per_method = self.args.budget_steps, self.args.budget_episodes, {}
        for method in ALL_METHODS:
            config = TrainConfig(task="pusht2", method=method, data=str(work / "data.zarr"), steps=steps,
                                 checkpoint_every=steps, warmup_steps=min(500, steps), progress=False,
                                 device=str(self.device))
            t = time.perf_counter()
            train_run(config, work / method)
            train_s = time.perf_counter() - t
            t = time.perf_counter()
            evaluate_checkpoint(work / method, episodes, workers=1, progress=False, device=str(self.device))
            per_method[method] = {"s_per_step": train_s / steps, "s_per_episode": (time.perf_counter() - t) / episodes}
        mean = lambda key: sum(m[key] for m in per_method.values()) / len(per_method)  # noqa: E731
        runs_per_method = PROTOCOL["runs"] // len(ALL_METHODS)
        train_h = sum(m["s_per_step"] for m in per_method.values()) * runs_per_method * PROTOCOL["steps"] / 3600
        eval_h = mean("s_per_episode") * PROTOCOL["runs"] * PROTOCOL["episodes_per_run"] / 3600
        collect_h = collect_s_per_episode * PROTOCOL["demonstrations"] / 3600
        return {"measured_steps_per_method": steps, "measured_episodes_per_method": episodes, "per_method": per_method,
                "protocol": PROTOCOL, "extrapolated_hours": {"collect": round(collect_h, 3), "train": round(train_h, 2),
                                                             "evaluate": round(eval_h, 2),
                                                             "total": round(collect_h + train_h + eval_h, 2)}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="auto")
    parser.add_argument("--presets", nargs="+", default=["small", "paper"])
    parser.add_argument("--batch", type=int, default=64, help="training batch of the speed cases")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--budget-s", type=float, default=420.0, help="no case starts after this many seconds")
    parser.add_argument("--budget-steps", type=int, default=200, help="training steps per method in case 3")
    parser.add_argument("--budget-episodes", type=int, default=4, help="evaluation episodes per method in case 3")
    parser.add_argument("--skip-budget", action="store_true", help="leave out case 3")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    device = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    check = Check(args, device)
    for preset in args.presets:
        for precision in ("fp32", "bf16"):
            check.case("inference", lambda: check.inference(preset, precision), preset=preset, precision=precision)
    for preset in args.presets:
        for precision in ("fp32", "bf16"):
            check.case("training", lambda: check.training(preset, precision, False), preset=preset, precision=precision,
                       compile=False)
    if not args.skip_budget:
        check.case("default_budget", check.default_budget)
    for preset in args.presets:
        for precision in ("fp32", "bf16"):
            check.case("training", lambda: check.training(preset, precision, True), preset=preset, precision=precision,
                       compile=True)
    print(table(check.payload))
    return 0


def table(payload: dict) -> str:
    """Markdown: inference ms per control step and training samples/s per preset, precision, compile."""
    lines = [f"device: {payload['machine']['description']} (torch {payload['machine']['torch']})", "",
             "| case | preset | precision | compile | result | first call |", "|---|---|---|---|---|---|"]
    for row in payload["cases"]:
        if row["case"] == "default_budget":
            continue
        if "skipped" in row or "error" in row:
            result = row.get("skipped") or row["error"]
        elif row["case"] == "inference":
            result = f"{row['ms_per_control_step']:.1f} ms per control step"
        else:
            result = f"{row['samples_per_s']:.0f} samples/s (batch {row['batch']})"
        first = f"{row['first_s']:.1f} s" if row.get("first_s") is not None else "-"
        lines.append(f"| {row['case']} | {row['preset']} | {row['precision']} | {row.get('compile', False)} | {result} | {first} |")
    budget = next((r for r in payload["cases"] if r["case"] == "default_budget"), None)
    if budget and "extrapolated_hours" in budget:
        hours = budget["extrapolated_hours"]
        lines += ["", f"reproduce --task pusht2 at its default budget, extrapolated from {budget['measured_steps_per_method']} "
                      f"steps and {budget['measured_episodes_per_method']} episodes per method: {hours['total']} h "
                      f"(collect {hours['collect']} h, train {hours['train']} h, evaluate {hours['evaluate']} h)"]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
