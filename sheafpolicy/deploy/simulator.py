r"""``Simulator``: the env's side of a deployment -- each arm's own observation out, action chunks back.

Per control step ``t`` of an episode (seed ``s``)::

    send agent a its own observation obs_t[a] (nothing of the others'), for every a
    if t % n_action_steps == 0:   wait for a chunk tagged (s, t) from every present agent,
                                  until the action deadline; who missed it is absent from now on
    action_t[a] = the newest chunk's action for step t, or a's hold-still action if none
    env.step(action_t)

An absent agent (killed, crashed, too slow) is not waited for; its arm holds until a chunk of its
arrives (one it planned alone after a restart), and it is present again once it says hello. The
episode's row is the evaluator's (``EpisodeRun.result``: the env's metrics, steps, outcome), so
``deploy`` writes the same ``episodes.csv`` as ``eval``. Each planning step is logged: latency
(observation out -> every present agent's chunk back), the agents' own timings (encode, SL
rounds, act) and the bytes that crossed the transports for that step.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from sheafpolicy.deploy.messages import Kind, Message
from sheafpolicy.deploy.runtime import SIMULATOR, observation_dtype
from sheafpolicy.deploy.transport import COUNTERS, Transport
from sheafpolicy.evaluate.rollout import EpisodeRun, hold_action

__all__ = ["PlanLog", "Simulator"]


@dataclasses.dataclass
class PlanLog:
    """One planning step: ``latency`` in s (nan if an agent missed the deadline), per agent its
    ``(encode, rounds, act, total)`` seconds, the bytes sent for it (observations, chunks,
    consensus messages), who missed the deadline and who is absent after it (not waited for)."""

    episode: int
    step: int
    latency: float
    timings: dict[str, tuple[float, ...]]
    bytes: int
    missing: tuple[str, ...]
    absent: tuple[str, ...]


class Simulator:
    """Drive ``env`` episodes for the agents ``agents`` reached over ``transport`` (module docstring)."""

    def __init__(self, transport: Transport, agents: list[str], n_obs_steps: int, n_action_steps: int,
                 action_deadline: float, rate: float = 0.0):
        self.transport, self.agents = transport, list(agents)
        self.n_obs_steps, self.k = n_obs_steps, n_action_steps
        self.action_deadline, self.period = float(action_deadline), (1.0 / rate if rate > 0 else 0.0)
        self.absent: set[str] = set(self.agents)  # present once they say hello
        self.reports: dict[str, dict[str, int]] = {}
        self._chunks: dict[str, dict[int, np.ndarray]] = {}
        self._answers: dict[str, tuple[tuple[float, ...], int]] = {}
        self._episode, self._step, self._action_dims = 0, -1, {}

    # ------------------------------------------------------------------ packets
    def _handle(self, packet: list[Message]) -> None:
        m = packet[0]
        if m.sender not in self.agents:
            self.transport.count("not_neighbour")
        elif m.kind == Kind.HELLO:  # it is up; observations go out once our link to it is up too
            if self.transport.wait_connected(m.sender, self.action_deadline):
                self.absent.discard(m.sender)
        elif m.kind == Kind.REPORT:
            self.reports[m.sender] = dict(zip(COUNTERS, (int(x) for x in m.array)))
        elif m.kind == Kind.CHUNK:
            self._chunk(m.sender, {x.key: x for x in packet})
        else:
            self.transport.count("not_neighbour")

    def _chunk(self, agent: str, parts: dict[str, Message]) -> None:
        action = parts.get("action")
        shape = (self.k, self._action_dims.get(agent, -1))
        if (set(parts) != {"action", "timing", "traffic"} or action.array.dtype != np.float32 or action.array.shape != shape
                or parts["timing"].array.shape != (4,) or parts["traffic"].array.shape != (2,)):
            self.transport.count("bad_shape")
            return
        if action.episode != self._episode:
            self.transport.count("stale")
            return
        queue = self._chunks[agent]
        for i in range(self.k):
            if action.step + i >= self._step:
                queue[action.step + i] = action.array[i]
        self.absent.discard(agent)
        if action.step == self._step:
            self._answers[agent] = (tuple(float(x) for x in parts["timing"].array), int(parts["traffic"].array[0]))

    def _drain(self) -> None:
        while (packet := self.transport.recv(0.0)) is not None:
            self._handle(packet)

    def _wait(self, agents: set[str], deadline: float) -> set[str]:
        """Wait until ``agents`` answered the current step (or the deadline); returns who did not."""
        while agents - set(self._answers):
            remaining = deadline - time.perf_counter()
            packet = self.transport.recv(remaining) if remaining > 0 else None
            if packet is None:
                break
            self._handle(packet)
        return agents - set(self._answers)

    def wait_for_agents(self, agents: list[str], timeout: float, check: Callable[[], None] | None = None) -> None:
        """Block until each of ``agents`` said hello; ``TimeoutError`` naming who did not. ``check()``
        runs twice a second meanwhile (it raises if an agent's process died)."""
        end = time.monotonic() + timeout
        while set(agents) & self.absent and time.monotonic() < end:
            packet = self.transport.recv(min(0.5, end - time.monotonic()))
            if packet is not None:
                self._handle(packet)
            if check is not None:
                check()
        late = sorted(set(agents) & self.absent)
        if late:
            raise TimeoutError(f"agents {', '.join(late)} did not start within {timeout:g} s")

    # ------------------------------------------------------------------ episodes
    def _observation(self, agent: str, obs: dict[str, np.ndarray]) -> list[Message]:
        return [Message(Kind.OBSERVATION, SIMULATOR, agent, key, np.asarray(x, dtype=observation_dtype(key)),
                        episode=self._episode, step=self._step) for key, x in obs.items()]

    def run_episode(self, env: Any, seed: int, before_step: Callable[[int], None] | None = None
                    ) -> tuple[dict[str, Any], np.ndarray, list[PlanLog]]:
        """One episode; returns ``(row, executed actions [T, N, A], planning-step logs)``.
        ``before_step(t)`` runs before each control step's observations go out (faults)."""
        run = EpisodeRun(env, seed, self.n_obs_steps, self.k)
        self._episode, self._chunks = seed, {a: {} for a in self.agents}
        self._action_dims = {a: int(np.prod(env.action_space(a).shape)) for a in self.agents}
        executed, logs = [], []
        tick = time.monotonic()
        while not run.done:
            self._step = t = run.t
            self._answers = {}
            if before_step is not None:
                before_step(t)
            self._drain()
            start = time.perf_counter()
            sent, received = self.transport.counts["sent_bytes"], self.transport.counts["received_bytes"]
            for agent in self.agents:
                self.transport.send(agent, self._observation(agent, run.obs[agent]))
            if t % self.k == 0:
                missing = self._wait({a for a in self.agents if a not in self.absent}, start + self.action_deadline)
                latency = time.perf_counter() - start if not missing else math.nan
                self.absent |= missing
                traffic = (self.transport.counts["sent_bytes"] - sent + self.transport.counts["received_bytes"] - received
                           + sum(consensus for _, consensus in self._answers.values()))
                logs.append(PlanLog(seed, t, latency, {a: timing for a, (timing, _) in self._answers.items()},
                                    traffic, tuple(sorted(missing)), tuple(sorted(self.absent))))
            actions = {a: self._chunks[a].pop(t) if t in self._chunks[a] else hold_action(env, a) for a in self.agents}
            for queue in self._chunks.values():
                for old in [s for s in queue if s <= t]:
                    del queue[old]
            executed.append(np.stack([np.asarray(actions[a], np.float32) for a in self.agents]))
            run.queue = [actions]
            run.step()
            if self.period:  # a fixed rate; a step that overran is not made up for by rushing the next ones
                tick = max(tick + self.period, time.monotonic())
                time.sleep(max(0.0, tick - time.monotonic()))
        row, _ = run.result()
        return row, np.stack(executed), logs

    def stop_agents(self, agents: list[str], timeout: float) -> dict[str, dict[str, int]]:
        """Tell ``agents`` to stop and collect their counters (those that answer within ``timeout``)."""
        for agent in agents:
            self.transport.send(agent, [Message(Kind.STOP, SIMULATOR, agent, "stop", np.zeros(0, np.float32))])
        end = time.monotonic() + timeout
        while set(agents) - set(self.reports) and time.monotonic() < end:
            packet = self.transport.recv(end - time.monotonic())
            if packet is not None:
                self._handle(packet)
        return {a: self.reports[a] for a in agents if a in self.reports}
