"""Deployment latency: one process per agent over ZeroMQ on loopback vs the in-process policy.

    nice -n 10 python benchmarks/deploy_latency.py [--agents 2 4 8] [--graphs chain complete] [--episodes 3]
    nice -n 10 python benchmarks/deploy_latency.py --only-faults --ckpt RUN [--fault-episodes 50] [--drop 0.3]

For each agent count and graph (2 agents: pusht2, whose one edge is both the chain and the
complete graph; 4 and 8: transport_n), an untrained latenttom_sl policy with the demo's network
(``small`` preset, horizon 8, 4 actions per chunk, U-Net (32, 64), 3 SL rounds, normaliser fitted
on random data: the timings do not depend on training) is exported and run twice on the same
seeds, in the same run, side by side:

- in process (``eval``'s path): ``predict_action`` of all agents in one process, timed per
  planning step (one torch thread, as eval's workers);
- deployed (``run_deployment``): N agent processes + the simulator, the CLI's default deadlines.

Reported per setting: control-step latency p50 / p99 (observation out -> every action chunk
back, planning steps only), the share of it the agents spend in SL rounds (sending, waiting,
the consensus step itself), one SL round's time p50, bytes per control step, missed deadlines,
and the overhead over the in-process call, per SL round and as a share of the step.

With ``--ckpt RUN`` (a trained latenttom_sl run, or a latenttom run, evaluated and exported with SL
at inference: ``eval --sl``, ``export --sl``), success under link faults: ``eval --faults
all=drop:P`` next to ``deploy --link`` with drop P on every edge, and with a 50 ms delay too,
on the same seeds (Wilson 95% intervals). Writes ``benchmarks/results/deploy_latency.{json,md}``
(``--only-faults``: ``deploy_faults.{json,md}``) with the machine's description.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from sheafpolicy.deploy.cli import deployment_summary
from sheafpolicy.deploy.deployment import run_deployment
from sheafpolicy.deploy.export import export_agents
from sheafpolicy.envs import make
from sheafpolicy.evaluate.rollout import run_episode
from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.train.build import load_policy, task_fields
from sheafpolicy.train.checkpoint import checkpoint_dir, save_checkpoint

RESULTS = Path(__file__).parent / "results"
DEMO_POLICY = {"horizon": 8, "n_action_steps": 4, "down_dims": (32, 64)}


def machine() -> str:
    load = os.getloadavg()
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
            f"torch {torch.__version__}, load average at start {load[0]:.1f}")


def graph_edges(n: int, kind: str) -> list[list[int]]:
    return [[i, i + 1] for i in range(n - 1)] if kind == "chain" else [[i, j] for i in range(n) for j in range(i + 1, n)]


def untrained_run(run_dir: Path, n: int, kind: str, max_steps: int) -> Path:
    """A checkpoint of an untrained latenttom_sl policy for ``n`` agents on ``kind`` (module docstring)."""
    task, options = ("pusht2", {"max_steps": max_steps}) if n == 2 else ("transport_n", {"n_arms": n, "max_steps": max_steps})
    env = make(task, **options)
    agents = list(env.possible_agents)
    meta = {"task": task, "options": options, "agents": agents, "edges": graph_edges(n, kind),
            "obs_shapes": {a: {k: list(s.shape) for k, s in env.observation_space(a).items()} for a in agents},
            "action_dims": {a: int(env.action_space(a).shape[0]) for a in agents}}
    env.close()
    cfg = PolicyConfig.from_preset("small", method="latenttom_sl", **task_fields(meta), **DEMO_POLICY)
    torch.manual_seed(0)
    policy = LatentToMPolicy(cfg)
    g = torch.Generator().manual_seed(0)
    policy.fit_normalizer({"obs": {a: {k: 2 * torch.rand(100, *s, generator=g) - 1 for k, s in meta["obs_shapes"][a].items()} for a in agents},
                           "action": {a: 0.1 * torch.randn(100, meta["action_dims"][a], generator=g) for a in agents}})
    weights = policy.state_dict()
    save_checkpoint(checkpoint_dir(run_dir, 0), {"model": weights, "ema": {f"model.{k}": v for k, v in weights.items()}},
                    {"step": 0, "policy_config": cfg.to_dict(), "dataset_meta": meta})
    return run_dir


class TimedPolicy:
    """The in-process policy, timing each ``predict_action`` (one per planning step)."""

    def __init__(self, policy):
        self.policy, self.cfg, self.seconds = policy, policy.cfg, []

    def reset(self):
        self.policy.reset()

    def predict_action(self, obs, **kwargs):
        start = time.perf_counter()
        out = self.policy.predict_action(obs, **kwargs)
        self.seconds.append(time.perf_counter() - start)
        return out


def in_process_latency(run: Path, episodes: int, seed: int) -> list[float]:
    policy, state = load_policy(run)
    meta = state["dataset_meta"]
    env = make(meta["task"], **meta["options"])
    timed = TimedPolicy(policy)
    with torch.no_grad():
        for k in range(episodes):
            run_episode(env, timed, seed + k, policy.cfg.n_obs_steps, policy.cfg.n_action_steps)
    env.close()
    return timed.seconds


def latency_row(n: int, kind: str, episodes: int, max_steps: int, seed: int, work: Path) -> dict:
    run = untrained_run(work / f"run_{n}_{kind}", n, kind, max_steps)
    export = work / f"export_{n}_{kind}"
    export_agents(run, export)
    inproc = in_process_latency(run, episodes, seed)
    result = run_deployment(export, episodes, seed=seed, progress=False)
    summary = deployment_summary(result)
    rounds = [t[1] / 3 for log in result.logs for t in log.timings.values()]  # 3 SL rounds per planning step
    p50_in = float(np.median(inproc)) * 1000
    p50_dep = summary["latency_p50_ms"]
    overhead = p50_dep - p50_in
    edges = len(graph_edges(n, kind))
    return {
        "agents": n, "graph": kind, "edges": edges, "planning_steps": summary["planning_steps"],
        "in_process_p50_ms": round(p50_in, 2), "in_process_p99_ms": round(float(np.percentile(inproc, 99)) * 1000, 2),
        "deploy_p50_ms": p50_dep, "deploy_p99_ms": summary["latency_p99_ms"],
        "rounds_share_p50": summary["rounds_share_p50"], "round_p50_ms": round(float(np.median(rounds)) * 1000, 3),
        "round_p99_ms": round(float(np.percentile(rounds, 99)) * 1000, 3),
        "overhead_p50_ms": round(overhead, 2), "overhead_per_round_p50_ms": round(overhead / 3, 2),
        "overhead_share_of_step": round(overhead / p50_dep, 3),
        "bytes_per_control_step": summary["bytes_per_control_step"], "bytes_per_planning_step": summary["bytes_per_planning_step"],
        "missed_deadlines": summary["missed_deadlines"],
    }


def fault_rows(ckpt: Path, episodes: int, drop: float, seed: int, work: Path) -> list[dict]:
    """Success under link faults of a latenttom_sl run, or of a latenttom run evaluated and deployed
    with SL at inference (``eval --sl``, ``export --sl``: the two methods train identically)."""
    from sheafpolicy.envs.properties import wilson_interval
    from sheafpolicy.evaluate import evaluate_checkpoint
    from sheafpolicy.train.checkpoint import latest_checkpoint, load_state

    sl = load_state(latest_checkpoint(ckpt))["policy_config"]["method"] == "latenttom"
    export = work / "export_trained"
    export_agents(ckpt, export, consensus_at_inference=sl)
    spec = json.loads((export / "deployment.json").read_text())
    links = lambda fault: ";".join(f"{spec['agents'][u]}-{spec['agents'][v]}={fault}" for u, v in spec["edges"])  # noqa: E731
    rows = []

    def add(name: str, results: list[dict]) -> None:
        wins = sum(bool(r.get("success")) for r in results)
        rows.append({"setting": name, "episodes": len(results), "success": round(wins / len(results), 3),
                     "success_95": [round(x, 3) for x in wilson_interval(wins, len(results))]})
        print(rows[-1], flush=True)

    add("eval, no faults", evaluate_checkpoint(ckpt, episodes, seed=seed, progress=False, consensus_at_inference=sl))
    add(f"eval --faults all=drop:{drop:g}", evaluate_checkpoint(ckpt, episodes, faults_spec=f"all=drop:{drop:g}", seed=seed,
                                                            progress=False, consensus_at_inference=sl))
    add("deploy, no faults", run_deployment(export, episodes, seed=seed, progress=False).rows)
    add(f"deploy --link drop:{drop:g} on every edge", run_deployment(export, episodes, seed=seed, links=links(f"drop:{drop:g}"), progress=False).rows)
    add(f"deploy --link delay:50ms,drop:{drop:g} on every edge (round deadline 100 ms)",
        run_deployment(export, episodes, seed=seed, links=links(f"delay:50ms,drop:{drop:g}"), progress=False).rows)
    add("deploy --link delay:150ms on every edge (every message misses its round)",
        run_deployment(export, episodes, seed=seed, links=links("delay:150ms"), progress=False).rows)
    return rows


def markdown(rows: list[dict], header: list[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(r[h]) for h in header) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--graphs", nargs="+", default=["chain", "complete"])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=48)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--ckpt", default=None,
                        help="a trained latenttom_sl run, or a latenttom run (run with SL): success under link faults")
    parser.add_argument("--fault-episodes", type=int, default=50)
    parser.add_argument("--drop", type=float, default=0.3)
    parser.add_argument("--only-faults", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    RESULTS.mkdir(exist_ok=True)
    started = machine()
    command = "python benchmarks/deploy_latency.py " + " ".join(sys.argv[1:])
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if not args.only_faults:
            rows = []
            for n in args.agents:
                for kind in (args.graphs if n > 2 else args.graphs[:1]):
                    rows.append(latency_row(n, kind, args.episodes, args.max_steps, args.seed, work))
                    print(rows[-1], flush=True)
            out = {"machine": started, "command": command, "rows": rows}
            (RESULTS / "deploy_latency.json").write_text(json.dumps(out, indent=1) + "\n")
            header = list(rows[0])
            (RESULTS / "deploy_latency.md").write_text(f"Machine: {started}\n\n`{command}`\n\n" + markdown(rows, header))
        if args.ckpt:
            rows = fault_rows(Path(args.ckpt), args.fault_episodes, args.drop, args.seed, work)
            out = {"machine": started, "command": command, "rows": rows}
            (RESULTS / "deploy_faults.json").write_text(json.dumps(out, indent=1) + "\n")
            (RESULTS / "deploy_faults.md").write_text(f"Machine: {started}\n\n`{command}`\n\n"
                                                     + markdown(rows, ["setting", "episodes", "success", "success_95"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
