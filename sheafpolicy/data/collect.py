"""``sheafpolicy collect``: run a task's scripted expert and write a zarr replay buffer.

    sheafpolicy collect --task pusht2 --episodes 50 --out pusht2.zarr [--workers 2]
                        [--seed 0] [--resume] [--keep-failures] [--action-noise STD] [--<task option> VALUE ...]

Episode ``k`` of the attempt stream runs with seed ``seed + k``; by default only successful
demonstrations are stored (attempts continue until ``--episodes`` are stored).  Each
finished episode is appended at once, so an interrupted run keeps every completed episode
and ``--resume`` continues where it stopped, with the store's ``--seed``, ``--keep-failures``,
``--action-noise`` and task options (giving others is an error). ``--action-noise`` executes the
expert's actions perturbed and stores the clean ones (DART, :func:`run_episode`).  Task options (``--friction asymmetric``,
``--n-arms 4``, ``--obs-mode both``, ``--graph chain`` ...) are passed to ``make(task, ...)`` and stored with
the expert's statistics in the store's attributes.

One writer at a time: the store is locked (``<out>.lock``) while collecting. An episode is
appended first and its bookkeeping (``episode_seeds``, ``next_seed``, the expert statistics)
written after it; an episode whose bookkeeping a kill prevented is dropped on ``--resume`` and
collected again, so a resumed store equals an uninterrupted one.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import signal
import sys
import warnings
from pathlib import Path

import numpy as np

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.data.lock import exclusive_lock, store_lock_file
from sheafpolicy.data.replay_buffer import ReplayBuffer

_ENV = None  # one env per worker process, built on first use


def parse_value(text: str):
    """``"3"`` -> 3, ``"0.5"`` -> 0.5, ``"true"`` -> True, anything else stays a string."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_task_options(rest: list[str]) -> dict:
    """``["--friction", "asymmetric", "--n-arms", "4"]`` -> ``{"friction": "asymmetric", "n_arms": 4}``."""
    options, i = {}, 0
    while i < len(rest):
        flag = rest[i]
        if not flag.startswith("--") or i + 1 >= len(rest) or rest[i + 1].startswith("--"):
            raise ValueError(f"task options must be '--name value' pairs, got {rest[i:i + 2]}")
        options[flag[2:].replace("-", "_")] = parse_value(rest[i + 1])
        i += 2
    return options


def episode_keys(obs: dict, con_view: str) -> dict[tuple[str, str], str]:
    """(agent, obs subkey) -> store key; a shared ``con/`` view is stored once, from ``arm0``.

    ``obs`` maps agent -> observation (or observation space); only the subkeys are used.
    """
    keys = {}
    for agent, o in obs.items():
        for sub in o:
            if sub.startswith("con/") and con_view == "shared":
                if agent == "arm0":
                    keys[(agent, sub)] = sub
            else:
                keys[(agent, sub)] = f"{agent}/{sub}"
    return keys


def run_episode(task: str, options: dict, seed: int, action_noise: float = 0.0) -> tuple[int, dict, dict[str, np.ndarray]]:
    """One expert episode: ``(seed, final metrics, {store key: [T, ...]})``.

    With ``action_noise > 0`` the env executes each expert action perturbed by
    :meth:`~sheafpolicy.envs.base.MultiArmEnv.perturb_action` (noise drawn from the episode's seed)
    while the store keeps the expert's own action: demonstrations of how the expert recovers from
    the states a noisy policy reaches (DART, Laskey et al. 2017).
    """
    global _ENV
    from sheafpolicy.envs import make, make_expert

    if _ENV is None or _ENV.name != task or _ENV.config != {**_ENV.config, **options}:
        _ENV = make(task, **options)
    env = _ENV
    expert = make_expert(env, seed)
    obs, infos = env.reset(seed=seed)
    expert.reset(env)
    keys = episode_keys(obs, env.con_view)
    columns: dict[str, list] = {k: [] for k in keys.values()}
    columns.update({f"{a}/action": [] for a in env.possible_agents})
    info = infos["arm0"]
    noise_rng = np.random.default_rng([seed, 1])
    while env.agents:
        actions = expert.act(env)
        for (agent, sub), key in keys.items():
            columns[key].append(obs[agent][sub])
        for agent, a in actions.items():
            columns[f"{agent}/action"].append(np.asarray(a, np.float32))
        if action_noise > 0:
            actions = {agent: env.perturb_action(agent, a, action_noise, noise_rng) for agent, a in actions.items()}
        obs, _, _, _, infos = env.step(actions)
        info = infos["arm0"]
    return seed, info, {k: np.stack(v) for k, v in columns.items()}


def _run_star(args):
    return run_episode(*args)


def _default_sigterm() -> None:
    """Pool initializer: a forked worker inherits its parent's SIGTERM handler (``ray.init`` installs
    one, under which a worker blocked on the pool's queue lock was seen to outlive ``terminate()``);
    ``Pool.terminate()`` relies on SIGTERM killing the worker, and the default disposition does."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def store_attrs(task: str, options: dict, seed: int, keep_failures: bool = False,
                action_noise: float = 0.0) -> tuple[dict, dict]:
    """(schema, attrs) of a new store, from the spaces of one env built with ``options``.

    Nothing is rendered here: an EGL context in the parent would hang forked workers.
    """
    from sheafpolicy.envs import make

    env = make(task, **options)
    spaces = {a: env.observation_space(a) for a in env.possible_agents}
    schema = {}
    for (agent, sub), key in episode_keys(spaces, env.con_view).items():
        schema[key] = (spaces[agent][sub].shape, np.dtype(spaces[agent][sub].dtype).str)
    for agent in env.possible_agents:
        schema[f"{agent}/action"] = (env.action_space(agent).shape, "<f4")
    attrs = {
        "task": task,
        "options": env.config,
        "agents": list(env.possible_agents),
        "graph": env.graph_spec,  # the scene's graph (the ``graph`` task option), the default training graph
        "edges": env.graph().edges.T.tolist(),
        "con_view": env.con_view,
        "control_hz": env.control_hz,
        "obs_shapes": {a: {sub: list(sp.shape) for sub, sp in spaces[a].items()} for a in env.possible_agents},
        "action_dims": {a: int(env.action_space(a).shape[0]) for a in env.possible_agents},
        "seed": seed,
        "keep_failures": keep_failures,
        "action_noise": action_noise,
        "next_seed": seed,
        "episode_seeds": [],
        "expert": {"attempts": 0, "successes": 0, "success_rate": None, "metrics": {}},
    }
    env.close()
    return schema, attrs


def _summarise(stats: dict, info: dict) -> dict:
    """Fold one episode's final metrics into the running expert statistics (means over attempts)."""
    n = stats["attempts"] + 1
    means = dict(stats.get("metrics", {}))
    values = {k: float(v) for k, v in info.items() if isinstance(v, (bool, int, float, np.floating, np.bool_))}
    values.update({f"{k}={v}": 1.0 for k, v in info.items() if isinstance(v, str)})
    for k in set(means) | set(values):
        means[k] = means.get(k, 0.0) + (values.get(k, 0.0) - means.get(k, 0.0)) / n
    successes = stats["successes"] + int(bool(info.get("success", False)))
    return {"attempts": n, "successes": successes, "success_rate": successes / n, "metrics": means}


def collect(task: str, episodes: int, out: str | Path, workers: int = 1, seed: int | None = None, resume: bool = False,
            keep_failures: bool | None = None, options: dict | None = None, progress: bool = True,
            action_noise: float | None = None) -> ReplayBuffer:
    """Write ``episodes`` expert demonstrations of ``task`` to the store ``out`` (see the module doc).

    seed / keep_failures / action_noise: ``None`` is 0 / False / 0 for a new store and the store's
    own on ``resume``. ``action_noise``: see :func:`run_episode`.
    """
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if action_noise is not None and not (np.isfinite(action_noise) and action_noise >= 0):
        raise ValueError(f"--action-noise must be a finite number >= 0, got {action_noise}")
    out = Path(out)
    with exclusive_lock(store_lock_file(out), f"dataset {out}"):
        return _collect(task, episodes, out, workers, seed, resume, keep_failures, dict(options or {}), progress,
                        action_noise)


def _reopen(out: Path, task: str, options: dict, seed: int | None, keep_failures: bool | None,
            action_noise: float | None) -> ReplayBuffer:
    """The store to continue: checked against the given settings, reconciled with its bookkeeping."""
    buf = ReplayBuffer.open(out, mode="a")
    attrs = buf.attrs
    if attrs.get("task") != task:
        raise ValueError(f"{out} holds task {attrs.get('task')!r}, not {task!r}")
    stored = attrs["options"]
    clash = {k: (stored.get(k), v) for k, v in options.items() if stored.get(k) != v}
    if clash:
        raise ValueError(f"{out} was collected with other options (stored, given): {clash}")
    if seed is not None and seed != attrs["seed"]:
        raise ValueError(f"{out} was collected with --seed {attrs['seed']}, not {seed}; --resume continues its seeds (drop --seed)")
    stored_keep = attrs.get("keep_failures")  # absent in stores written before it was recorded
    if keep_failures is not None and stored_keep is not None and keep_failures != stored_keep:
        raise ValueError(f"{out} was collected {'with' if stored_keep else 'without'} --keep-failures; "
                         "--resume continues it the same way")
    if stored_keep is None:
        buf.update_attrs(keep_failures=bool(keep_failures))
    stored_noise = float(attrs.get("action_noise", 0.0))  # absent in stores written before it was recorded
    if action_noise is not None and action_noise != stored_noise:
        raise ValueError(f"{out} was collected with --action-noise {stored_noise}, not {action_noise}; "
                         "--resume continues it the same way")
    buf.trim()
    recorded = len(attrs["episode_seeds"])
    if buf.n_episodes > recorded:
        warnings.warn(f"{out}: {buf.n_episodes - recorded} episode(s) were appended without their bookkeeping "
                      "(an interrupted collect); dropping them to collect them again", stacklevel=3)
        buf.truncate(recorded)
    elif buf.n_episodes < recorded:
        raise ValueError(f"{out}: its attributes record {recorded} episodes but it holds {buf.n_episodes}; edited by hand?")
    return buf


def _collect(task: str, episodes: int, out: Path, workers: int, seed: int | None, resume: bool,
             keep_failures: bool | None, options: dict, progress: bool, action_noise: float | None) -> ReplayBuffer:
    from tqdm import tqdm

    if resume and out.exists():
        buf = _reopen(out, task, options, seed, keep_failures, action_noise)
    else:
        schema, attrs = store_attrs(task, options, 0 if seed is None else seed, bool(keep_failures),
                                    float(action_noise or 0.0))
        buf = ReplayBuffer.create(out, schema, attrs)
    options, keep_failures = buf.attrs["options"], buf.attrs["keep_failures"]
    action_noise = float(buf.attrs.get("action_noise", 0.0))
    attrs = buf.attrs
    stats, seeds, next_seed = attrs["expert"], list(attrs["episode_seeds"]), int(attrs["next_seed"])
    bar = tqdm(total=episodes, initial=min(buf.n_episodes, episodes), desc=f"collect {task}", disable=not progress)
    ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    pool = ctx.Pool(workers, _default_sigterm) if workers > 1 else None
    try:
        while buf.n_episodes < episodes:
            batch = [(task, options, s, action_noise) for s in range(next_seed, next_seed + max(workers, episodes - buf.n_episodes))]
            results = pool.imap(_run_star, batch) if pool else map(_run_star, batch)
            for ep_seed, info, columns in results:
                next_seed = ep_seed + 1
                stats = _summarise(stats, info)
                if info.get("success", False) or keep_failures:
                    buf.append_episode(columns)
                    seeds.append(ep_seed)
                    bar.update(1)
                buf.update_attrs(expert=stats, episode_seeds=seeds, next_seed=next_seed)
                if buf.n_episodes >= episodes:
                    break
            if stats["attempts"] >= 20 and stats["successes"] == 0 and not keep_failures:
                raise ValueError(f"the {task} expert failed {stats['attempts']} attempts in a row; "
                                   "check the task options (or pass --keep-failures)")
    finally:
        if pool:
            pool.terminate()
        bar.close()
    return buf


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sheafpolicy collect", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, required=True)
    parser.add_argument("--out", required=True, help="path of the .zarr store")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=None, help="seed of the first attempt (default 0; --resume: the store's)")
    parser.add_argument("--resume", action="store_true", help="continue an existing store")
    parser.add_argument("--keep-failures", action="store_true", default=None, help="store failed episodes too")
    parser.add_argument("--action-noise", type=float, default=None,
                        help="execute the expert's actions with Gaussian noise of this std (in units of the "
                             "command's largest step), store its clean ones (default 0; --resume: the store's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args, rest = parser.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    try:
        options = parse_task_options(rest)
        buf = collect(args.task, args.episodes, args.out, args.workers, args.seed, args.resume,
                      args.keep_failures, options, progress=not args.quiet, action_noise=args.action_noise)
    except USER_ERRORS as err:
        return report("collect", err)
    stats = buf.attrs["expert"]
    print(f"{args.out}: {buf.n_episodes} episodes, {buf.n_steps} steps; expert success "
          f"{stats['successes']}/{stats['attempts']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
