"""Success against training steps, per task, method and recipe: which recipe learns, and where each
method's curve flattens. Writes ``benchmarks/results/learning_curve.json`` (a list of records
``{"task", "variant", "method", "recipe", "n_action_steps", "seed", "step", "success", "episodes", "ci95",
"train_cpu_s"}``, plus ``"overrides"`` for an ablation; a record without ``seed`` is seed 0) after every evaluation, ``docs/images/learning_curve_<task>.png`` and the task's table in
docs/training.md (between its ``learning-curve:<task>`` markers; ``--report`` only redraws both).

    MUJOCO_GL=egl .venv/bin/python benchmarks/learning_curve.py --task pusht2 --methods cdp nddp \\
        --recipes mlp_h16 [--seeds 0 1 2] [--episodes 50] [--points 4] [--n-action-steps K] [--root runs/learning_curve] \
        [--set policy.tom_weight=0 ...]

Recipes are :data:`sheafpolicy.train.recipes.RECIPES` (demonstrations, task options, steps and
TrainConfig overrides). Each (task, method, recipe, training seed) is one training with a checkpoint
at every ``steps / points``, evaluated in every variant of the task; ``latenttom_sl`` trains nothing of
its own: it is the ``latenttom`` run evaluated with sheaf-Laplacian consensus at inference (the two
methods train identically); each checkpoint is evaluated on ``--episodes`` unseen starts (seeds
555000..), executing ``--n-action-steps`` actions per plan (default: the recipe's; training does
not depend on it, so one training serves every value). ``--set key=value`` trains an ablation: the
recipe with those config overrides on top, in a run of its own, its records carrying them as
``overrides`` and its curves labelled ``method [key=value]``. Everything is resumable: the datasets, the runs (their checkpoints) and the records.
Training runs on one torch thread, so ``train_cpu_s`` is the CPU time of one core.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
from collections.abc import Sequence
from pathlib import Path

from sheafpolicy.envs.pusht2 import ASYMMETRIC_FRICTION
from sheafpolicy.train.checkpoint import update_json

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "learning_curve.json"
DOC = ROOT / "docs" / "training.md"
#: a curve has flattened when success at 75% and at 100% of the steps differ by at most this
FLAT = 0.05
EVAL_SEED = 555000
#: evaluation conditions per task variant: name -> (dataset options, evaluation env overrides)
VARIANTS = {
    "pusht2": {"nominal": ({}, {}), "asymmetric": ({}, dict(ASYMMETRIC_FRICTION))},
    "transport_n": {"n4": ({"n_arms": 4}, {})},
    "pour2": {"nominal": ({}, {})},
}


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def load_records(path: Path = RESULTS) -> list[dict]:
    return json.loads(path.read_text()) if path.exists() else []


def add_record(record: dict, path: Path = RESULTS) -> list[dict]:
    """Append ``record`` to the records file ``path`` under its lock (several runs of this script may
    share it), atomically; returns every record."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return update_json(path, lambda records: [*records, record], empty=[])


def dataset(root: Path, task: str, options: dict, demos: int, action_noise: float, workers: int) -> Path:
    from sheafpolicy.data.collect import collect

    noise = [f"noise-{action_noise}"] if action_noise else []
    name = "_".join([task, *(f"{k}-{v}" for k, v in sorted(options.items())), *noise, f"{demos}demos"])
    path = root / "data" / f"{name}.zarr"
    if not (path / "zarr.json").exists() or _episodes(path) < demos:
        collect(task, demos, path, workers=workers, options=options, resume=path.exists(), progress=True,
                action_noise=action_noise)
    return path


def _episodes(path: Path) -> int:
    from sheafpolicy.data import ReplayBuffer

    return ReplayBuffer.open(path).n_episodes


def run_dir(root: Path, task: str, recipe_name: str, method: str, seed: int, overrides: Sequence[str] = ()) -> Path:
    """Where :func:`train` keeps the run of ``method`` (trained as, so ``latenttom`` for
    ``latenttom_sl``), ``seed`` and the ablation's config ``overrides``."""
    name = method if seed == 0 else f"{method}_seed{seed}"
    return root / "runs" / task / recipe_name / "+".join([name, *overrides])


def train(root: Path, task: str, method: str, recipe_name: str, recipe, data: Path, points: int,
          seed: int, overrides: Sequence[str] = ()) -> tuple[Path, float]:
    """Train (or resume) one run with a checkpoint every ``steps / points``; returns its directory
    (:func:`run_dir`) and CPU seconds."""
    from sheafpolicy.train.cli import train_run
    from sheafpolicy.train.checkpoint import list_checkpoints
    from sheafpolicy.train.config import load_config

    steps = recipe.steps
    run = run_dir(root, task, recipe_name, method, seed, overrides)
    every = steps // points
    config = load_config(None, list(overrides),
                         base=dict(task=task, method=method, data=str(data), steps=steps, seed=seed,
                                   checkpoint_every=every, keep_checkpoints=points + 1, progress=True,
                                   **recipe.train))
    cpu_file = run / "train_cpu_s.json"
    spent = json.loads(cpu_file.read_text())["seconds"] if cpu_file.exists() else 0.0
    done = [s for s, _ in list_checkpoints(run)] if run.exists() else []
    if not done or done[-1] < steps:
        start = cpu_seconds()
        train_run(config, run, resume=(run / "config.json").exists())
        spent += cpu_seconds() - start
        cpu_file.write_text(json.dumps({"seconds": spent}))
    return run, spent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=sorted(VARIANTS))
    ap.add_argument("--methods", nargs="+", default=["cdp", "nddp"])
    ap.add_argument("--recipes", nargs="+", default=[])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds (default 0)")
    ap.add_argument("--report", action="store_true", help="only redraw the figure and the table from the records")
    ap.add_argument("--variants", nargs="*", help="evaluation conditions (default: all of the task's)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--points", type=int, default=4, help="checkpoints per run (at k / points of the steps)")
    ap.add_argument("--root", type=Path, default=ROOT / "runs" / "learning_curve")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--n-action-steps", type=int, default=None, help="actions executed per plan (default: the recipe's)")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="an ablation: train config overrides on top of the recipe, e.g. policy.tom_weight=0")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from sheafpolicy.envs.properties import wilson_interval
    from sheafpolicy.evaluate.evaluator import evaluate_checkpoint
    from sheafpolicy.train.checkpoint import list_checkpoints
    from sheafpolicy.train.config import load_config
    from sheafpolicy.train.recipes import get_recipe

    torch.set_num_threads(1)
    if not args.recipes and not args.report:
        sys.exit("give --recipes (or --report)")
    ablation = sorted(args.overrides)
    try:
        recipes = {} if args.report else {name: get_recipe(name) for name in args.recipes}
        load_config(None, ablation)  # a bad --set, before any collection or training
    except ValueError as exc:
        sys.exit(str(exc))
    for recipe_name, recipe in recipes.items():
        data_options = {**recipe.env, **VARIANTS[args.task][next(iter(VARIANTS[args.task]))][0]}
        data = dataset(args.root, args.task, data_options, recipe.demos, recipe.action_noise, args.workers)
        for seed, method in ((seed, method) for seed in args.seeds for method in args.methods):
            trained = "latenttom" if method == "latenttom_sl" else method
            run, cpu = train(args.root, args.task, trained, recipe_name, recipe, data, args.points, seed, ablation)
            for variant in args.variants or VARIANTS[args.task]:
                env_overrides = {**recipe.eval_env, **VARIANTS[args.task][variant][1]}
                for step, ckpt in list_checkpoints(run):
                    executed = args.n_action_steps or recipe.train["policy"]["n_action_steps"]
                    key = dict(task=args.task, variant=variant, method=method, recipe=recipe_name,
                               n_action_steps=executed, seed=seed, step=step,
                               **({"overrides": ablation} if ablation else {}))
                    if any(_record_key(r) == key and r["episodes"] == args.episodes for r in load_records()):
                        continue
                    rows = evaluate_checkpoint(ckpt, args.episodes, workers=args.workers, progress=False,
                                               env_overrides=env_overrides, seed=EVAL_SEED, n_action_steps=executed,
                                               consensus_at_inference=method == "latenttom_sl")
                    wins = sum(bool(r["success"]) for r in rows)
                    add_record({**key, "success": wins / len(rows), "episodes": len(rows),
                                "ci95": list(wilson_interval(wins, len(rows))),
                                "train_cpu_s": cpu * step / recipe.steps})
                    print(f"{args.task}/{variant} {_label(key)} {recipe_name} seed {seed} act {executed} step {step}: "
                          f"{wins}/{len(rows)}",
                          flush=True)
    plot(load_records(), args.task)
    write_table(load_records(), args.task)


def _record_key(r: dict) -> dict:
    """What identifies the evaluation ``r`` records (a record without ``seed`` is seed 0's)."""
    keys = ("task", "variant", "method", "recipe", "n_action_steps", "step", "overrides")
    return {**{k: r[k] for k in keys if k in r}, "seed": r.get("seed", 0)}


def _label(r: dict) -> str:
    """``method``, or ``method [key=value, ...]`` for an ablation."""
    return r["method"] + (f" [{', '.join(r['overrides'])}]" if r.get("overrides") else "")


def _curve_key(r: dict) -> tuple:
    return r["variant"], _label(r), r["recipe"], r["n_action_steps"], r.get("seed", 0)


def _curves(records: list[dict], task: str) -> dict[tuple, list[dict]]:
    """``(variant, method, recipe, n_action_steps, seed) -> records by step`` for ``task``."""
    curves: dict[tuple, list[dict]] = {}
    for r in records:
        if r["task"] == task:
            curves.setdefault(_curve_key(r), []).append(r)
    return {k: sorted(v, key=lambda r: r["step"]) for k, v in sorted(curves.items())}


def table(records: list[dict], task: str) -> str:
    """One row per curve: success (k/n, 95% interval) at each checkpoint, whether it has flattened
    (75% and 100% of the steps within ``FLAT``), and the training CPU minutes of the whole run."""
    lines = ["| variant | method | recipe | actions per plan | seed | success at each checkpoint (steps: k/n [95% interval]) "
             "| flattened (75% vs 100%) | train CPU min |", "|---|---|---|---|---|---|---|---|"]
    for (variant, method, recipe, executed, seed), curve in _curves(records, task).items():
        cells = ", ".join(f"{r['step'] // 1000}k: {round(r['success'] * r['episodes'])}/{r['episodes']} "
                          f"[{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]" for r in curve)
        last = curve[-1]
        at_75 = [r for r in curve if r["step"] * 4 == last["step"] * 3]
        flat = "-" if not at_75 else ("yes" if abs(at_75[0]["success"] - last["success"]) <= FLAT else "**no**") + (
            f" ({100 * at_75[0]['success']:.0f}% vs {100 * last['success']:.0f}%)" if at_75 else "")
        lines.append(f"| {variant} | {method} | {recipe} | {executed} | {seed} | {cells} | {flat} | {last['train_cpu_s'] / 60:.1f} |")
    return "\n".join(lines)


def write_table(records: list[dict], task: str) -> None:
    """Replace the block between docs/training.md's ``learning-curve:<task>`` markers with :func:`table`."""
    start, end = f"<!-- learning-curve:{task}:start -->", f"<!-- learning-curve:{task}:end -->"
    doc = DOC.read_text()
    if start in doc and end in doc:
        head, rest = doc.split(start, 1)
        DOC.write_text(head + start + "\n" + table(records, task) + "\n" + end + rest.split(end, 1)[1])


def plot(records: list[dict], task: str) -> None:
    """Success (with 95% intervals) against steps: one panel per (variant, method), a line per
    (recipe, actions per plan, seed); a recipe keeps its colour in every panel, the seed sets the
    line style and the actions per plan the marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = _curves(records, task)
    panels = sorted({key[:2] for key in curves})
    if not panels:
        return
    recipes = sorted({key[2] for key in curves})
    colours = {recipe: plt.get_cmap("tab20")(i % 20) for i, recipe in enumerate(recipes)}
    executed_values = sorted({key[3] for key in curves})
    markers = {k: "osD^v"[i % 5] for i, k in enumerate(executed_values)}
    ncols = min(2, len(panels))
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(9.5 * ncols, 3.4 * nrows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (variant, method) in zip(axes.flat, panels):
        for (v, m, recipe, executed, seed), curve in curves.items():
            if (v, m) != (variant, method):
                continue
            steps, rate, lo, hi = zip(*((r["step"], r["success"], *r["ci95"]) for r in curve))
            ax.plot(steps, rate, marker=markers[executed], linestyle=("-", "--", ":", "-.")[seed % 4],
                    color=colours[recipe], label=f"{recipe} / act {executed}" + (f" / seed {seed}" if seed else ""))
            ax.fill_between(steps, lo, hi, color=colours[recipe], alpha=0.08)
        ax.set(title=f"{task} ({variant}): {method}", xlabel="training steps", ylabel="success", ylim=(0, 1))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.tight_layout()
    out = ROOT / "docs" / "images" / f"learning_curve_{task}.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
