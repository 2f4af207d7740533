"""Why transport_n episodes fail: the plate's path per episode, classified.

    MUJOCO_GL=egl .venv/bin/python benchmarks/transport_failure_modes.py RUN_DIR [RUN_DIR ...] \
        [--episodes 50] [--seed 555000] [--n-action-steps 2] [--sl] [--out benchmarks/results/transport_failure_modes.json]

Each run's newest checkpoint (EMA weights) plays ``--episodes`` episodes from seeds ``--seed``..,
as ``sheafpolicy eval --seed`` does (``--sl``: a ``latenttom`` run as ``latenttom_sl``, as ``eval --sl``),
with the plate's centre recorded after every control step.
The scene (docs/tasks.md): the plate starts west of a keep-out zone and must reach a goal east of
it, round the zone's north or south side (the expert draws one per episode, at
``y = +-DETOUR_Y``). Every episode is one of, first match:

- ``success``;
- ``both sides``: the plate went past half the detour (``|y| > DETOUR_Y / 2``) on the north *and*
  the south side: the arms switched sides, or pulled to both;
- ``zone before a side``: it entered the zone before it had gone half the detour to either side:
  the arms took no side together;
- ``zone after a side``: it entered the zone after going round one side (a corner cut on the way);
- ``arm contact``, ``tilted or turned`` (over the 10 deg tolerances);
- ``stalled short of the goal`` (the time limit, more than ``pos_tol`` from the goal);
- ``at the goal, not set down``.

The first three are the failures of coordination the scene was built to show (the side is the
arms' joint choice); the others are failures of the shared motion itself. Adds one record per run
(its counts and the episode indices per class) to ``--out`` after every run; a rerun skips the runs
it holds with the same settings.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "transport_failure_modes.json"


class PlatePath:
    """The env, with the plate's (x, y) recorded after every step (everything else is the env's)."""

    def __init__(self, env: Any):
        self.env, self.path = env, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, *args: Any, **kwargs: Any):
        self.path = []
        return self.env.reset(*args, **kwargs)

    def step(self, actions: dict):
        out = self.env.step(actions)
        self.path.append(self.env.plate_pose()[0][:2].copy())
        return out


def classify(row: dict[str, Any], path: np.ndarray, detour_y: float, zone: float, tilt_tol: float, pos_tol: float) -> str:
    """The failure class of one episode from its metrics ``row`` and plate path ``[T, 2]`` (module docstring)."""
    if row["success"]:
        return "success"
    y = path[:, 1]
    half = detour_y / 2
    if y.max() > half and y.min() < -half:
        return "both sides"
    if row["zone_entered"]:
        inside = np.flatnonzero(np.linalg.norm(path, axis=1) < zone)
        first = int(inside[0]) if inside.size else len(path)
        return "zone before a side" if np.abs(y[:first]).max(initial=0.0) <= half else "zone after a side"
    if row["arm_collision"]:
        return "arm contact"
    if row["max_tilt"] > tilt_tol or row["max_yaw_err"] > tilt_tol:
        return "tilted or turned"
    return "stalled short of the goal" if row["pos_err"] > pos_tol else "at the goal, not set down"


def failure_modes(run_dir: str, episodes: int, seed: int, n_action_steps: int | None, sl: bool = False) -> dict[str, Any]:
    import torch

    from sheafpolicy.envs.transport import TILT_TOL
    from sheafpolicy.evaluate.loading import load_run
    from sheafpolicy.evaluate.rollout import run_episode

    torch.set_num_threads(1)
    policy, env, _ = load_run(run_dir, consensus_at_inference=sl)
    if not hasattr(env, "plate_pose"):
        raise ValueError(f"{run_dir} was trained on {env.metadata.get('name', type(env).__name__)}, not transport_n")
    recorder = PlatePath(env)
    executed = n_action_steps or policy.cfg.n_action_steps
    classes: dict[str, list[int]] = {}
    for k in range(episodes):
        row, _ = run_episode(recorder, policy, seed + k, policy.cfg.n_obs_steps, executed)
        label = classify(row, np.array(recorder.path), env.detour_y, env.plate_radius + env.zone_radius, TILT_TOL,
                         env.pos_tol)
        classes.setdefault(label, []).append(k)
    env.close()
    return {"run": run_dir, "method": policy.cfg.method, "episodes": episodes, "seed": seed, "n_action_steps": executed,
            "counts": {c: len(v) for c, v in sorted(classes.items())}, "episodes_by_class": classes}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories trained on transport_n")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=555000, help="seed of episode 0 (learning_curve.py's)")
    parser.add_argument("--n-action-steps", type=int, default=None, help="actions per plan (default: the run's)")
    parser.add_argument("--sl", action="store_true", help="evaluate latenttom runs with SL at inference")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    from sheafpolicy.train.checkpoint import atomic_write_text

    records = json.loads(args.out.read_text())["records"] if args.out.is_file() else []
    for run in args.runs:
        key = (run, args.episodes, args.seed, args.n_action_steps, args.sl)
        done = [r for r in records
                if (r["run"], r["episodes"], r["seed"], r["requested_n_action_steps"], r["sl"]) == key]
        if not done:  # a rerun skips the runs already classified with these settings
            done = [{**failure_modes(run, args.episodes, args.seed, args.n_action_steps, args.sl),
                     "requested_n_action_steps": args.n_action_steps, "sl": args.sl}]
            records.append(done[0])
            atomic_write_text(args.out, json.dumps({"records": records}, indent=1) + "\n")
        print(json.dumps({k: done[0][k] for k in ("run", "method", "counts")}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
