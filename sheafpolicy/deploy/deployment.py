"""``run_deployment``: K seeded episodes with one process per agent on this machine (loopback).

This process is the simulator. It starts one agent process per arm (``AgentProcesses``), waits
for each one's hello, runs the episodes (``Simulator``) with seeds ``seed + k`` as ``eval`` does,
applies the process faults at their control steps (``--kill``: SIGKILL, started again before the
next episode; ``--restart``: SIGKILL and a new process at once) while the link faults act in the
agents' transports, then stops every agent and collects its message counters.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from sheafpolicy.deploy.artifacts import read_deployment
from sheafpolicy.deploy.faults import ProcessFault, format_links, parse_links
from sheafpolicy.deploy.launcher import AgentProcesses, free_endpoints
from sheafpolicy.deploy.runtime import SIMULATOR
from sheafpolicy.deploy.simulator import PlanLog, Simulator
from sheafpolicy.deploy.transport import ZmqTransport
from sheafpolicy.evaluate.evaluator import EVAL_SEED
from sheafpolicy.evaluate.loading import make_env_for

__all__ = ["DeploymentResult", "describe_faults", "run_deployment"]


@dataclasses.dataclass
class DeploymentResult:
    rows: list[dict[str, Any]]  # one per episode, as eval's
    actions: list[np.ndarray]  # per episode, the executed actions [T, N, A]
    logs: list[PlanLog]  # every planning step
    counts: dict[str, dict[str, int]]  # per agent (and "sim"), the transport counters
    pids: list[int]  # every agent process started


def describe_faults(process_faults: list[ProcessFault], links: str | None, agents: list[str], edges: list[list[int]]) -> str:
    """One spec of the deployment's faults (``"none"`` without any), for each row's ``faults``."""
    parts = [str(f) for f in process_faults]
    link_spec = format_links(parse_links(links, agents, edges))
    parts += [f"link:{link_spec}"] if link_spec else []
    return ";".join(parts) or "none"


def _neighbours(agents: list[str], edges: list[list[int]]) -> dict[str, list[str]]:
    return {a: [agents[v] for v in sorted({v for u, v in edges if u == i} | {u for u, v in edges if v == i})]
            for i, a in enumerate(agents)}


def run_deployment(
    export_dir: str | Path,
    episodes: int,
    seed: int = EVAL_SEED,
    env: Any = None,
    env_overrides: dict[str, Any] | None = None,
    process_faults: list[ProcessFault] = (),
    links: str | None = None,
    round_deadline: float = 0.1,
    action_deadline: float = 2.0,
    rate: float = 0.0,
    launch: str = "fork",
    start_timeout: float = 180.0,
    progress: bool = True,
) -> DeploymentResult:
    """Run ``episodes`` episodes of the export in ``export_dir`` (module docstring). ``env``: an env
    to use instead of making the exported task's (with ``env_overrides``)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    spec = read_deployment(export_dir)
    agents, edges = list(spec["agents"]), spec["edges"]
    fault_text = describe_faults(list(process_faults), links, agents, edges)  # checks the link spec first
    if env is None:
        env = make_env_for(spec, **(env_overrides or {}))
    if list(env.possible_agents) != agents:
        raise ValueError(f"the env's agents {env.possible_agents} are not the exported agents {agents}")
    endpoints = free_endpoints([SIMULATOR, *agents])
    transport = ZmqTransport(SIMULATOR, endpoints[SIMULATOR], {a: endpoints[a] for a in agents}, accept=agents)
    sim = Simulator(transport, agents, spec["n_obs_steps"], spec["n_action_steps"], action_deadline, rate)
    rows, actions, logs = [], [], []
    try:
        with AgentProcesses(export_dir, endpoints, _neighbours(agents, edges), round_deadline, links, launch) as procs:
            for agent in agents:
                procs.start(agent)
            sim.wait_for_agents(agents, start_timeout, procs.check)

            def before_step(t: int) -> None:
                for fault in process_faults:
                    if fault.step == t:
                        procs.kill(fault.agent)
                        if fault.restart:
                            procs.start(fault.agent)

            for k in tqdm(range(episodes), desc="deploy", unit="episode", disable=not progress):
                down = [a for a in agents if not procs.alive(a)]
                for agent in down:  # killed in the last episode: every episode starts with every agent up
                    procs.start(agent)
                sim.absent |= set(down)
                sim.wait_for_agents(down, start_timeout, procs.check)
                row, executed, episode_logs = sim.run_episode(env, seed + k, before_step)
                rows.append({"episode": k, **row, "faults": fault_text})
                actions.append(executed)
                logs += episode_logs
            counts = sim.stop_agents([a for a in agents if procs.alive(a)], timeout=10.0)
            pids = list(procs.started)
    finally:
        transport.close()
    counts[SIMULATOR] = dict(transport.counts)
    return DeploymentResult(rows, actions, logs, counts, pids)
