"""``sheafpolicy reproduce --task T``: the paper's protocol in simulation, resumable per (method, seed).

For every method (CDP, NDDP, NCDDP, LatentToM, LatentToM+SL) and seed: train on the same expert
dataset with the same config (same backbone, data, steps), then evaluate on the same episode
seeds. The config is a training recipe (``--recipe``, default the task's,
:func:`~sheafpolicy.train.recipes.protocol_recipe`: its demonstrations, task options, steps and
TrainConfig overrides), then ``--config``, then ``key=value`` overrides; ``--task-option`` sets
options of the dataset's task (``n_arms=4``, ``con_view=local``), which evaluation keeps. ``pusht2`` is evaluated twice: nominal friction and the out-of-distribution asymmetric
friction (trained on nominal data, as in the paper). ``--robustness`` adds fault sweeps
(freeze length, observation delay, message drop, consensus noise) for CDP, NDDP, LatentToM and
LatentToM+SL; message drop only for the methods that exchange messages at inference
(:data:`~sheafpolicy.policy.config.MESSAGE_METHODS`). The runs train on the dataset's graph unless
the override ``graph=...`` (``complete | ring | chain | star | grid:RxC`` or an edge list) names
another over the same arms, which each run's ``config.json`` records. Layout of ``--out``::

    dataset.zarr                     the expert data (collected once)
    <method>/seed_<k>/               a run directory (train CLI layout); none for latenttom_sl, which is
                                     the latenttom run of its seed evaluated with SL at inference (the
                                     two train identically: one training serves both)
    <method>/seed_<k>/eval/<name>/   episodes.csv + summary.json per evaluation
    results.json, results.md         the table (mean +- std over seeds, success with its 95% Wilson
                                     interval over every seed's episodes) and the commands
    training_curves.png              diffusion loss per method (every seed, and their mean)
    success.png                      success per method and condition (mean +- std, seeds as dots)
    consensus_pca_<method>.png       seed 0's consensus embeddings over one episode, before/after SL
    robustness_<fault>.png           success against fault severity (with ``--robustness``)
    videos/<method>/episode_000.mp4  one rollout of seed 0 (LatentToM+SL if trained), and a frame strip (.png)

A finished training (checkpoint at the last step) or evaluation (its summary.json) is skipped
on a rerun; an interrupted training resumes from its newest checkpoint. Every cached result is
keyed by everything that made it: a run directory by its full config (``config.json``), an
evaluation by its episodes, faults, env options, seed, weights and the checkpoint it evaluated
(``summary.json``). A rerun with other settings is refused, naming them, instead of reporting
stale numbers under new labels; a ``summary.json`` that names no checkpoint (written before
results were keyed) cannot be checked and is evaluated again. The dataset is extended to ``--collect-episodes`` when it holds
fewer (a store with more is refused). ``steps`` and ``seed`` belong to ``--steps`` / ``--seeds``:
setting them in ``--config`` or an override is an error.

Where it runs: the protocol is a list of jobs, one per (method, seed) with its evaluations
(``sheafpolicy.evaluate.jobs``), handed to a backend. ``--backend local`` (default) trains and
evaluates one after the other in this process; ``--backend ray [--address auto|HOST:PORT]`` runs
every training and every evaluation as a Ray task (``sheafpolicy.evaluate.cluster``; a local Ray
with this machine's cores without ``--address``). Both run the same functions on the same run
directories, so a rerun with either backend resumes the other's results. ``--device`` (default auto: CUDA when present) is where
every training and evaluation computes (docs/cluster.md).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.envs.properties import wilson_interval
from sheafpolicy.envs.pusht2 import ASYMMETRIC_FRICTION
from sheafpolicy.evaluate.cli import parse_env_options
from sheafpolicy.evaluate.embeddings import consensus_embeddings, plot_consensus_pca
from sheafpolicy.evaluate.evaluator import EVAL_SEED, evaluate_checkpoint
from sheafpolicy.evaluate.jobs import Evaluation, RunJob, run_locally, training_method
from sheafpolicy.evaluate.loading import load_run
from sheafpolicy.evaluate.plots import plot_frame_strip, plot_success_by_method, plot_success_vs_severity, plot_training_curves
from sheafpolicy.evaluate.report import METRIC_LABELS, format_table, mean_std
from sheafpolicy.policy.config import MESSAGE_METHODS, METHODS
from sheafpolicy.train.checkpoint import atomic_write_text
from sheafpolicy.train.config import load_config, parse_overrides, read_config_file
from sheafpolicy.train.device import check_device_name, resolve_device
from sheafpolicy.train.recipes import RECIPES, fill_budget, get_recipe, protocol_recipe

__all__ = ["ALL_METHODS", "ROBUSTNESS_METHODS", "SWEEPS", "main", "prepare_dataset", "reproduce", "sweeps_for"]

ALL_METHODS = ("cdp", "nddp", "ncddp", "latenttom", "latenttom_sl")
ROBUSTNESS_METHODS = ("cdp", "nddp", "latenttom", "latenttom_sl")
#: fault sweeps on arm0: (name, x label, [(severity, spec)])
SWEEPS = {
    "freeze": ("freeze length (control steps, from step 20)", [(n, f"arm0=freeze:20:{n}") for n in (2, 5, 10, 20, 40)]),
    "delay": ("observation delay of arm0 (control steps)", [(k, f"arm0=delay:{k}") for k in (1, 2, 4)]),
    "drop": ("message drop probability at arm0", [(p, f"arm0=drop:{p}") for p in (0.25, 0.5, 1.0)]),
    "noise": ("consensus-observation noise std at arm0", [(s, f"arm0=noise:{s}") for s in (0.02, 0.05, 0.1)]),
}


def sweeps_for(method: str) -> dict[str, tuple[str, list]]:
    """The fault sweeps that can affect ``method``: message drop only where messages are exchanged."""
    return {name: sweep for name, sweep in SWEEPS.items() if name != "drop" or method in MESSAGE_METHODS}


#: extra evaluation conditions per task: name -> env option overrides.
CONDITIONS = {"pusht2": {"nominal": {}, "asymmetric_friction": dict(ASYMMETRIC_FRICTION)}}


def _plan(args: argparse.Namespace, out: Path, data: Path, conditions: dict, env_options: dict) -> list[RunJob]:
    """One job per (method, seed): the config of its training and the evaluations of its checkpoint."""
    jobs = []
    for method in args.methods:
        for seed in range(args.seeds):
            trained_as = training_method(method, out / method / f"seed_{seed}")
            overrides = [f"steps={args.steps}", f"seed={seed}", f"device={args.device}", *args.overrides]
            base = {**get_recipe(args.recipe).train, "task": args.task, "method": trained_as, "data": str(data)}
            config = load_config(args.config, overrides, base=base)
            evaluations = [Evaluation(name, args.episodes, args.workers, env_overrides=tuple(sorted(extra.items())))
                           for name, extra in conditions.items()]
            if args.robustness and method in ROBUSTNESS_METHODS:
                evaluations += [
                    Evaluation(f"{sweep}_{severity}", args.robustness_episodes, args.workers, spec,
                               tuple(sorted(env_options.items())))
                    for sweep, (_, points) in sweeps_for(method).items() for severity, spec in points
                ]
            jobs.append(RunJob(method, seed, str(out / trained_as / f"seed_{seed}"), config.to_dict(), tuple(evaluations),
                               eval_dir=str(out / method / f"seed_{seed}" / "eval"),
                               consensus_at_inference=trained_as != method))
    return jobs


def prepare_dataset(args: argparse.Namespace, data: Path) -> None:
    """Collect ``--collect-episodes`` demonstrations into ``data``, extending a store that holds fewer."""
    from sheafpolicy.data import ReplayBuffer
    from sheafpolicy.data.collect import collect

    options = _task_options(args)
    held = 0
    if data.exists():
        store = ReplayBuffer.open(data)
        held, stored = store.n_episodes, store.attrs.get("options", {})
        clash = {k: (stored.get(k), v) for k, v in options.items() if stored.get(k) != v}
        if clash:
            raise ValueError(f"{data} was collected with other task options (stored, given): {clash}; use another --out")
    if held > args.collect_episodes:
        raise ValueError(f"{data} holds {held} demonstrations, more than --collect-episodes {args.collect_episodes}: "
                         f"pass --collect-episodes {held} or use another --out")
    if held < args.collect_episodes:
        print(f"collecting {args.collect_episodes - held} expert episodes of {args.task} -> {data} "
              f"({held} there, {args.collect_episodes} wanted)")
        collect(args.task, args.collect_episodes, data, workers=args.workers, resume=data.exists(),
                options=options)


def _task_options(args: argparse.Namespace) -> dict[str, Any]:
    """The dataset's task options: the recipe's, then ``--obs-mode`` and every ``--task-option``
    (``n_arms=4``, ``graph=chain``, ``con_view=partial``: ``sheafpolicy collect``'s task options)."""
    options = parse_env_options(args.task_option, flag="--task-option")
    if "obs_mode" in options:
        raise ValueError("--task-option obs_mode=...: use --obs-mode")
    return {**get_recipe(args.recipe).env, "obs_mode": args.obs_mode, **options}


def _refuse_fixed_keys(args: argparse.Namespace) -> None:
    """``steps`` and ``seed`` come from ``--steps`` / ``--seeds``; a config or override setting them is refused."""
    given = {"--config": read_config_file(args.config) if args.config else {}, "an override": parse_overrides(args.overrides)}
    for where, values in given.items():
        for key, flag in (("steps", "--steps"), ("seed", "--seeds (one run per seed 0..N-1)")):
            if key in values:
                raise ValueError(f"{where} sets {key}, which reproduce sets itself: use {flag}")


def _success_on_first(eval_dir: Path, name: str, episodes: int) -> float:
    """Success rate over the first ``episodes`` episodes of evaluation ``name``.

    Episode ``k`` starts from seed ``EVAL_SEED + k`` in every evaluation, so this is the
    fault-free rate on the start states a fault sweep's points use.
    """
    with open(eval_dir / name / "episodes.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["episode"]) < episodes]
    return sum(r["success"] == "True" for r in rows) / len(rows)


def _format_mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    return "{:.3f} +- {:.3f}".format(*mean_std(values))


def _table(results: dict[str, dict[int, dict[str, Any]]], condition: str) -> str:
    present = {k for seeds in results.values() for s in seeds.values() for k in s["eval"].get(condition, {})}
    metrics = [(m, label) for m, (label, _) in METRIC_LABELS.items() if f"{m}_mean" in present and m != "steps"]
    header = ["method", "seeds", *(label for _, label in metrics), "success, all episodes (95% CI)",
              "outcomes (all seeds)", "train time (s)"]
    rows = []
    for method, seeds in results.items():
        summaries = [s["eval"][condition] for s in seeds.values() if condition in s["eval"]]
        if not summaries:
            continue
        outcomes: dict[str, int] = {}
        for s in summaries:
            for k, v in s["outcomes"].items():
                outcomes[k] = outcomes.get(k, 0) + v
        cells = [_format_mean_std([s[f"{m}_mean"] for s in summaries if f"{m}_mean" in s]) for m, _ in metrics]
        wins, episodes = round(sum(s["success_mean"] * s["episodes"] for s in summaries)), sum(s["episodes"] for s in summaries)
        low, high = wilson_interval(wins, episodes)
        cells.append(f"{wins}/{episodes} [{100 * low:.0f}%, {100 * high:.0f}%]")
        train_s = _format_mean_std([s["train_seconds"] for s in seeds.values() if s.get("train_seconds")])
        rows.append([method, len(summaries), *cells, ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())), train_s])
    return format_table(header, rows)


def reproduce(args: argparse.Namespace) -> dict[str, Any]:
    _refuse_fixed_keys(args)
    if args.backend == "local":
        resolve_device(args.device)  # before any collection; a cluster's devices are checked on its nodes
    else:
        check_device_name(args.device, where="--device")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = out / "dataset.zarr"
    prepare_dataset(args, data)
    env_options = {**get_recipe(args.recipe).eval_env, **parse_env_options(args.env_option)}
    conditions = {name: {**env_options, **extra} for name, extra in CONDITIONS.get(args.task, {"nominal": {}}).items()}
    jobs = _plan(args, out, data, conditions, env_options)
    if args.backend == "ray":
        from sheafpolicy.evaluate.cluster import run_on_ray

        done = run_on_ray(jobs, address=args.address)
    else:
        done = run_locally(jobs)
    results: dict[str, dict[int, dict[str, Any]]] = {}
    for job in jobs:
        results.setdefault(job.method, {})[job.seed] = done[job.method, job.seed]
    runs = {(job.method, job.seed): job for job in jobs}
    figures = _write_figures(out, args, results, runs, conditions, env_options)
    _write_results(out, args, results, runs, conditions, figures)
    return results


def _write_figures(out: Path, args: argparse.Namespace, results: dict, runs: dict[tuple[str, int], RunJob],
                   conditions: dict, env_options: dict) -> list[Path]:
    """Training curves, success per condition, seed 0's consensus embeddings and one rollout video.

    The episodes behind the last two run here, on ``--device`` (with Ray, where this process's ``auto`` is)."""
    device = args.device if args.backend == "local" else "auto"
    figures = [
        plot_training_curves({m: [Path(runs[m, k].run_dir) / "metrics.csv" for k in seeds] for m, seeds in results.items()},
                             out / "training_curves.png", title=f"{args.task}: training"),
        plot_success_by_method({c: {m: [s["eval"][c]["success_mean"] for s in seeds.values()] for m, seeds in results.items()}
                                for c in conditions}, out / "success.png", title=f"{args.task}: {args.seeds} seeds x {args.episodes} episodes"),
    ]
    for method in results:
        if method == "cdp":  # one centralized embedding: nothing to compare across agents
            continue
        policy, env, _ = load_run(runs[method, 0].run_dir, env_overrides=env_options, device=device,
                                  consensus_at_inference=runs[method, 0].consensus_at_inference)
        figures.append(plot_consensus_pca(*consensus_embeddings(policy, env, EVAL_SEED), policy.cfg.agents,
                                          out / f"consensus_pca_{method}.png", title=f"{args.task} {method}"))
        env.close()
    method = "latenttom_sl" if "latenttom_sl" in results else next(iter(results))
    video = out / "videos" / method / "episode_000.mp4"
    if not video.is_file():
        evaluate_checkpoint(runs[method, 0].run_dir, 1, video_dir=video.parent, progress=False, env_overrides=env_options,
                            device=device, consensus_at_inference=runs[method, 0].consensus_at_inference)
    return figures + [video, plot_frame_strip(video, video.with_suffix(".png"))]


def _write_results(out: Path, args: argparse.Namespace, results: dict, runs: dict[tuple[str, int], RunJob],
                   conditions: dict, figures: list[Path]) -> None:
    command = "sheafpolicy reproduce " + " ".join(args.argv)
    scene = ", ".join(f"{k}={v}" for k, v in _task_options(args).items() if k != "obs_mode")
    lines = [f"# {args.task}: {args.seeds} seeds x {args.episodes} episodes, {args.steps} training steps, "
             f"{args.collect_episodes} demonstrations ({args.obs_mode} observations, recipe {args.recipe}"
             f"{', ' + scene if scene else ''})", "", f"    {command}", ""]
    for name in conditions:
        lines += [f"## {name}", "", "```", _table(results, name), "```", ""]
    lines += ["figures: " + ", ".join(str(f.relative_to(out)) for f in figures), ""]
    if args.robustness:
        lines += [f"Fault sweeps: success rate, mean over seeds, on {args.robustness_episodes} episodes per seed and "
                  f"severity; severity 0 is the fault-free evaluation on the same {args.robustness_episodes} start states.", ""]
        for sweep, (xlabel, points) in SWEEPS.items():
            curves = {}
            for method, seeds in results.items():
                if method not in ROBUSTNESS_METHODS or sweep not in sweeps_for(method):
                    continue
                nominal = [_success_on_first(runs[method, k].evaluations_dir, "nominal", args.robustness_episodes)
                           for k in seeds]
                curve = [(0.0, sum(nominal) / len(nominal))]
                for severity, _ in points:
                    vals = [s["eval"][f"{sweep}_{severity}"]["success_mean"] for s in seeds.values()]
                    curve.append((float(severity), sum(vals) / len(vals)))
                curves[method] = curve
            figure = plot_success_vs_severity(curves, xlabel, out / f"robustness_{sweep}.png", title=f"{args.task}: {sweep}")
            lines += [f"## fault: {sweep} ({figure.name})", "", "```",
                      format_table(["method", *(str(x) for x, _ in curves[next(iter(curves))])],
                                   [[m, *(f"{100 * y:.0f}%" for _, y in c)] for m, c in curves.items()]),
                      "```", ""]
    atomic_write_text(out / "results.md", "\n".join(lines))
    atomic_write_text(out / "results.json", json.dumps({"command": command, "results": results}, indent=1) + "\n")
    print("\n".join(lines))
    print(f"results: {out / 'results.md'}, {out / 'results.json'}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="sheafpolicy reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True, help="a registered task: pusht2, pour2, transport_n, relay_n")
    parser.add_argument("--out", default=None, help="output directory (default runs/reproduce_<task>)")
    parser.add_argument("--methods", nargs="+", default=list(ALL_METHODS), choices=METHODS,
                        help=f"default: {' '.join(ALL_METHODS)} (the paper's five); also ncddp_proj, the authors' NCDDP")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes per seed and condition")
    parser.add_argument("--recipe", default=None, choices=sorted(RECIPES),
                        help="training recipe (sheafpolicy.train.recipes; default the task's, protocol_recipe(task): "
                             f"{protocol_recipe('pusht2')} for pusht2, {protocol_recipe('transport_n')} for the others)")
    parser.add_argument("--collect-episodes", type=int, default=None, help="default: the recipe's demonstrations")
    parser.add_argument("--steps", type=int, default=None, help="training steps per run (default: the recipe's)")
    parser.add_argument("--task-option", action="append", default=[], metavar="KEY=VALUE",
                        help="task option of the dataset and its evaluations (e.g. n_arms=4, con_view=local)")
    parser.add_argument("--obs-mode", default="state", choices=("state", "rgb", "both"))
    parser.add_argument("--config", default=None, help="a config file shared by every run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--robustness", action="store_true", help="also run the fault sweeps")
    parser.add_argument("--robustness-episodes", type=int, default=None,
                        help="episodes per seed and fault severity (default: --episodes)")
    parser.add_argument("--env-option", action="append", default=[], metavar="KEY=VALUE",
                        help="env option for every evaluation (e.g. max_steps=60)")
    parser.add_argument("--device", default="auto",
                        help="where trainings and evaluations compute: auto (CUDA when present), cpu, cuda, cuda:K, mps")
    parser.add_argument("--backend", default="local", choices=("local", "ray"),
                        help="local: one job after the other here; ray: every training and evaluation a Ray task")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: the cluster to join (auto, or HOST:PORT of its head); "
                             "default: start a local Ray with this machine's cores")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides for every run")
    args = parser.parse_args(argv)
    args.argv = argv
    args.out = args.out or f"runs/reproduce_{args.task}"
    fill_budget(args)
    if args.robustness_episodes is None:
        args.robustness_episodes = args.episodes
    for name in ("seeds", "episodes", "robustness_episodes", "collect_episodes", "steps"):
        if getattr(args, name) < 1:
            print(f"sheafpolicy reproduce: error: --{name.replace('_', '-')} must be >= 1", file=sys.stderr)
            return 2
    if args.address is not None and args.backend != "ray":
        print("sheafpolicy reproduce: error: --address needs --backend ray", file=sys.stderr)
        return 2
    started = time.perf_counter()
    try:
        reproduce(args)
    except USER_ERRORS as exc:
        return report("reproduce", exc)
    print(f"done in {(time.perf_counter() - started) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
