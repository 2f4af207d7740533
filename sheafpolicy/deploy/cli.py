"""``sheafpolicy deploy``: seeded episodes with one process per agent, over ZeroMQ on this machine.

    sheafpolicy deploy --dir deploy/lt --task pusht2 --episodes 20 \\
        [--kill arm1@step=20] [--restart arm0@step=30] [--link "arm0-arm1=delay:50ms,drop:0.3"]

This process runs the simulator; each agent is a ``sheafpolicy agent`` process of its own that
sees only its own observation and talks only to its graph neighbours (docs/deploy.md). Writes
the same ``episodes.csv`` and ``summary.json`` as ``eval`` (same seeds: episode ``k`` has seed
``--seed + k``) to ``DIR/results/<settings>/`` (or ``--out``); ``summary.json`` adds a
``deploy`` section: control-step latency (p50 / p99), the share of it spent in SL rounds, bytes
per control step, missed deadlines and every process's message counters.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.deploy.agent_cli import ROUND_DEADLINE_MS
from sheafpolicy.deploy.artifacts import read_deployment
from sheafpolicy.deploy.deployment import DeploymentResult, describe_faults, run_deployment
from sheafpolicy.deploy.faults import parse_process_faults
from sheafpolicy.deploy.launcher import LAUNCH_MODES
from sheafpolicy.evaluate.cli import parse_env_options, prepare_output, summary_table
from sheafpolicy.evaluate.evaluator import EVAL_SEED
from sheafpolicy.evaluate.report import summarize, write_csv
from sheafpolicy.train.checkpoint import atomic_write_text

__all__ = ["deployment_summary", "main"]

ACTION_DEADLINE_MS = 2000.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sheafpolicy deploy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", required=True, help="an export directory (`sheafpolicy export`)")
    parser.add_argument("--task", required=True, help="the task to simulate (must be the exported policy's)")
    parser.add_argument("--episodes", type=int, default=20, help="number of episodes (default 20)")
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help=f"seed of episode 0 (default {EVAL_SEED}, as eval)")
    parser.add_argument("--kill", action="append", default=[], metavar="AGENT@step=T",
                        help="SIGKILL the agent's process before control step T of each episode")
    parser.add_argument("--restart", action="append", default=[], metavar="AGENT@step=T",
                        help="SIGKILL it before step T and start a new process at once")
    parser.add_argument("--link", default=None, help="link faults, e.g. 'arm0-arm1=delay:50ms,drop:0.3'")
    parser.add_argument("--round-deadline-ms", type=float, default=ROUND_DEADLINE_MS,
                        help=f"per-SL-round wait for the neighbours' messages (default {ROUND_DEADLINE_MS:g})")
    parser.add_argument("--action-deadline-ms", type=float, default=ACTION_DEADLINE_MS,
                        help=f"how long the simulator waits for the chunks of a planning step (default {ACTION_DEADLINE_MS:g})")
    parser.add_argument("--rate", type=float, default=0.0, help="control rate in Hz (default 0: as fast as the agents answer)")
    parser.add_argument("--launch", choices=LAUNCH_MODES, default="fork",
                        help="agent processes forked from a preloaded fork server (fast) or exec'd `sheafpolicy agent`")
    parser.add_argument("--env-option", action="append", default=[], metavar="KEY=VALUE", help="override an env option")
    parser.add_argument("--out", default=None, help="output directory (default DIR/results/<settings>)")
    return parser


def _percentile_ms(values: list[float], q: float) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return round(float(np.percentile(finite, q)) * 1000, 3) if finite else None


def deployment_summary(result: DeploymentResult) -> dict[str, Any]:
    """The ``deploy`` section of ``summary.json``: latency, SL-round share, traffic, misses, counters."""
    logs = result.logs
    latency = [log.latency for log in logs]
    share = [np.mean([t[1] for t in log.timings.values()]) / log.latency for log in logs if np.isfinite(log.latency) and log.timings]
    steps = sum(row["steps"] for row in result.rows)
    return {
        "planning_steps": len(logs),
        "latency_p50_ms": _percentile_ms(latency, 50),
        "latency_p99_ms": _percentile_ms(latency, 99),
        "rounds_share_p50": round(float(np.median(share)), 4) if share else None,
        "bytes_per_planning_step": round(float(np.mean([log.bytes for log in logs])), 1) if logs else None,
        # everything every process sent (observations, chunks, consensus), over every control step
        "bytes_per_control_step": round(sum(c["sent_bytes"] for c in result.counts.values()) / steps, 1) if steps else None,
        "missed_deadlines": sum(len(log.missing) for log in logs),
        "messages": result.counts,
    }


def _default_out(args: argparse.Namespace) -> Path:
    parts = [*(f"kill {k}" for k in args.kill), *(f"restart {r}" for r in args.restart),
             *([f"link {args.link}"] if args.link else []), *args.env_option, f"{args.episodes}ep"]
    if args.seed != EVAL_SEED:
        parts.append(f"seed{args.seed}")
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", " ".join(parts)).strip("_")
    return Path(args.dir) / "results" / (slug if args.kill or args.restart or args.link else f"nominal_{slug}")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        for flag in ("round_deadline_ms", "action_deadline_ms"):
            if not getattr(args, flag) > 0:
                raise ValueError(f"--{flag.replace('_', '-')} must be > 0, got {getattr(args, flag):g}")
        if args.rate < 0:
            raise ValueError(f"--rate must be >= 0, got {args.rate:g}")
        spec = read_deployment(args.dir)
        if args.task != spec["task"]:
            raise ValueError(f"--task {args.task!r}: {args.dir} holds a policy exported for {spec['task']!r}")
        process_faults = parse_process_faults(args.kill, args.restart, spec["agents"])
        env_options = parse_env_options(args.env_option)
        faults = describe_faults(process_faults, args.link, spec["agents"], spec["edges"])
        settings = {"faults": faults, "env_options": env_options, "episodes": args.episodes, "seed": args.seed,
                    "weights": spec["source"].get("weights"), "checkpoint": spec["source"].get("checkpoint"),
                    "manifest_sha256": spec["source"].get("manifest_sha256"), "round_deadline_ms": args.round_deadline_ms,
                    "action_deadline_ms": args.action_deadline_ms, "rate": args.rate, "launch": args.launch}
        out = Path(args.out) if args.out else _default_out(args)
        prepare_output(out, settings)
        result = run_deployment(args.dir, args.episodes, seed=args.seed, env_overrides=env_options,
                                process_faults=process_faults, links=args.link, round_deadline=args.round_deadline_ms / 1000,
                                action_deadline=args.action_deadline_ms / 1000, rate=args.rate, launch=args.launch)
        summary = summarize(result.rows)
        deploy = deployment_summary(result)
        write_csv(result.rows, out / "episodes.csv")
        atomic_write_text(out / "summary.json", json.dumps({**settings, **summary, "deploy": deploy}, indent=2) + "\n")
    except (*USER_ERRORS, TimeoutError) as exc:
        return report("deploy", exc)
    print(summary_table({Path(args.dir).name: summary}))
    print(f"control step:        p50 {deploy['latency_p50_ms']} ms, p99 {deploy['latency_p99_ms']} ms "
          f"({deploy['planning_steps']} planning steps, {deploy['missed_deadlines']} missed deadlines)")
    print(f"per-episode results: {out / 'episodes.csv'}")
    print(f"summary:             {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
