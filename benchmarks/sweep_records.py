"""One sweep run's evaluations as result records: its final checkpoint on the sweep's starts and
more starts pooled, with the Wilson 95% interval, and each kept checkpoint on the sweep's starts.

``sheafpolicy sweep`` evaluates a cell's final checkpoint on its ``--episodes`` starts (seeds
100000..). The studies of docs/scaling.md then play more starts and the checkpoints that
``keep_every`` kept:

    sheafpolicy eval --ckpt RUN --episodes 100 --seed 200000 --workers 1 [--sl]
    sheafpolicy eval --ckpt RUN/checkpoints/step_00006000 --episodes 50 --workers 1   # and 12000, 18000

This reads those evaluations (``RUN/eval/*/summary.json``), the run's ``config.json``, its
dataset's agents and its ``metrics.csv``, and adds to ``--out`` one record of the final checkpoint
(``first_<n>``, ``next_<m>``, ``successes``, ``success_ci95``; the relay's mean hand-offs on each
set of starts and on both pooled, ``handoffs_mean`` with its normal 95% interval ``handoffs_ci95``;
the mean training losses over the 1000 steps up to the checkpoint) and, with ``--checkpoints-out``,
one record per kept checkpoint. A record replaces the one with the same key
(``n_arms``, ``method``, ``seed``, ``graph``, ``maps``, ``edge_dim`` where set; ``checkpoint`` or
``step``). ``--sl``: the ``latenttom`` run as ``latenttom_sl``, whose sweep evaluation is that
cell's (``n<N>/latenttom_sl/<graph>_<maps>/seed_<k>/eval/nominal``).

    .venv/bin/python benchmarks/sweep_records.py runs/sweep_relay_n_24k_n12/n12/nddp/seed_0 \\
        --out benchmarks/results/relay_n_24k_n12_150_episodes.json \\
        --checkpoints-out benchmarks/results/relay_n_24k_checkpoints.json
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

from sheafpolicy.data.replay_buffer import ReplayBuffer
from sheafpolicy.envs.properties import wilson_interval
from sheafpolicy.train.checkpoint import update_json
from sheafpolicy.train.metrics import read_metrics

CONSENSUS_FREE = ("nddp", "cdp")  # methods whose sweep cells have no graph or maps
CHECKPOINT_EVAL = re.compile(r"nominal_(\d+)ep_step_(\d{8})")


def read_summary(directory: Path) -> dict[str, Any]:
    path = directory / "summary.json"
    if not path.is_file():
        raise SystemExit(f"sweep_records: no evaluation at {path}")
    return json.loads(path.read_text())


def successes(summary: dict[str, Any]) -> int:
    return round(summary["success_mean"] * summary["episodes"])


def pooled_mean_interval(summaries: list[dict[str, Any]], metric: str) -> tuple[float, float]:
    """Mean of ``metric`` over the episodes of all ``summaries`` and the half-width of its normal 95%
    interval, ``1.96 s / sqrt(n)``, from each summary's ``n_i``, mean ``m_i`` and sample std ``s_i``:
    ``s^2 = (sum (n_i - 1) s_i^2 + n_i (m_i - m)^2) / (n - 1)`` (the std of the episodes pooled)."""
    n = sum(s["episodes"] for s in summaries)
    mean = sum(s["episodes"] * s[f"{metric}_mean"] for s in summaries) / n
    squares = sum((s["episodes"] - 1) * s[f"{metric}_std"] ** 2 + s["episodes"] * (s[f"{metric}_mean"] - mean) ** 2
                  for s in summaries)
    return mean, 1.96 * math.sqrt(squares / (n - 1) / n)


def loss_means(metrics: list[dict[str, float]], last_step: int, columns: tuple[str, ...]) -> dict[str, float]:
    """Mean of each ``metrics.csv`` column (rows of :func:`read_metrics`) over steps ``last_step - 999 .. last_step``."""
    rows = [r for r in metrics if last_step - 999 <= r["step"] <= last_step]
    if not rows:
        raise SystemExit(f"sweep_records: metrics.csv has no steps {last_step - 999}..{last_step}")
    return {c: sum(r[c] for r in rows) / len(rows) for c in columns if c in rows[0]}


def run_key(run: Path) -> dict[str, Any]:
    """The record's key from the run's config and its dataset's agents."""
    cfg = json.loads((run / "config.json").read_text())
    key: dict[str, Any] = {"n_arms": len(ReplayBuffer.open(cfg["data"]).attrs["agents"]),
                           "method": cfg["method"], "seed": cfg["seed"]}
    if cfg["method"] in CONSENSUS_FREE:
        return {**key, "graph": "-", "maps": "-"}
    key.update(graph=cfg["graph"], maps=cfg["policy"]["restriction_maps"])
    if cfg["policy"].get("edge_dim") is not None:
        key["edge_dim"] = cfg["policy"]["edge_dim"]
    return key


def final_record(run: Path, key: dict[str, Any], metrics: list[dict[str, float]], sl: bool, more: str) -> dict[str, Any]:
    """The final checkpoint on the sweep's starts and on the ``more`` evaluation, pooled."""
    sweep_eval = run.parents[2] / "latenttom_sl" / run.parent.name / run.name / "eval" / "nominal" if sl \
        else run / "eval" / "nominal"
    first, extra = read_summary(sweep_eval), read_summary(run / "eval" / (more + ("_sl" if sl else "")))
    if first["checkpoint"] != extra["checkpoint"]:
        raise SystemExit(f"sweep_records: {sweep_eval} played {first['checkpoint']}, the {more} evaluation "
                         f"{extra['checkpoint']}")
    wins, episodes = successes(first) + successes(extra), first["episodes"] + extra["episodes"]
    low, high = wilson_interval(wins, episodes)
    record = {**key, "method": "latenttom_sl" if sl else key["method"], "checkpoint": first["checkpoint"], f"first_{first['episodes']}": successes(first),
              f"next_{extra['episodes']}": successes(extra), "successes": wins, "episodes": episodes,
              "success_ci95": [round(low, 4), round(high, 4)]}
    if "handoffs_mean" in first:  # relay_n
        record[f"handoffs_mean_first_{first['episodes']}"] = round(first["handoffs_mean"], 2)
        record[f"handoffs_mean_next_{extra['episodes']}"] = round(extra["handoffs_mean"], 2)
        mean, half = pooled_mean_interval([first, extra], "handoffs")
        record["handoffs_mean"], record["handoffs_ci95"] = round(mean, 2), [round(mean - half, 2), round(mean + half, 2)]
    step = int(first["checkpoint"].removeprefix("step_"))
    for column, mean in loss_means(metrics, step, ("diffusion", "nc")).items():
        record[f"{column}_loss_mean_{step - 999}_{step}"] = float(f"{mean:.3g}") if column == "nc" else round(mean, 4)
    return record


def checkpoint_records(run: Path, key: dict[str, Any], metrics: list[dict[str, float]]) -> list[dict[str, Any]]:
    """Each kept checkpoint's evaluation (``RUN/eval/nominal_<n>ep_step_<step>``) on the sweep's starts."""
    records = []
    for directory in sorted((run / "eval").iterdir()):
        match = CHECKPOINT_EVAL.fullmatch(directory.name)
        if match is None:
            continue
        summary, step = read_summary(directory), int(match.group(2))
        record = {**key, "step": step, "episodes": summary["episodes"]}
        if "handoffs_mean" in summary:  # relay_n: success rate and hand-offs, as its earlier records
            record.update(success=summary["success_mean"], handoffs_mean=summary["handoffs_mean"],
                          handoffs_std=summary["handoffs_std"])
        else:
            record["successes"] = successes(summary)
        record["diffusion_loss_mean_last_1000"] = round(loss_means(metrics, step, ("diffusion",))["diffusion"], 4)
        records.append(record)
    return records


def add_records(path: Path, new: list[dict[str, Any]], what: str) -> None:
    """Replace the records of ``path`` that share a new one's key (all but its results), under the
    file's lock (the cells of a sweep finish side by side and share the file)."""

    def key(record: dict[str, Any]) -> tuple:
        return tuple(record.get(k) for k in ("n_arms", "method", "seed", "graph", "maps", "edge_dim", "checkpoint", "step"))

    replaced = {key(r) for r in new}
    update_json(path, lambda data: {**data, "records": [r for r in data["records"] if key(r) not in replaced] + new},
                empty={"what": what, "records": []})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a sweep cell's run directory (n<N>/<method>/[<graph>_<maps>/]seed_<k>)")
    parser.add_argument("--out", type=Path, required=True, help="the final checkpoint's records (JSON, created if absent)")
    parser.add_argument("--checkpoints-out", type=Path, default=None, help="the kept checkpoints' records")
    parser.add_argument("--more", default="nominal_100ep_seed200000", help="the evaluation of the more starts, in RUN/eval")
    parser.add_argument("--sl", action="store_true", help="the latenttom run evaluated as latenttom_sl")
    args = parser.parse_args(argv)
    what = f"records of benchmarks/sweep_records.py ({' '.join(sys.argv[1:])})"
    key, metrics = run_key(args.run), read_metrics(args.run / "metrics.csv")
    if args.sl and key["method"] != "latenttom":
        raise SystemExit(f"sweep_records: --sl needs a latenttom run; {args.run} is {key['method']!r}")
    record = final_record(args.run, key, metrics, args.sl, args.more)
    add_records(args.out, [record], what)
    print(json.dumps(record))
    if args.checkpoints_out is not None and not args.sl:
        records = checkpoint_records(args.run, key, metrics)
        add_records(args.checkpoints_out, records, what)
        for r in records:
            print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
