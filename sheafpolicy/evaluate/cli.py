"""``sheafpolicy eval``: seeded rollouts of a trained run, with optional faults and videos.

    sheafpolicy eval --ckpt runs/lt --episodes 50 [--faults "arm0=freeze:20:15;arm1=drop:0.5"] [--video] [--device cuda]

Writes ``episodes.csv`` (one row per episode: metrics and outcome class), ``summary.json`` and,
with ``--video``, MP4s to ``RUN_DIR/eval/<settings>/`` (or ``--out``), and prints a summary
table. The folder name holds every setting that changes the numbers: the faults (or
``nominal``), the env options, the episode count, a non-default ``--seed``, ``--n-action-steps``,
``--no-ema``, ``--sl`` (a ``latenttom`` run evaluated as ``latenttom_sl``) and ``--sl-eta`` (SL's step, when it
is not the run's ``policy.sl_eta``) (e.g. ``nominal_20ep``, ``arm0_freeze_20_15_50ep_seed7_act2_no-ema``; a ``--ckpt`` naming one
checkpoint directory adds its name, e.g. ``nominal_20ep_step_00000500``); ``summary.json`` records them
with the checkpoint and the weights (``ema`` or ``raw``) it evaluated. ``--out`` is checked
before any episode runs: a file, an unwritable path or a folder holding an evaluation made with
other settings is refused. Fault grammar: see ``sheafpolicy.evaluate.faults``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import warnings
from pathlib import Path
from typing import Any

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.data.lock import RUN_LOCK, is_locked
from sheafpolicy.evaluate.evaluator import EVAL_SEED, LOCKSTEP, evaluate_checkpoint
from sheafpolicy.evaluate.faults import inactive_faults, parse_faults
from sheafpolicy.evaluate.loading import make_env_for
from sheafpolicy.evaluate.report import METRIC_LABELS, format_table, summarize, write_csv
from sheafpolicy.policy.config import TOM_METHODS
from sheafpolicy.train.checkpoint import atomic_write_text, checkpoint_identity, latest_checkpoint, load_state
from sheafpolicy.train.config import load_yaml
from sheafpolicy.train.device import resolve_device

__all__ = ["main", "parse_sl_eta", "summary_table"]


def parse_sl_eta(text: str) -> float | str:
    """``--sl-eta`` (eval, export, sweep): ``auto`` or a number (PolicyConfig checks that it is positive and finite)."""
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number or 'auto', got {text!r}") from None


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
    parser.add_argument("--n-action-steps", type=int, default=None,
                        help="actions executed per plan (default: the run's policy.n_action_steps; training does "
                             "not depend on it, so re-planning more often needs no retraining)")
    parser.add_argument("--sl", action="store_true",
                        help="run a latenttom run as latenttom_sl: the same weights, plus sheaf-Laplacian consensus of "
                             "the consensus embeddings at inference (the two methods train identically)")
    parser.add_argument("--sl-eta", default=None, type=parse_sl_eta,
                        help="with --sl: SL's step, a number or 'auto' (the sheaf's stable step, ~1/lambda_max); "
                             "default: the run's policy.sl_eta")
    parser.add_argument("--device", default="auto",
                        help="where the policy runs: auto (CUDA when present, else CPU), cpu, cuda, cuda:K or mps; "
                             "the simulator runs on the CPU")
    parser.add_argument("--embeddings", action="store_true",
                        help="also plot the agents' consensus embeddings over episode 0 (PCA, before/after SL)")
    parser.add_argument("--env-option", action="append", default=[], metavar="KEY=VALUE",
                        help="override an env option of the dataset, e.g. friction=asymmetric or max_steps=60")
    parser.add_argument("--graph", default=None,
                        help="the scene's agent graph (whose tips a con_view=partial arm sees): complete, ring, chain, "
                             "star, grid:RxC or an edge list; the policy keeps the graph it trained on "
                             "(the same as --env-option graph=...)")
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


def parse_env_options(items: list[str], flag: str = "--env-option") -> dict[str, Any]:
    """``["friction=asymmetric", "max_steps=60"]`` -> ``{"friction": "asymmetric", "max_steps": 60}`` (YAML
    scalars); a malformed item is a ValueError naming ``flag``."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{flag} {item!r} is not of the form KEY=VALUE")
        options[key.strip()] = load_yaml(value)
    return options


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "nominal"


def default_output(args: argparse.Namespace) -> Path:
    """``RUN_DIR/eval/<name>``, the name holding every setting that changes the numbers (module
    docstring). ``--ckpt`` naming one checkpoint directory adds its name, and the folder goes to its
    run (not inside the checkpoint, which ``keep_checkpoints`` deletes in time)."""
    ckpt = Path(args.ckpt)
    parts = [args.faults or "nominal", *args.env_option, f"{args.episodes}ep"]
    if args.seed != EVAL_SEED:
        parts.append(f"seed{args.seed}")
    if args.n_action_steps is not None:
        parts.append(f"act{args.n_action_steps}")
    if args.no_ema:
        parts.append("no-ema")
    if args.sl:
        parts.append("sl")
    if args.sl_eta is not None:
        parts.append(f"sl-eta{args.sl_eta:g}" if isinstance(args.sl_eta, float) else f"sl-eta-{args.sl_eta}")
    if (ckpt / "manifest.json").is_file():
        parts.append(ckpt.name)
        ckpt = ckpt.parent.parent
    return ckpt / "eval" / _slug(" ".join(parts))


def prepare_output(out: Path, settings: dict[str, Any]) -> None:
    """Create ``out`` before any work; refuse a file, or a folder with an evaluation of other settings."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise PermissionError(13, "Permission denied", str(out))
    saved = out / "summary.json"
    if saved.is_file():
        previous = json.loads(saved.read_text())
        differ = [f"{k} {previous.get(k)!r} -> {v!r}" for k, v in settings.items() if previous.get(k) != v]
        if differ:
            raise ValueError(f"{out} holds an evaluation with other settings ({'; '.join(differ)}); "
                             "use another --out or remove it")


def _plot_embeddings(args: argparse.Namespace, env_options: dict[str, Any], path: Path) -> Path:
    from sheafpolicy.evaluate.embeddings import consensus_embeddings, plot_consensus_pca
    from sheafpolicy.evaluate.loading import load_run

    policy, env, _ = load_run(args.ckpt, use_ema=not args.no_ema, env_overrides=env_options, device=args.device)
    before, after = consensus_embeddings(policy, env, args.seed)
    return plot_consensus_pca(before, after, policy.cfg.agents, path, title=policy.cfg.method)


def _settings(args: argparse.Namespace, env_options: dict[str, Any]) -> dict[str, Any]:
    """What the evaluation is made of, checked before any episode: the faults against the agents and
    the episode length (a fault that cannot act is a warning), the env options (by making the env),
    the checkpoint and its weights (a run still in training is a warning: its newest checkpoint is not its last)."""
    from sheafpolicy.train.build import missing_ema

    checkpoint = latest_checkpoint(args.ckpt)
    run_lock = Path(args.ckpt) / RUN_LOCK
    if is_locked(run_lock):  # a run directory whose training goes on
        warnings.warn(f"{args.ckpt} is being trained by another process (it holds {run_lock}); "
                      f"this evaluates its newest checkpoint so far, {checkpoint.name}", stacklevel=2)
    state = load_state(checkpoint)
    if not args.no_ema and not (checkpoint / "ema.safetensors").is_file():
        raise missing_ema(checkpoint, state)
    policy_config = state.get("policy_config", {})
    agents = policy_config.get("agents", [])
    plan = parse_faults(args.faults, agents)
    if args.n_action_steps is not None and "horizon" in policy_config:
        horizon, n_obs = policy_config["horizon"], policy_config.get("n_obs_steps", 1)
        if not 1 <= args.n_action_steps <= horizon - n_obs + 1:
            raise ValueError(f"--n-action-steps must be in [1, {horizon - n_obs + 1}] (horizon {horizon} - n_obs_steps "
                             f"{n_obs} + 1), got {args.n_action_steps}")
    if args.sl and policy_config.get("method") not in TOM_METHODS:
        raise ValueError(f"--sl needs a run trained as one of {list(TOM_METHODS)}, got {policy_config.get('method')!r}")
    if args.sl_eta is not None and not args.sl:
        raise ValueError("--sl-eta is the step of consensus at inference; it needs --sl")
    if env_options and "dataset_meta" in state:  # a bad option (a graph over other arms, ...) fails before any episode
        make_env_for(state["dataset_meta"], **env_options).close()
    max_steps = {**state.get("dataset_meta", {}).get("options", {}), **env_options}.get("max_steps")
    if isinstance(max_steps, int):
        for problem in inactive_faults(plan, max_steps):
            warnings.warn(f"--faults: {problem}, so it never takes effect", stacklevel=2)
    return {"faults": args.faults or "none", "env_options": env_options, "episodes": args.episodes, "seed": args.seed,
            "weights": "raw" if args.no_ema else "ema", **checkpoint_identity(checkpoint),
            **({} if args.n_action_steps is None else {"n_action_steps": args.n_action_steps}),
            **({"consensus_at_inference": True} if args.sl else {}),
            **({} if args.sl_eta is None else {"sl_eta": args.sl_eta})}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.graph is not None:
        args.env_option.append(f"graph={args.graph}")
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        env_options = parse_env_options(args.env_option)
        resolve_device(args.device)
        settings = _settings(args, env_options)
        out = Path(args.out) if args.out else default_output(args)
        prepare_output(out, settings)
        rows = evaluate_checkpoint(
            args.ckpt, args.episodes, faults_spec=args.faults, seed=args.seed, workers=args.workers,
            video_dir=out / "videos" if args.video else None, n_videos=args.videos, use_ema=not args.no_ema,
            env_overrides=env_options, lockstep=args.lockstep, device=args.device, n_action_steps=args.n_action_steps,
            consensus_at_inference=args.sl, sl_eta=args.sl_eta,
        )
        summary = summarize(rows)
        write_csv(rows, out / "episodes.csv")
        atomic_write_text(out / "summary.json", json.dumps({**settings, **summary}, indent=2) + "\n")
    except USER_ERRORS as exc:
        return report("eval", exc)
    print(summary_table({Path(args.ckpt).name: summary}))
    print(f"weights:             {settings['weights']} of {settings['checkpoint']}")
    print(f"per-episode results: {out / 'episodes.csv'}")
    print(f"summary:             {out / 'summary.json'}")
    if args.video:
        print(f"videos:              {out / 'videos'}")
    if args.embeddings:
        print(f"consensus embeddings: {_plot_embeddings(args, env_options, out / 'consensus_pca.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
