"""Success against fault severity for the runs of ``benchmarks/learning_curve.py`` at one recipe.

    MUJOCO_GL=egl .venv/bin/python benchmarks/robustness_at_recipe.py --task transport_n \\
        --recipe mlp_h16_abs_long_to_end --methods cdp nddp latenttom latenttom_sl --seeds 0 1 2 [--episodes 50]

Each (method, seed) is the learning-curve run of that recipe (this script trains nothing: train it
with ``learning_curve.py`` first), at its last checkpoint, in the task's first variant (pusht2
nominal, transport_n N = 4). It plays the ``--episodes`` starts of its learning-curve record
(seeds 555000..) under every fault of ``sheafpolicy reproduce --robustness``
(:data:`sheafpolicy.evaluate.reproduce.SWEEPS` on arm0: freeze 2-40 steps, observation delay,
message drop where messages are exchanged, consensus noise). Severity 0 is that learning-curve
record: the same checkpoint on the same starts without a fault.

Writes a record ``{"task", "recipe", "method", "seed", "step", "faults", "episodes", "sweep",
"severity", "success", "ci95"}`` to ``benchmarks/results/robustness_<task>.json`` after every
evaluation (a rerun skips the ones there), then the table pooled over seeds into
docs/robustness.md (between its ``robustness:<task>`` markers) and one figure per fault,
``docs/images/robustness_<task>_<fault>.png``; ``--report`` only redraws those.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from learning_curve import EVAL_SEED, ROOT, VARIANTS, add_record, load_records, run_dir

DOC = ROOT / "docs" / "robustness.md"


def results_path(task: str) -> Path:
    return ROOT / "benchmarks" / "results" / f"robustness_{task}.json"


def pooled(records: list[dict]) -> tuple[int, int]:
    """Successes and episodes over ``records`` (one per seed)."""
    return sum(round(r["success"] * r["episodes"]) for r in records), sum(r["episodes"] for r in records)


def curves(task: str, recipe: str) -> dict[str, dict[str, list[tuple[float, int, int, int]]]]:
    """``{fault: {method: [(severity, successes, episodes, seeds), ...]}}`` pooled over the seeds
    that have both the fault records and the fault-free learning-curve record (severity 0)."""
    from sheafpolicy.train.recipes import get_recipe

    executed = get_recipe(recipe).train["policy"]["n_action_steps"]
    variant = next(iter(VARIANTS[task]))
    faulted = [r for r in load_records(results_path(task)) if r["recipe"] == recipe]
    nominal = {(r["method"], r.get("seed", 0), r["step"], r["episodes"]): r for r in load_records()
               if r["task"] == task and r["variant"] == variant and r["recipe"] == recipe
               and r["n_action_steps"] == executed}
    out: dict[str, dict[str, list]] = {}
    for sweep in dict.fromkeys(r["sweep"] for r in faulted):
        for method in dict.fromkeys(r["method"] for r in faulted if r["sweep"] == sweep):
            mine = [r for r in faulted if r["sweep"] == sweep and r["method"] == method]
            runs = {(r["seed"], r["step"], r["episodes"]) for r in mine}
            base = [nominal[(method, *run)] for run in sorted(runs) if (method, *run) in nominal]
            points = [(0.0, *pooled(base), len(base))]
            for severity in sorted({r["severity"] for r in mine}):
                at = [r for r in mine if r["severity"] == severity]
                points.append((float(severity), *pooled(at), len(at)))
            out.setdefault(sweep, {})[method] = points
    return out


def report(task: str, recipe: str) -> None:
    """The pooled table into docs/robustness.md and one figure per fault."""
    from sheafpolicy.envs.properties import wilson_interval
    from sheafpolicy.evaluate.plots import plot_success_vs_severity
    from sheafpolicy.evaluate.reproduce import SWEEPS

    lines = []
    for sweep, by_method in curves(task, recipe).items():
        xlabel = SWEEPS[sweep][0]
        severities = sorted({p[0] for points in by_method.values() for p in points})
        lines += [f"**{sweep}** ({xlabel}; successes / episodes over the seeds [95% interval])", "",
                  "| method | seeds | " + " | ".join(f"{s:g}" for s in severities) + " |",
                  "|---|---|" + "---|" * len(severities)]
        for method, points in by_method.items():
            cells = {p[0]: p for p in points}
            row = []
            for s in severities:
                if s not in cells or not cells[s][2]:
                    row.append("-")
                    continue
                _, wins, n, _ = cells[s]
                lo, hi = wilson_interval(wins, n)
                row.append(f"{wins}/{n} [{100 * lo:.0f}, {100 * hi:.0f}]")
            lines.append(f"| {method} | {max(p[3] for p in points)} | " + " | ".join(row) + " |")
        lines.append("")
        plot_success_vs_severity({m: [(p[0], p[1] / p[2]) for p in points if p[2]] for m, points in by_method.items()},
                                 xlabel, ROOT / "docs" / "images" / f"robustness_{task}_{sweep}.png",
                                 title=f"{task}, recipe {recipe}: {sweep}")
    start, end = f"<!-- robustness:{task}:start -->", f"<!-- robustness:{task}:end -->"
    doc = DOC.read_text()
    if start in doc and end in doc:
        head, rest = doc.split(start, 1)
        DOC.write_text(head + start + "\n" + "\n".join(lines) + end + rest.split(end, 1)[1])
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=sorted(VARIANTS))
    ap.add_argument("--recipe", required=True)
    ap.add_argument("--methods", nargs="+", default=["cdp", "nddp", "latenttom", "latenttom_sl"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--root", type=Path, default=ROOT / "runs" / "learning_curve")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--report", action="store_true", help="only redraw the table and the figures from the records")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from sheafpolicy.envs.properties import wilson_interval
    from sheafpolicy.evaluate.evaluator import evaluate_checkpoint
    from sheafpolicy.evaluate.reproduce import ROBUSTNESS_METHODS, sweeps_for
    from sheafpolicy.train.checkpoint import list_checkpoints
    from sheafpolicy.train.recipes import get_recipe

    torch.set_num_threads(1)
    try:
        recipe = get_recipe(args.recipe)
    except ValueError as exc:
        sys.exit(str(exc))
    unknown = sorted(set(args.methods) - set(ROBUSTNESS_METHODS))
    if unknown:
        sys.exit(f"no fault sweeps for {unknown}: methods are {list(ROBUSTNESS_METHODS)}")
    variant = next(iter(VARIANTS[args.task]))
    overrides = {**recipe.eval_env, **VARIANTS[args.task][variant][1]}
    executed = recipe.train["policy"]["n_action_steps"]
    out = results_path(args.task)
    for seed in [] if args.report else args.seeds:
        for method in args.methods:
            run = run_dir(args.root, args.task, args.recipe, "latenttom" if method == "latenttom_sl" else method, seed)
            checkpoints = list_checkpoints(run) if run.exists() else []
            if not checkpoints:
                sys.exit(f"no checkpoint in {run}: train it first (benchmarks/learning_curve.py --task {args.task} "
                         f"--recipes {args.recipe} --methods {method} --seeds {seed})")
            step, checkpoint = checkpoints[-1]
            for sweep, (_, points) in sweeps_for(method).items():
                for severity, spec in points:
                    key = dict(task=args.task, recipe=args.recipe, method=method, seed=seed, step=step, faults=spec,
                               episodes=args.episodes)
                    if any(all(r.get(k) == v for k, v in key.items()) for r in load_records(out)):
                        continue
                    rows = evaluate_checkpoint(checkpoint, args.episodes, workers=args.workers, progress=False,
                                               env_overrides=overrides, seed=EVAL_SEED, n_action_steps=executed,
                                               consensus_at_inference=method == "latenttom_sl", faults_spec=spec)
                    wins = sum(bool(r["success"]) for r in rows)
                    add_record({**key, "sweep": sweep, "severity": severity, "success": wins / len(rows),
                                "ci95": list(wilson_interval(wins, len(rows)))}, out)
                    print(f"{args.task} {method} seed {seed} {spec}: {wins}/{len(rows)}", flush=True)
    report(args.task, args.recipe)


if __name__ == "__main__":
    main()
