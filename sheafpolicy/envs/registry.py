"""``make(task, **options)`` and the scripted expert of each task."""

from __future__ import annotations

import importlib

import numpy as np

from sheafpolicy.envs.base import MultiArmEnv

#: task -> (module, env class, expert class)
TASKS: dict[str, tuple[str, str, str]] = {
    "pusht2": ("sheafpolicy.envs.pusht2", "PushT2Env", "PushT2Expert"),
    "pour2": ("sheafpolicy.envs.pour2", "Pour2Env", "Pour2Expert"),
    "transport_n": ("sheafpolicy.envs.transport", "TransportEnv", "TransportExpert"),
    "relay_n": ("sheafpolicy.envs.relay", "RelayEnv", "RelayExpert"),
    "lift2": ("sheafpolicy.envs.robosuite_lift2", "Lift2Env", "Lift2Expert"),  # needs robosuite (the sim extra)
    "handover2": ("sheafpolicy.envs.robosuite_handover2", "Handover2Env", "Handover2Expert"),  # needs robosuite
}


def _lookup(task: str) -> tuple[type, type]:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; tasks are {sorted(TASKS)}")
    module, env_cls, expert_cls = TASKS[task]
    mod = importlib.import_module(module)
    return getattr(mod, env_cls), getattr(mod, expert_cls)


def make(task: str, **options) -> MultiArmEnv:
    """The PettingZoo ``ParallelEnv`` of ``task`` built with ``options`` (see each task's class)."""
    env_cls, _ = _lookup(task)
    try:
        return env_cls(**options)
    except TypeError as err:  # an unknown option: name it instead of a bare TypeError trace
        raise ValueError(f"bad options for task {task!r}: {err}") from None


def make_expert(env: MultiArmEnv, seed: int | None = None):
    """The scripted expert of ``env``'s task; ``seed`` draws its per-episode variety."""
    _, expert_cls = _lookup(env.name)
    return expert_cls(np.random.default_rng(seed))


def run_controller_episode(env: MultiArmEnv, controller, seed: int) -> dict:
    """Run a scripted ``controller`` (``reset(env)``, ``act(env) -> actions``) for one episode from
    ``reset(seed=seed)``; returns the final metrics (``infos["arm0"]``)."""
    env.reset(seed=seed)
    controller.reset(env)
    infos = {}
    while env.agents:
        _, _, _, _, infos = env.step(controller.act(env))
    return infos["arm0"]


def run_expert_episode(env: MultiArmEnv, seed: int) -> dict:
    """Run ``env``'s expert for one episode from ``reset(seed=seed)``; returns the final metrics (``infos["arm0"]``)."""
    return run_controller_episode(env, make_expert(env, seed), seed)
