"""``sheafpolicy sweep``: success and cost against the number of arms, per method, graph and maps.

    sheafpolicy sweep --task relay_n --n-arms 3,4,6 --graph chain,complete --methods nddp,latenttom,latenttom_sl \\
        --maps identity,orthogonal --seeds 2 [--first-seed 0] [--steps 200 --collect-episodes 20 --episodes 20] \\
        [--sl-eta auto] [--out DIR] [key=value ...]

For every ``N``: one expert dataset (``data/n<N>.zarr``: the task's own scene and graph, with the
``--task-option`` s). For every cell ``(N, method, graph, maps)`` and seed: a run trained on that
graph over the dataset's arms (``policy.restriction_maps`` = maps; ``orthogonal:8`` also sets
``policy.edge_dim=8``, maps onto 8-dimensional edge stalks), evaluated on ``--episodes``
seeded episodes, and measured. The seeds are ``--first-seed`` .. ``--first-seed + --seeds - 1``, so
that seeds can be added to a sweep, or split across machines, without training the others again:

- success over seeds x episodes, with its Wilson 95% interval;
- training: samples/s (the mean of ``metrics.csv``) and the seconds to the step budget;
- inference: the latency of one ``predict_action`` call on a real observation (batch 1; one call
  serves ``n_action_steps`` control steps), p50 and p99 over ``--latency-calls`` calls, in a fresh
  process (one torch thread on the CPU) whose peak memory is reported (its peak RSS, or CUDA's
  peak allocation);
- messages and bytes exchanged per control step at inference (LatentToM+SL's consensus rounds:
  ``sl_steps`` x 2E messages a call; NDDP and LatentToM exchange none).

``--sl-eta auto|ETA`` sets SL's step in the ``latenttom_sl`` cells (evaluation and measurement), as
``sheafpolicy eval --sl --sl-eta`` does: ``auto`` for graphs where the runs' own step diverges
(a complete graph or a star past ~20 arms, or learned maps that raised ``lambda_max``).

Methods without a sheaf (``cdp``, ``nddp``) ignore the graph and the maps: one cell per ``N``.
Like ``reproduce`` (whose run layout and keys it shares) it is resumable: a finished training,
evaluation or measurement is skipped on a rerun, and one made with other settings is refused.
The budget is ``--recipe`` (default the task's protocol recipe,
:func:`~sheafpolicy.train.recipes.protocol_recipe`), its steps and demonstrations unless
``--steps`` / ``--collect-episodes`` cut them, under ``--config`` if given; the output says which.
Layout of ``--out``::

    data/n<N>.zarr                                   the expert data per N
    n<N>/<method>/<graph>_<maps>/seed_<k>/           a run directory (nddp, cdp: n<N>/<method>/seed_<k>/); latenttom_sl
                                                     has none: it is latenttom's run of its cell, measured with SL
    .../seed_<k>/eval/nominal/summary.json           its evaluation;  .../seed_<k>/inference.json its measurement
    results.json, results.md                         one row per cell, and the command
    success.png, latency.png, training.png, messages.png   against N, one line per method, graph and maps
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.envs.properties import wilson_interval
from sheafpolicy.evaluate.cli import parse_sl_eta
from sheafpolicy.evaluate.evaluator import EVAL_SEED
from sheafpolicy.evaluate.plots import save_figure
from sheafpolicy.evaluate.report import format_table
from sheafpolicy.evaluate.jobs import Evaluation, RunJob, run_evaluation, run_training, training_method
from sheafpolicy.evaluate.reproduce import prepare_dataset
from sheafpolicy.graph import GRAPH_NAMES
from sheafpolicy.policy.config import MAP_KINDS, METHODS
from sheafpolicy.train.checkpoint import atomic_write_text, checkpoint_identity, latest_checkpoint
from sheafpolicy.train.config import RECORD_KEEPING_KEYS, load_config
from sheafpolicy.train.recipes import RECIPES, fill_budget, get_recipe, protocol_recipe

__all__ = ["SHEAFLESS_METHODS", "cells", "join_results", "main", "maps_overrides", "measure_inference", "peak_rss_mb",
           "run_setup", "sweep", "write_figures"]

#: methods with no sheaf: the graph and the maps do not change them, so they get one cell per N
SHEAFLESS_METHODS = ("cdp", "nddp")


def _csv(text: str, kind=str, allowed: tuple | None = None, name: str = "") -> list:
    values = [kind(v.strip()) for v in text.split(",") if v.strip()]
    if not values:
        raise ValueError(f"--{name} is empty")
    bad = [v for v in values if allowed is not None and v not in allowed]
    if bad:
        raise ValueError(f"--{name}: {bad[0]!r} is not one of {', '.join(allowed)}")
    return values


def maps_overrides(maps: str) -> list[str]:
    """The run's overrides for a ``--maps`` entry: ``KIND`` or ``KIND:D`` (onto ``D``-dimensional edge
    stalks), e.g. ``"orthogonal:8"`` -> ``["policy.restriction_maps=orthogonal", "policy.edge_dim=8"]``."""
    kind, sep, dim = maps.partition(":")
    if kind not in MAP_KINDS:
        raise ValueError(f"--maps: {maps!r} is not one of {', '.join(MAP_KINDS)} (optionally :D, D the edge stalk dim)")
    if sep and not (dim.isdigit() and int(dim) > 0):
        raise ValueError(f"--maps: {maps!r}: the edge stalk dim after ':' must be a positive int")
    return [f"policy.restriction_maps={kind}", *([f"policy.edge_dim={int(dim)}"] if sep else [])]


def cells(n_arms: list[int], methods: list[str], graphs: list[str], maps: list[str]) -> list[tuple[int, str, str, str]]:
    """The grid's cells ``(N, method, graph, maps)``; a sheafless method's graph and maps are ``"-"``."""
    out = []
    for n in n_arms:
        for method in methods:
            if method in SHEAFLESS_METHODS:
                out.append((n, method, "-", "-"))
            else:
                out += [(n, method, g, m) for g in graphs for m in maps]
    return out


def _run_dir(out: Path, cell: tuple[int, str, str, str], seed: int) -> Path:
    n, method, graph, maps = cell
    where = out / f"n{n}" / method
    return (where if graph == "-" else where / f"{graph}_{maps}".replace(":", "")) / f"seed_{seed}"


def peak_rss_mb() -> float:
    """This process's peak resident set (MB): ``VmHWM`` of ``/proc/self/status``, its own address
    space (``ru_maxrss`` also counts the parent's at the fork of a spawned process), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure_inference(run_dir: str, calls: int, consensus_at_inference: bool = False,
                      sl_eta: float | str | None = None) -> dict[str, Any]:
    """Latency of ``calls`` batch-1 ``predict_action`` calls on the env's first observation (after two
    warm-up calls), the messages one call exchanges, and this process's peak memory.
    ``consensus_at_inference``: a ``latenttom`` run measured as ``latenttom_sl``, with SL's step ``sl_eta``."""
    import torch

    from sheafpolicy.evaluate.loading import load_run
    from sheafpolicy.policy import observation_batch

    torch.set_num_threads(1)
    policy, env, _ = load_run(run_dir, consensus_at_inference=consensus_at_inference, sl_eta=sl_eta)
    obs, _ = env.reset(seed=EVAL_SEED)
    cfg = policy.cfg
    batch = observation_batch([obs], cfg.n_obs_steps)
    cuda = policy.device.type == "cuda"
    times = []
    for k in range(calls + 2):
        policy.reset()
        start = time.perf_counter()
        policy.predict_action(batch)
        if cuda:
            torch.cuda.synchronize()
        if k >= 2:
            times.append(time.perf_counter() - start)
    sent: list[int] = []

    def count(_round: int, messages: dict) -> dict:
        sent.extend(m.numel() * m.element_size() for m in messages.values())
        return messages

    policy.reset()
    if cfg.method == "latenttom_sl":
        policy.predict_action(batch, message_hook=count)
    env.close()
    peak = torch.cuda.max_memory_allocated() / 2**20 if cuda else peak_rss_mb()
    return {"calls": calls, "latency_p50_ms": 1e3 * float(np.percentile(times, 50)),
            "latency_p99_ms": 1e3 * float(np.percentile(times, 99)),
            "messages_per_step": len(sent) / cfg.n_action_steps, "bytes_per_step": sum(sent) / cfg.n_action_steps,
            "n_action_steps": cfg.n_action_steps, "peak_memory_mb": peak, "memory": "cuda_peak" if cuda else "peak_rss",
            "device": str(policy.device)}


def _measured(job: RunJob, calls: int) -> dict[str, Any]:
    """The job's inference measurement (cached in ``inference.json`` beside its evaluations, keyed by its
    checkpoint and ``calls``)."""
    path = job.evaluations_dir.parent / "inference.json"
    key = {"calls": calls, **checkpoint_identity(latest_checkpoint(job.run_dir)), **job.inference_settings}
    if path.is_file():
        cached = json.loads(path.read_text())
        if all(cached.get(k) == v for k, v in key.items()):
            return cached
    with multiprocessing.get_context("spawn").Pool(1) as pool:  # a fresh process: its peak memory is this run's
        result = {**key, **pool.apply(measure_inference, (job.run_dir, calls, job.consensus_at_inference, job.sl_eta))}
    atomic_write_text(path, json.dumps(result, indent=1) + "\n")
    return result


def _samples_per_s(run_dir: Path) -> float | None:
    """The mean training throughput logged in the run's ``metrics.csv``."""
    with open(run_dir / "metrics.csv", newline="") as f:
        rates = [float(r["samples_per_s"]) for r in csv.DictReader(f) if r.get("samples_per_s")]
    return float(np.mean(rates)) if rates else None


MEASURED = ("samples_per_s", "train_seconds", "latency_p50_ms", "latency_p99_ms", "messages_per_step", "bytes_per_step",
            "peak_memory_mb")


#: relay_n's progress: the mean hand-offs per episode (of its N - 1), pooled over episodes.
HANDOFFS = "handoffs_mean"


def pool_rows(rows: list[dict]) -> dict[str, Any]:
    """One cell's rows over disjoint seeds as one row: ``successes``, ``episodes`` and ``seeds``
    summed, ``success = successes / episodes`` with its Wilson 95% interval, each measured
    quantity the mean over seeds (each row weighted by its ``seeds``; a quantity a row lacks is
    skipped) and the relay's hand-offs the mean over episodes (each row weighted by its ``episodes``;
    left out unless every row has it, since it would not be the mean of the cell's episodes)."""
    seeds = sum(r["seeds"] for r in rows)
    episodes = sum(r["episodes"] for r in rows)
    successes = sum(r["successes"] for r in rows)

    def mean(key, weight):
        known = [r for r in rows if r.get(key) is not None]
        return float(np.average([r[key] for r in known], weights=[r[weight] for r in known])) if known else None

    return {**{k: rows[0][k] for k in ("n_arms", "method", "graph", "maps")}, "seeds": seeds, "episodes": episodes,
            "successes": successes, "success": successes / episodes,
            "success_ci95": list(wilson_interval(successes, episodes)), **{k: mean(k, "seeds") for k in MEASURED},
            **({HANDOFFS: mean(HANDOFFS, "episodes")} if all(r.get(HANDOFFS) is not None for r in rows) else {})}


def _cell_row(cell: tuple, seeds: list[dict]) -> dict[str, Any]:
    """One cell's row from its per-seed results (``episodes``, ``success`` rate, the measured quantities,
    the relay's hand-offs where its evaluation has them)."""
    n, method, graph, maps = cell
    return pool_rows([{"n_arms": n, "method": method, "graph": graph, "maps": maps, "seeds": 1, "episodes": s["episodes"],
                       "successes": int(round(s["success"] * s["episodes"])),
                       **{k: s.get(k) for k in MEASURED}, **({HANDOFFS: s[HANDOFFS]} if HANDOFFS in s else {})}
                      for s in seeds])


def run_setup(payload: dict) -> dict[str, Any]:
    """How a sweep's runs were made beyond their cell and seed, from its ``results.json`` payload: the
    budget, and from its command the overrides that change the experiment (not the
    :data:`~sheafpolicy.train.config.RECORD_KEEPING_KEYS`), the scenes' task options, the observation
    mode and SL's step. Rows of one cell may be pooled only where these agree."""
    if "command" not in payload or "budget" not in payload:
        raise ValueError("a results.json without its command or budget: not one that sheafpolicy sweep wrote")
    try:
        args = _parser().parse_args(shlex.split(payload["command"])[2:])
    except SystemExit:  # argparse has said why on stderr
        raise ValueError(f"a results.json whose command does not parse: {payload['command']}") from None
    overrides = [f"{key.strip()}={value.strip()}" for key, _, value in (o.partition("=") for o in args.overrides)]
    return {"budget": payload["budget"],
            "overrides": sorted(o for o in overrides if o.partition("=")[0] not in RECORD_KEEPING_KEYS),
            "task options": sorted(args.task_option), "obs mode": args.obs_mode, "sl eta": args.sl_eta}


def join_results(payloads: list[dict]) -> tuple[str, list[dict]]:
    """The task and one row per cell of several sweeps' ``results.json`` payloads (sweeps run in pieces:
    one N, one graph or one seed at a time). A cell's rows over disjoint seeds are pooled
    (:func:`pool_rows`); of rows that share a seed, the one with more seeds is kept. A payload
    without ``seeds`` is from before ``--first-seed``, so its seeds are ``0 .. seeds - 1``. A cell
    whose rows were run differently (:func:`run_setup`: an ablation's override, another budget) is
    refused: its rows are not one experiment."""
    tasks, found = set(), {}
    for payload in payloads:
        tasks.add(payload["task"])
        setup = run_setup(payload)
        for row in payload["rows"]:
            held = frozenset(payload.get("seeds", range(row["seeds"])))
            found.setdefault((row["n_arms"], row["method"], row["graph"], row["maps"]), []).append((held, setup, row))
    if len(tasks) != 1:
        raise ValueError(f"the results hold sweeps of {len(tasks)} tasks ({', '.join(sorted(tasks))}); give one task's")
    rows = []
    for cell in sorted(found):
        setups = [setup for _, setup, _ in found[cell]]
        differing = [key for key in setups[0] if any(s[key] != setups[0][key] for s in setups)]
        if differing:
            seen = "; ".join(f"{key}: " + " against ".join(dict.fromkeys(repr(s[key]) for s in setups)) for key in differing)
            raise ValueError(f"N={cell[0]} {' '.join(map(str, cell[1:]))} holds rows run differently ({seen}); "
                             "join the results of one setup")
        taken, kept = set(), []
        for held, _, row in sorted(found[cell], key=lambda entry: -len(entry[0])):
            if not taken & held:
                taken |= held
                kept.append(row)
        rows.append(pool_rows(kept))
    return tasks.pop(), rows


def sweep(args: argparse.Namespace) -> list[dict[str, Any]]:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in args.n_arms:
        data = out / "data" / f"n{n}.zarr"
        data.parent.mkdir(parents=True, exist_ok=True)
        prepare_dataset(argparse.Namespace(**{**vars(args), "task_option": [*args.task_option, f"n_arms={n}"]}), data)
        for cell in (c for c in args.cells if c[0] == n):
            _, method, graph, maps = cell
            per_seed = []
            for seed in args.seed_range:
                own_dir = _run_dir(out, cell, seed)
                trained_as = training_method(method, own_dir)
                run_dir = _run_dir(out, (n, trained_as, graph, maps), seed)
                overrides = [f"steps={args.steps}", f"seed={seed}", *args.overrides]
                if graph != "-":
                    overrides += [f"graph={graph}", *maps_overrides(maps)]
                base = {**get_recipe(args.recipe).train, "task": args.task, "method": trained_as, "data": str(data)}
                config = load_config(args.config, overrides, base=base)
                print(f"== N={n} {method} {graph} {maps} seed {seed}: train ({config.steps} steps) -> {run_dir}")
                job = RunJob(method, seed, str(run_dir), config.to_dict(), (Evaluation(
                    "nominal", args.episodes, args.workers, env_overrides=tuple(sorted(get_recipe(args.recipe).eval_env.items()))),),
                    eval_dir=str(own_dir / "eval"), consensus_at_inference=trained_as != method,
                    sl_eta=args.sl_eta if method == "latenttom_sl" else None)
                seconds = run_training(job)
                summary = run_evaluation(job, job.evaluations[0])
                per_seed.append({"episodes": summary["episodes"], "success": summary["success_mean"],
                                 **({HANDOFFS: summary[HANDOFFS]} if HANDOFFS in summary else {}),
                                 "samples_per_s": _samples_per_s(run_dir), "train_seconds": seconds,
                                 **_measured(job, args.latency_calls)})
            rows.append(_cell_row(cell, per_seed))
            _write_results(out, args, rows)  # after every cell: an interrupted sweep keeps what finished
    write_figures(out, args.task, rows)
    return rows


def _fmt(value: float | None, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


def _budget(args: argparse.Namespace) -> str:
    """What the runs were trained with, in words: the recipe at its own budget, or cut, or a config file."""
    recipe = get_recipe(args.recipe)
    if args.config:
        return f"recipe {args.recipe} under the config in {args.config}"
    if (args.steps, args.collect_episodes) == (recipe.steps, recipe.demos):
        return f"recipe {args.recipe} at its own budget" + (" (the protocol's)" if args.recipe == protocol_recipe(args.task) else "")
    return (f"recipe {args.recipe} cut to {args.steps} steps and {args.collect_episodes} demonstrations per N (its own: "
            f"{recipe.steps} and {recipe.demos}): a smaller budget than the recipe's, so read the success as a smoke point")


def _write_results(out: Path, args: argparse.Namespace, rows: list[dict]) -> None:
    command = "sheafpolicy sweep " + shlex.join(args.argv)  # quoted: run_setup parses it back
    budget = _budget(args)
    header = ["N", "method", "graph", "maps", "success [95% CI]", "train samples/s", "train s", "latency p50/p99 ms",
              "peak MB", "msgs/step", "bytes/step"]
    table = [[r["n_arms"], r["method"], r["graph"], r["maps"],
              f"{r['successes']}/{r['episodes']} = {100 * r['success']:.0f}% "
              f"[{100 * r['success_ci95'][0]:.0f}, {100 * r['success_ci95'][1]:.0f}]",
              _fmt(r["samples_per_s"], ".0f"), _fmt(r["train_seconds"], ".0f"),
              f"{_fmt(r['latency_p50_ms'])}/{_fmt(r['latency_p99_ms'])}", _fmt(r["peak_memory_mb"], ".0f"),
              _fmt(r["messages_per_step"], ".2f"), _fmt(r["bytes_per_step"], ".0f")] for r in rows]
    if any(HANDOFFS in r for r in rows):  # relay_n: how far the object got, where few episodes finish
        header.append("hand-offs")
        for line, r in zip(table, rows):
            line.append(f"{_fmt(r.get(HANDOFFS), '.2f')} of {r['n_arms'] - 1}")
    seeds = f"seed {args.first_seed}" if args.seeds == 1 else f"seeds {args.first_seed}..{args.seed_range[-1]}"
    lines = [f"# sweep: {args.task}, {seeds} x {args.episodes} episodes per cell, {args.steps} training "
             f"steps, {args.collect_episodes} demonstrations per N, recipe {args.recipe}", "", f"    {command}", "",
             f"Budget: {budget}.", "", "```", format_table(header, table), "```", ""]
    atomic_write_text(out / "results.md", "\n".join(lines))
    atomic_write_text(out / "results.json", json.dumps({"command": command, "task": args.task, "budget": budget,
                                                           "seeds": list(args.seed_range),
                                                           "rows": rows}, indent=1) + "\n")


def write_figures(out: Path, task: str, rows: list[dict], prefix: str = "") -> list[Path]:
    """The sweep's figures in ``out``, one per quantity against N, each named ``<prefix><quantity>.png``
    (``success`` with Wilson 95% error bars, ``latency``, ``training``, ``messages``; ``handoffs`` where
    rows have ``handoffs_mean``, the mean hand-offs over the relay's N - 1), one line per method,
    graph and maps, from ``rows`` as ``results.json`` holds them. On ``success.png`` the lines are shifted apart in N by a
    little, so that overlapping intervals stay readable."""
    import matplotlib.pyplot as plt

    quantities = {"success": ("success", "success rate"), "latency": ("latency_p50_ms", "inference latency p50 (ms)"),
                  "training": ("train_seconds", "seconds to the step budget"),
                  "messages": ("messages_per_step", "messages per control step")}
    if any(HANDOFFS in r for r in rows):
        quantities["handoffs"] = ("handoffs_fraction", "hand-offs per episode / (N - 1)")
        rows = [{**r, "handoffs_fraction": r[HANDOFFS] / (r["n_arms"] - 1)} if HANDOFFS in r else r for r in rows]
    lines: dict[str, list[dict]] = {}
    for r in rows:
        lines.setdefault(line_label(r), []).append(r)
    styles = line_styles(rows)
    figures = []
    for name, (key, ylabel) in quantities.items():
        fig, ax = plt.subplots(figsize=(8, 4))
        for i, (label, points) in enumerate(lines.items()):
            pts = sorted((p["n_arms"], p[key], *p["success_ci95"]) for p in points if p.get(key) is not None)
            if not pts:
                continue
            n, value, lo, hi = (np.array(column, dtype=float) for column in zip(*pts))
            if name == "success":
                shift = 0.04 * (i - (len(lines) - 1) / 2)
                ax.errorbar(n + shift, value, yerr=[value - lo, hi - value], capsize=3, label=label, **styles[label])
            else:
                ax.plot(n, value, label=label, **styles[label])
        ax.set_xticks(sorted({r["n_arms"] for r in rows}))
        ax.set_xlabel("arms N")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{task}: {ylabel} against N")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        figures.append(save_figure(fig, out / f"{prefix}{name}.png"))
    return figures


def line_label(row: dict) -> str:
    """A figure line's name: the method, and for a method with a graph its graph and maps."""
    return row["method"] if row["graph"] == "-" else f"{row['method']} {row['graph']} {row['maps']}"


def line_styles(rows: list[dict]) -> dict[str, dict]:
    """Matplotlib keyword arguments per figure line (:func:`line_label`): the marker names the method (by
    sorted name), the line style the graph (the same in every figure: no graph ``-`` solid, ``chain``
    dashed, ``complete`` dotted, ``ring`` dash-dotted, any other a dash pattern of its own), and each line
    has a colour of its own (``tab10``, ``tab20`` past ten lines; colours repeat past twenty)."""
    from matplotlib import colormaps

    lines = {line_label(r): r for r in rows}  # a label fixes its method and graph
    methods = sorted({r["method"] for r in rows})
    dashes: dict[str, object] = {"-": "-", "chain": "--", "complete": ":", "ring": "-."}
    others = sorted({r["graph"] for r in rows} - dashes.keys())
    dashes.update({g: (0, (6, 2 + i, 1, 2 + i)) for i, g in enumerate(others)})
    colours = colormaps["tab10" if len(lines) <= 10 else "tab20"].colors
    markers = "os^DvP*X"
    return {label: {"color": colours[i % len(colours)], "marker": markers[methods.index(r["method"]) % len(markers)],
                    "linestyle": dashes[r["graph"]]}
            for i, (label, r) in enumerate(lines.items())}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sheafpolicy sweep", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True, help="transport_n or relay_n (any task with an n_arms option)")
    parser.add_argument("--n-arms", default="3,4,6", help="comma-separated arm counts (default 3,4,6)")
    parser.add_argument("--graph", default="chain,complete",
                        help=f"comma-separated training graphs: {', '.join(GRAPH_NAMES)} (default chain,complete)")
    parser.add_argument("--methods", default="nddp,latenttom,latenttom_sl", help="comma-separated methods")
    parser.add_argument("--maps", default="identity",
                        help=f"comma-separated restriction maps: {', '.join(MAP_KINDS)}, each optionally :D "
                             "(onto D-dimensional edge stalks, e.g. orthogonal:8)")
    parser.add_argument("--seeds", type=int, default=2, help="seeds per cell (default 2)")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="the first seed (default 0): --first-seed 1 --seeds 1 trains and reports seed 1 alone")
    parser.add_argument("--recipe", default=None, choices=sorted(RECIPES),
                        help="training recipe: network, lr, batch, task options (default the task's, protocol_recipe(task): "
                             f"{protocol_recipe('transport_n')} for transport_n and relay_n)")
    parser.add_argument("--steps", type=int, default=None, help="training steps per run (default: the recipe's)")
    parser.add_argument("--collect-episodes", type=int, default=None, help="demonstrations per N (default: the recipe's)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per run")
    parser.add_argument("--sl-eta", default=None, type=parse_sl_eta,
                        help="SL's step at inference in the latenttom_sl cells: a number, or auto (each run's stable step, "
                             "~1/lambda_max of its graph and maps); default: each run's policy.sl_eta")
    parser.add_argument("--latency-calls", type=int, default=20, help="timed predict_action calls per run")
    parser.add_argument("--obs-mode", default="state", choices=("state", "rgb", "both"))
    parser.add_argument("--task-option", action="append", default=[], metavar="KEY=VALUE",
                        help="task option of every collected scene, e.g. con_view=partial (not n_arms: --n-arms)")
    parser.add_argument("--config", default=None, help="a config file (the recipe) shared by every run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None, help="output directory (default runs/sweep_<task>)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides for every run")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    args.out = args.out or f"runs/sweep_{args.task}"
    fill_budget(args)
    started = time.perf_counter()
    try:
        for name in ("seeds", "steps", "collect_episodes", "episodes", "latency_calls"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
        if args.first_seed < 0:
            raise ValueError("--first-seed must be >= 0")
        methods = _csv(args.methods, allowed=METHODS, name="methods")
        if args.sl_eta is not None and "latenttom_sl" not in methods:
            raise ValueError("--sl-eta is the step of consensus at inference; it needs latenttom_sl in --methods")
        args.seed_range = range(args.first_seed, args.first_seed + args.seeds)
        if any(o.partition("=")[0].strip() == "n_arms" for o in args.task_option):
            raise ValueError("--task-option n_arms=...: use --n-arms")
        maps = _csv(args.maps, name="maps")
        for m in maps:
            maps_overrides(m)
        for key in ("steps", "seed", "graph", "policy.restriction_maps", *(["policy.edge_dim"] if any(":" in m for m in maps) else [])):
            if any(o.partition("=")[0].strip() == key for o in args.overrides):
                raise ValueError(f"an override sets {key}, which the sweep sets itself")
        args.n_arms = _csv(args.n_arms, int, name="n-arms")
        graphs = _csv(args.graph, name="graph")
        for g in graphs:
            if g not in GRAPH_NAMES and not g.startswith("grid:"):
                raise ValueError(f"--graph: {g!r} is not one of {', '.join(GRAPH_NAMES)} or grid:RxC")
        args.cells = cells(args.n_arms, methods, graphs, maps)
        rows = sweep(args)
    except USER_ERRORS as exc:
        return report("sweep", exc)
    print((Path(args.out) / "results.md").read_text())
    print(f"{len(rows)} cells done in {(time.perf_counter() - started) / 60:.1f} min: {args.out}/results.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
