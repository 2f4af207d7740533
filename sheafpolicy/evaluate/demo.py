"""``sheafpolicy demo`` (``make demo``): the whole pipeline on two-arm Push-T in a few minutes on a CPU.

1. collect expert demonstrations of ``pusht2`` (state observations) into a zarr dataset;
2. train LatentToM and the NDDP baseline on it, same network size, data, steps and seed
   (the two trainings run side by side, one process and one core each);
3. evaluate both on the same unseen start states;
4. print a side-by-side table, save a figure (training curves + success), a rollout video and
   a picture of the two arms' consensus embeddings over one episode (PCA, before/after SL).

Everything lands in ``--out`` (default ``runs/demo``); a rerun reuses the dataset and finished
trainings and evaluates again. ``--quick`` shrinks every budget (for tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import sys
import textwrap
import time
from pathlib import Path

from tqdm.auto import tqdm

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.envs.properties import wilson_interval
from sheafpolicy.evaluate.cli import summary_table
from sheafpolicy.evaluate.embeddings import consensus_embeddings, plot_consensus_pca
from sheafpolicy.evaluate.evaluator import EVAL_SEED, EvalJob, evaluate_jobs
from sheafpolicy.evaluate.loading import load_run
from sheafpolicy.evaluate.plots import plot_demo
from sheafpolicy.evaluate.report import summarize, write_csv
from sheafpolicy.train.checkpoint import atomic_write_text, list_checkpoints
from sheafpolicy.train.config import TrainConfig, load_config
from sheafpolicy.train.device import resolve_device
from sheafpolicy.train.metrics import read_metrics
from sheafpolicy.train.recipes import DEMO_RECIPE, get_recipe

__all__ = ["DemoBudget", "main", "run_demo"]

METHODS = ("nddp", "latenttom")
DESCRIPTIONS = {
    "nddp": "baseline: each arm has its own diffusion policy; no shared latent, no consensus loss",
    "latenttom": "each arm splits its view into ego + consensus embeddings; a sheaf consistency loss aligns the "
    "arms' consensus embeddings and each arm predicts its partner's ego embedding (theory of mind)",
}


#: the demo's recipe (sheafpolicy.train.recipes): its network, action window, action mode and lr;
#: docs/training.md measures it beside the protocol's
RECIPE = get_recipe(DEMO_RECIPE)


@dataclasses.dataclass(frozen=True)
class DemoBudget:
    """Sizes of the demo (defaults: :data:`RECIPE`'s demonstrations, steps and batch; docs/results.md
    has the demo's run times); other jobs on the cores slow the training steps 2-4 times."""

    collect_episodes: int = RECIPE.demos
    train_steps: int = RECIPE.steps
    batch_size: int = RECIPE.train["batch_size"]
    eval_episodes: int = 20
    seed: int = 0

    @classmethod
    def quick(cls) -> "DemoBudget":
        return cls(collect_episodes=4, train_steps=4, batch_size=8, eval_episodes=2)


def _train_config(method: str, data: Path, budget: DemoBudget, device: str = "auto") -> TrainConfig:
    return load_config(None, [], base={
        **RECIPE.train, "task": "pusht2", "method": method, "data": str(data), "seed": budget.seed,
        "steps": budget.train_steps, "batch_size": budget.batch_size,
        "warmup_steps": min(RECIPE.train["warmup_steps"], budget.train_steps // 10),
        "log_every": max(1, min(10, budget.train_steps // 10)), "checkpoint_every": budget.train_steps,
        "keep_checkpoints": 1, "progress": False, "device": device})


def _train_child(config_dict: dict, out: str, resume: bool) -> None:
    from sheafpolicy.train.cli import train_run

    train_run(TrainConfig.from_dict(config_dict), out, resume=resume)


def _train_side_by_side(configs: dict[str, TrainConfig], out: Path) -> None:
    """One spawned process per method; a single progress bar fed from their metrics CSVs.

    A method whose run already reached its last step is skipped; an interrupted one resumes.
    """
    steps_done = {m: max((s for s, _ in list_checkpoints(out / m)), default=0) for m in configs}
    todo = {m: c for m, c in configs.items() if steps_done[m] < c.steps}
    for m in set(configs) - set(todo):
        print(f"      {m}: reusing the finished run in {out / m}")
    if not todo:
        return
    configs = todo
    context = multiprocessing.get_context("spawn")
    # a run that holds a config.json continues (or, killed before its first checkpoint, starts over)
    procs = {
        m: context.Process(target=_train_child, args=(c.to_dict(), str(out / m), (out / m / "config.json").is_file()))
        for m, c in configs.items()
    }
    total = sum(c.steps for c in configs.values())
    for p in procs.values():
        p.start()
    with tqdm(total=total, desc="train " + " + ".join(configs), unit="step") as bar:
        while any(p.is_alive() for p in procs.values()):
            time.sleep(2.0)
            done = sum(int(max((r["step"] for r in read_metrics(out / m / "metrics.csv")), default=0)) for m in configs)
            bar.update(done - bar.n)
        bar.update(total - bar.n)
    failed = [m for m, p in procs.items() if p.exitcode != 0]
    if failed:
        raise RuntimeError(f"training {', '.join(failed)} failed (see the traceback above)")


def _collect(path: Path, episodes: int, seed: int, workers: int) -> None:
    from sheafpolicy.data.collect import collect

    collect("pusht2", episodes, path, workers=workers, seed=seed, resume=True, options={"obs_mode": "state", **RECIPE.env})


def run_demo(out: Path, budget: DemoBudget, workers: int = 2, device: str = "auto") -> dict:
    """Run the four phases; returns ``{method: summary}``. ``device``: where the policies train and act."""
    resolve_device(device)  # before any work
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    started = time.perf_counter()
    data = out / "pusht2_state.zarr"
    print(f"[1/4] collecting {budget.collect_episodes} expert episodes of pusht2 -> {data}")
    _collect(data, budget.collect_episodes, budget.seed, workers)  # continues (or reuses) an existing store
    timings["collect"] = time.perf_counter() - started

    configs = {m: _train_config(m, data, budget, device) for m in METHODS}
    print(f"[2/4] training {' and '.join(METHODS)}: {budget.train_steps} steps, batch {budget.batch_size}, "
          f"same network, data and seed")
    t = time.perf_counter()
    _train_side_by_side(configs, out)
    timings["train"] = time.perf_counter() - t

    print(f"[3/4] evaluating both on the same {budget.eval_episodes} unseen start states")
    t = time.perf_counter()
    jobs = {
        m: EvalJob.make(out / m, budget.eval_episodes, video_dir=out / m / "eval" / "videos" if m == "latenttom" else None,
                        device=device, env_overrides=RECIPE.eval_env)
        for m in METHODS
    }
    summaries = {}
    for method, rows in evaluate_jobs(jobs, workers=workers).items():
        write_csv(rows, out / method / "eval" / "episodes.csv")
        summaries[method] = summarize(rows)
    timings["evaluate"] = time.perf_counter() - t

    print("[4/4] writing the figures")
    figure = plot_demo({m: out / m / "metrics.csv" for m in METHODS}, summaries, out / "demo.png")
    policy, env, _ = load_run(out / "latenttom", device=device)
    embeddings = plot_consensus_pca(*consensus_embeddings(policy, env, EVAL_SEED), policy.cfg.agents,
                                    out / "consensus_pca.png", title="latenttom")
    env.close()
    timings["total"] = time.perf_counter() - started
    atomic_write_text(out / "summary.json", json.dumps({"budget": dataclasses.asdict(budget), "timings_s": timings, "results": summaries}, indent=2) + "\n")
    video = next(iter(sorted((out / "latenttom" / "eval" / "videos").glob("*.mp4"))), None)
    _print_report(out, budget, summaries, timings, figure, video, embeddings)
    return summaries


def _print_report(out, budget, summaries, timings, figure, video, embeddings) -> None:
    print()
    print("Two-arm Push-T: two arms push a T-shaped block onto a goal pose while keeping its initial orientation.")
    print("An episode succeeds when the block ends within 1.5 cm and 5 degrees of the goal, never turned more")
    print("than 15 degrees on the way, and the arms never collided.")
    print()
    for m in METHODS:
        print(textwrap.fill(DESCRIPTIONS[m], width=100, initial_indent=f"  {m:<11}", subsequent_indent=" " * 13))
    print()
    print(summary_table(summaries))
    print()
    print(_comparison(summaries))
    print()
    policy = RECIPE.train["policy"]
    window = ", ".join(f"{k} {v}" for k, v in policy.items())
    options = ", ".join(f"{k} {v}" for k, v in RECIPE.env.items()) or "default task options"
    print(f"Budget: recipe {DEMO_RECIPE} ({budget.collect_episodes} demonstrations, {options}; "
          f"{budget.train_steps} training steps per method, batch {budget.batch_size}; {window}), "
          f"{budget.eval_episodes} evaluation episodes; {timings['total'] / 60:.1f} minutes in all "
          f"(collect {timings['collect']:.0f} s, train {timings['train']:.0f} s, evaluate {timings['evaluate']:.0f} s).")
    print("For scale: every episode starts with the block 10-16 cm from its goal, so a policy that has learned")
    print("nothing ends with a position error of about 0.13 m; the expert succeeds in every demonstration.")
    print("A demo-sized budget: the policies are far from their plateau (docs/training.md has the learning")
    print("curves; `sheafpolicy reproduce --task pusht2` runs the protocol, docs/results.md has its results).")
    print()
    print(f"figure (training curves + success): {figure}")
    if video is not None:
        print(f"rollout video (latenttom):          {video}")
    print(f"consensus embeddings (latenttom):   {embeddings}  (PCA over episode 0, before/after SL)")
    for m in METHODS:
        print(f"{m + ' run':<36}{out / m}  (config.json, metrics.csv, checkpoints/, eval/episodes.csv)")


def _comparison(summaries: dict[str, dict]) -> str:
    """Each method's successes with a 95% Wilson interval, and whether the intervals can tell them apart."""
    lines, intervals = [], {}
    for method, summary in summaries.items():
        wins, n = round(summary["success_mean"] * summary["episodes"]), summary["episodes"]
        intervals[method] = wilson_interval(wins, n)
        low, high = intervals[method]
        lines.append(f"  {method:<11}{wins}/{n} successes, 95% interval [{100 * low:.0f}%, {100 * high:.0f}%]")
    (a, (a_low, a_high)), (b, (b_low, b_high)) = intervals.items()
    if a_low > b_high or b_low > a_high:
        ahead = a if a_low > b_high else b
        lines.append(f"The intervals do not overlap: {ahead} is ahead on these start states.")
    else:
        lines.append("The intervals overlap: these episodes cannot tell the two methods apart.")
    return "\n".join(["Success on the same unseen start states:", *lines])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sheafpolicy demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    parser.add_argument("--quick", action="store_true", help="tiny budgets (a smoke test, not a result)")
    parser.add_argument("--workers", type=int, default=2, help="evaluation worker processes (default 2)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present, else CPU), cpu, cuda, cuda:K or mps")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    out = Path(args.out)
    budget = DemoBudget.quick() if args.quick else DemoBudget()
    saved = out / "summary.json"
    if saved.is_file() and json.loads(saved.read_text())["budget"] != dataclasses.asdict(budget):
        print(f"sheafpolicy demo: error: {out} holds a demo run with another budget; remove it or pass --out NEW_DIR",
              file=sys.stderr)
        return 2
    try:
        run_demo(out, budget, workers=args.workers, device=args.device)
    except USER_ERRORS as exc:
        return report("demo", exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
