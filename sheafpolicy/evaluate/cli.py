"""``sheafpolicy eval``: seeded rollouts of a trained run, with optional faults and videos.

    sheafpolicy eval --ckpt runs/lt --episodes 50 [--faults "arm0=freeze:20:15;arm1=drop:0.5"] [--video]

Writes ``episodes.csv`` (one row per episode: metrics and outcome class), ``summary.json`` and,
with ``--video``, MP4s to ``RUN_DIR/eval/<faults or nominal>/`` (or ``--out``), and prints a
summary table. Fault grammar: see ``sheafpolicy.evaluate.faults``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

import yaml

from sheafpolicy.evaluate.evaluator import EVAL_SEED, LOCKSTEP, evaluate_checkpoint
from sheafpolicy.evaluate.report import METRIC_LABELS, format_table, summarize, write_csv
from sheafpolicy.train.checkpoint import CheckpointError, atomic_write_text

__all__ = ["main", "summary_table"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sheafpolicy eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a run directory (its newest checkpoint) or a checkpoint directory")
    parser.add_argument("--episodes", type=int, default=20, help="number of episodes (default 20)")
    parser.add_argument("--faults", default=None, help="fault spec, e.g. 'arm0=freeze:20:15;arm1=noise:0.1,drop:0.5'")
    parser.add_argument("--video", action="store_true", help="save MP4s of the first --videos episodes")
    parser.add_argument("--videos", type=int, default=1, help="how many episodes to film with --video (default 1)")
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help=f"seed of episode 0 (default {EVAL_SEED})")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    parser.add_argument("--lockstep", type=int, default=LOCKSTEP,
                        help=f"episodes run together, one batched policy call per step, where that gives the same "
                             f"per-episode results (DDIM, low-dim, no message drops); 1 = one at a time (default {LOCKSTEP})")
    parser.add_argument("--out", default=None, help="output directory (default RUN_DIR/eval/<faults>)")
    parser.add_argument("--no-ema", action="store_true", help="use the raw weights instead of the EMA")
    parser.add_argument("--embeddings", action="store_true",
                        help="also plot the agents' consensus embeddings over episode 0 (PCA, before/after SL)")
    parser.add_argument("--env-option", action="append", default=[], metavar="KEY=VALUE",
                        help="override an env option of the dataset, e.g. friction=asymmetric or max_steps=60")
    return parser


def summary_table(results: dict[str, dict[str, Any]]) -> str:
    """Side-by-side table of summaries ``{name: summarize(rows)}``."""
    header = ["", *results]

    def cell(summary, metric, percent=False):
        if f"{metric}_mean" not in summary:
            return "-"
        mean, std = summary[f"{metric}_mean"], summary[f"{metric}_std"]
        return f"{100 * mean:.0f}%" if percent else f"{mean:.3f} +- {std:.3f}"

    rows = [["episodes", *(s["episodes"] for s in results.values())]]
    for metric, (label, percent) in METRIC_LABELS.items():
        rows.append([label, *(cell(s, metric, percent) for s in results.values())])
    rows.append(["outcomes", *(", ".join(f"{k} {v}" for k, v in s["outcomes"].items()) for s in results.values())])
    return format_table(header, [r for r in rows if any(c != "-" for c in r[1:])])


def parse_env_options(items: list[str]) -> dict[str, Any]:
    """``["friction=asymmetric", "max_steps=60"]`` -> ``{"friction": "asymmetric", "max_steps": 60}`` (YAML scalars)."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--env-option {item!r} is not of the form KEY=VALUE")
        options[key.strip()] = yaml.safe_load(value)
    return options


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "nominal"


def _plot_embeddings(args: argparse.Namespace, env_options: dict[str, Any], path: Path) -> Path:
    from sheafpolicy.evaluate.embeddings import consensus_embeddings, plot_consensus_pca
    from sheafpolicy.evaluate.loading import load_run

    policy, env, _ = load_run(args.ckpt, use_ema=not args.no_ema, env_overrides=env_options)
    before, after = consensus_embeddings(policy, env, args.seed)
    return plot_consensus_pca(before, after, policy.cfg.agents, path, title=policy.cfg.method)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        env_options = parse_env_options(args.env_option)
        name = " ".join([args.faults or "nominal", *args.env_option])
        out = Path(args.out) if args.out else Path(args.ckpt) / "eval" / _slug(name)
        rows = evaluate_checkpoint(
            args.ckpt, args.episodes, faults_spec=args.faults, seed=args.seed, workers=args.workers,
            video_dir=out / "videos" if args.video else None, n_videos=args.videos, use_ema=not args.no_ema,
            env_overrides=env_options, lockstep=args.lockstep,
        )
    except (ValueError, TypeError, FileNotFoundError, CheckpointError) as exc:
        print(f"sheafpolicy eval: error: {exc}", file=sys.stderr)
        return 2
    summary = summarize(rows)
    write_csv(rows, out / "episodes.csv")
    record = {"faults": args.faults or "none", "env_options": env_options, **summary}
    atomic_write_text(out / "summary.json", json.dumps(record, indent=2) + "\n")
    print(summary_table({Path(args.ckpt).name: summary}))
    print(f"per-episode results: {out / 'episodes.csv'}")
    print(f"summary:             {out / 'summary.json'}")
    if args.video:
        print(f"videos:              {out / 'videos'}")
    if args.embeddings:
        print(f"consensus embeddings: {_plot_embeddings(args, env_options, out / 'consensus_pca.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
