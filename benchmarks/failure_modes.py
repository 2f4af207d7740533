"""Why episodes fail, on the two scenes built so that a joint choice decides success: each
episode's trace, classified.

    MUJOCO_GL=egl .venv/bin/python benchmarks/failure_modes.py RUN_DIR [RUN_DIR ...] \
        [--episodes 50] [--seed 555000] [--n-action-steps 2] [--sl] [--out FILE]

Each run's newest checkpoint (EMA weights) plays ``--episodes`` episodes from seeds ``--seed``..,
as ``sheafpolicy eval --seed`` does (``--sl``: a ``latenttom`` run as ``latenttom_sl``, as ``eval --sl``),
with the scene's state recorded after every control step. Its task (from the run) picks the classes.

**transport_n** (docs/tasks.md): the plate starts west of a keep-out zone and must reach a goal
east of it, round the zone's north or south side (the expert draws one per episode, at
``y = +-DETOUR_Y``). The plate's centre is recorded; every episode is one of, first match:

- ``success``;
- ``both sides``: the plate went past half the detour (``|y| > DETOUR_Y / 2``) on the north *and*
  the south side: the arms switched sides, or pulled to both;
- ``zone before a side``: it entered the zone before it had gone half the detour to either side:
  the arms took no side together;
- ``zone after a side``: it entered the zone after going round one side (a corner cut on the way);
- ``arm contact``, ``tilted or turned`` (over the 10 deg tolerances);
- ``stalled short of the goal`` (the time limit, more than ``pos_tol`` from the goal);
- ``at the goal, not set down``.

The first three are the failures of coordination (the side is the arms' joint choice).

**relay_n**: the box passes hand to hand; each overlap has two hand-off points, and giver and
receiver must pick the same one. The box, who holds it and every tip are recorded. A failed
episode is classified at its end (the step the box was let go for ``dropped``, the last step
otherwise), at the overlap of the arm that held the box last (the giver) and the next (the
receiver); the receiver is *at* a hand-off point when its tip is within ``AT_POINT`` of where it
would grip the box there:

- ``success``;
- ``dropped, receiver at the other point`` / ``stalled, receiver at the other point``: the box at
  one hand-off point, the receiver at the other: the pair did not agree on the point;
- ``dropped, receiver at the point`` / ``stalled, receiver at the point``: the receiver near the
  box's point but not holding when the giver let go (it closed too late, or short of the box:
  timing or precision), or when the box stopped;
- ``dropped, receiver at no point`` / ``stalled, receiver at no point``: the box at a point, the
  receiver not at either (late, or elsewhere);
- ``dropped away from the points`` / ``stalled away from the points``: the giver let go (or
  stopped) with the box at neither point;
- ``dropped at the goal end`` / ``stalled at the goal end``: the last arm let go of the box, or
  holds it, short of the goal;
- ``arm contact``, ``timeout``.

The "other point" and "at the point" classes are failures of coordination. Adds one record per
run (its counts, the episode indices per class and the checkpoint it played, ``checkpoint`` and
``manifest_sha256``) to ``--out`` (default ``benchmarks/results/<task>_failure_modes.json``) after
every run. A rerun skips the runs it holds with the same settings and checkpoint; a run trained on
since is classified again, its record replacing the older checkpoint's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
#: a relay receiver is at a hand-off point when its tip is this close to its grip there (m)
AT_POINT = 0.03


class Trace:
    """The env, with ``snapshot(env)`` recorded after every step in ``frames`` (everything else is
    the env's)."""

    def __init__(self, env: Any, snapshot: Callable[[Any], Any]):
        self.env, self.snapshot, self.frames = env, snapshot, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, *args: Any, **kwargs: Any):
        self.frames = []
        return self.env.reset(*args, **kwargs)

    def step(self, actions: dict):
        out = self.env.step(actions)
        self.frames.append(self.snapshot(self.env))
        return out


def plate_xy(env: Any) -> np.ndarray:
    return env.plate_pose()[0][:2].copy()


def classify_transport(row: dict[str, Any], frames: list[np.ndarray], env: Any) -> str:
    """The class of one transport_n episode from its metrics ``row`` and the plate's path (module
    docstring)."""
    from sheafpolicy.envs.transport import TILT_TOL

    if row["success"]:
        return "success"
    path = np.array(frames)
    y, half = path[:, 1], env.detour_y / 2
    if y.max() > half and y.min() < -half:
        return "both sides"
    if row["zone_entered"]:
        inside = np.flatnonzero(np.linalg.norm(path, axis=1) < env.plate_radius + env.zone_radius)
        first = int(inside[0]) if inside.size else len(path)
        return "zone before a side" if np.abs(y[:first]).max(initial=0.0) <= half else "zone after a side"
    if row["arm_collision"]:
        return "arm contact"
    if row["max_tilt"] > TILT_TOL or row["max_yaw_err"] > TILT_TOL:
        return "tilted or turned"
    return "stalled short of the goal" if row["pos_err"] > env.pos_tol else "at the goal, not set down"


def relay_state(env: Any) -> dict[str, np.ndarray]:
    return {"box": env.box_pos(), "holding": env.holding.copy(), "tips": env.scene.tips().copy()}


def classify_relay(row: dict[str, Any], frames: list[dict[str, np.ndarray]], env: Any) -> str:
    """The class of one relay_n episode from its metrics ``row`` and the recorded states (module
    docstring)."""
    if row["success"]:
        return "success"
    if row["outcome"] in ("collision", "timeout"):
        return {"collision": "arm contact", "timeout": "timeout"}[row["outcome"]]
    held = [k for k, f in enumerate(frames) if f["holding"].any()]
    if not held:
        return "dropped away from the points"
    last = frames[held[-1]]  # the step before the box was let go, or the last step
    giver = int(np.flatnonzero(last["holding"]).max())
    kind = "dropped" if row["outcome"] == "dropped" else "stalled"
    if giver == env.n_arms - 1:
        return f"{kind} at the goal end"
    points = env.handoff_points(giver)
    box_at = [abs(last["box"][0] - x) <= AT_POINT for x in points]
    if not any(box_at):
        return f"{kind} away from the points"
    receiver = last["tips"][giver + 1]
    at = [np.linalg.norm(receiver - env.grip_point(giver + 1, x)) <= AT_POINT for x in points]
    if not any(at):
        return f"{kind}, receiver at no point"
    same = at[int(np.argmax(box_at))]
    return f"{kind}, receiver at {'the' if same else 'the other'} point"


#: task -> (what to record after every step, how to classify an episode)
TASKS: dict[str, tuple[Callable, Callable]] = {"transport_n": (plate_xy, classify_transport),
                                                "relay_n": (relay_state, classify_relay)}


def failure_modes(run_dir: str, episodes: int, seed: int, n_action_steps: int | None, sl: bool = False) -> dict[str, Any]:
    import torch

    from sheafpolicy.evaluate.loading import load_run
    from sheafpolicy.evaluate.rollout import run_episode
    from sheafpolicy.train.checkpoint import checkpoint_identity, latest_checkpoint

    torch.set_num_threads(1)
    checkpoint = latest_checkpoint(run_dir)
    policy, env, _ = load_run(checkpoint, consensus_at_inference=sl)
    if env.name not in TASKS:
        raise ValueError(f"{run_dir} was trained on {env.name}; failure classes exist for {sorted(TASKS)}")
    snapshot, classify = TASKS[env.name]
    trace = Trace(env, snapshot)
    executed = n_action_steps or policy.cfg.n_action_steps
    classes: dict[str, list[int]] = {}
    for k in range(episodes):
        row, _ = run_episode(trace, policy, seed + k, policy.cfg.n_obs_steps, executed)
        classes.setdefault(classify(row, trace.frames, env), []).append(k)
    env.close()
    return {"run": run_dir, "task": env.name, "method": policy.cfg.method, "episodes": episodes, "seed": seed,
            "n_action_steps": executed, "counts": {c: len(v) for c, v in sorted(classes.items())},
            "episodes_by_class": classes, **checkpoint_identity(checkpoint)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories trained on transport_n or relay_n")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=555000, help="seed of episode 0 (learning_curve.py's)")
    parser.add_argument("--n-action-steps", type=int, default=None, help="actions per plan (default: the run's)")
    parser.add_argument("--sl", action="store_true", help="evaluate latenttom runs with SL at inference")
    parser.add_argument("--out", type=Path, default=None, help="records (default: results/<task>_failure_modes.json)")
    args = parser.parse_args(argv)
    from sheafpolicy.train.checkpoint import checkpoint_identity, latest_checkpoint, update_json

    def settings(record: dict) -> tuple:
        return record["run"], record["episodes"], record["seed"], record["requested_n_action_steps"], record["sl"]

    def classified(records: list[dict], key: tuple, identity: dict[str, str]) -> list[dict]:
        """The records made with ``key``'s run and settings from the checkpoint ``identity`` names."""
        return [r for r in records if settings(r) == key and all(r.get(k) == v for k, v in identity.items())]

    def replace(data: dict, record: dict, key: tuple, identity: dict[str, str]) -> dict:
        """``data`` with ``record`` in place of its run's records with these settings (another
        checkpoint's), unless a run of this script sharing the file classified the same meanwhile."""
        if classified(data["records"], key, identity):
            return data
        return {"records": [*(r for r in data["records"] if settings(r) != key), record]}

    for run in args.runs:
        task = json.loads((Path(run) / "config.json").read_text())["task"]
        out = args.out or RESULTS / f"{task}_failure_modes.json"
        key = (run, args.episodes, args.seed, args.n_action_steps, args.sl)
        newest = checkpoint_identity(latest_checkpoint(run))
        done = classified(json.loads(out.read_text())["records"] if out.is_file() else [], key, newest)
        if not done:
            done = [{**failure_modes(run, args.episodes, args.seed, args.n_action_steps, args.sl),
                     "requested_n_action_steps": args.n_action_steps, "sl": args.sl}]
            played = {k: done[0][k] for k in newest}  # the newest checkpoint when failure_modes() loaded it
            update_json(out, lambda data: replace(data, done[0], key, played), empty={"records": []})
        print(json.dumps({k: done[0][k] for k in ("run", "method", "checkpoint", "counts")}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
