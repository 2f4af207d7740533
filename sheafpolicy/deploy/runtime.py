r"""``AgentRuntime``: one robot's process -- its own observations in, its action chunks out, consensus
embeddings exchanged with its graph neighbours only.

Per control step ``t`` (an ``OBSERVATION`` packet from the simulator: the agent's own observation)::

    history <- last n_obs_steps observations (the first one repeated at an episode's start)
    if t % n_action_steps == 0 (a planning step; every agent plans at the same steps):
        h_ego, h_con = encode(history)
        w = consensus_weight(h_con)                       # 1 - c_u, or None
        for r in range(rounds):                           # latenttom_sl's SL rounds
            send h_con to every neighbour, tagged (episode, t, r)
            wait until every neighbour's (t, r) message is in, or the round's deadline passes
            h_con <- consensus_step(h_con, {v: last message received from v}, w)
        chunk = act(history, h_con, h_ego, noise)         # [n_action_steps, A]
        send chunk (+ timings) to the simulator

"Last message received from v" is the newest message from ``v`` tagged ``(t', r') <= (t, r)``:
this round's, else an earlier one (a late or lost message), kept across rounds and control
steps and forgotten at an episode's start -- the in-process ``message_hook`` semantics of
``LatentToMPolicy.exchange``; a neighbour never heard from is skipped. Messages of later rounds
wait for their round, and so do messages of the next episode (a neighbour may start it before
this agent's first observation of it arrives); those of a past episode are dropped as stale when
an episode starts, one with the wrong key, shape or dtype at once (``bad_shape``), all counted.

The sampling noise reproduces the evaluator's (``sheafpolicy.evaluate.rollout``): a generator
seeded with the episode's seed draws, at each planning step, ``randn(1, horizon, A_a)`` for every
agent ``a`` in order; this agent keeps its own. A process that starts mid-episode (a restart)
plans at once, alone (no rounds: its neighbours are not in one), skipping the draws of the
planning steps it missed, and is back on the common schedule at the next planning step.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import numpy as np
import torch

from sheafpolicy.deploy.messages import Kind, Message
from sheafpolicy.deploy.transport import COUNTERS, Transport
from sheafpolicy.nn.normalizer import is_image_key
from sheafpolicy.policy.agent import AgentPolicy

__all__ = ["SIMULATOR", "AgentRuntime", "observation_dtype"]

#: the simulator's (or robot driver's) name on the transport
SIMULATOR = "sim"


def observation_dtype(key: str) -> np.dtype:
    """What an observation key travels as: images ``uint8 [H, W, 3]``, low-dim keys ``float32 [D]``."""
    return np.dtype("u1") if is_image_key(key) else np.dtype("<f4")


class AgentRuntime:
    """Serve one agent (``load_agent``'s policy and spec) over ``transport`` until the simulator stops it."""

    def __init__(self, agent: AgentPolicy, spec: dict[str, Any], transport: Transport, round_deadline: float):
        cfg = agent.cfg
        self.agent, self.transport, self.round_deadline = agent, transport, float(round_deadline)
        self.name, self.neighbours = agent.name, list(spec["neighbours"])
        self.rounds = int(spec["sl"]["rounds"])
        self.window, self.k = cfg.n_obs_steps, cfg.n_action_steps
        self.obs_shapes = {key: tuple(shape) for key, shape in cfg.obs_shapes[self.name].items()}
        self.h_shapes = {v: (1, int(spec["stalks"]["con"][v])) for v in self.neighbours}
        self.noise_shapes = [(a, (1, cfg.horizon, cfg.action_dims[a])) for a in cfg.agents]
        self.deferred: deque[list[Message]] = deque()
        self.episode: int | None = None
        self._reset(None)

    # ------------------------------------------------------------------ episode state
    def _reset(self, seed: int | None) -> None:
        kept = {v: {} for v in self.neighbours}  # {neighbour: {(episode, step, round): h}}, this episode's only
        for v, messages in getattr(self, "received", kept).items():
            kept[v] = {key: h for key, h in messages.items() if key[0] == seed}
            self.transport.count("stale", sum(key[0] not in (seed, self.episode) for key in messages))
        self.received: dict[str, dict[tuple[int, int, int], np.ndarray]] = kept
        self.episode = seed
        self.history: deque[dict[str, np.ndarray]] = deque(maxlen=self.window)
        self.generator = torch.Generator().manual_seed(seed if seed is not None else 0)
        self.draws = 0  # planning steps whose noise the generator has drawn
        self.covered_until = -1  # the last control step the newest chunk covers
        if seed is not None:
            self.transport.start_episode(seed)

    def _noise(self, plan: int) -> torch.Tensor:
        """This agent's initial sample for the episode's ``plan``-th planning step (module docstring)."""
        own = None
        while self.draws <= plan:
            for agent, shape in self.noise_shapes:
                x = torch.randn(shape, generator=self.generator)
                own = x if agent == self.name else own
            self.draws += 1
        return own

    # ------------------------------------------------------------------ messages
    def _consensus_message(self, packet: list[Message]) -> None:
        m = packet[0]
        if m.sender not in self.received:
            self.transport.count("not_neighbour")
        elif len(packet) != 1 or m.key != "h_con" or m.array.dtype != np.float32 or m.array.shape != self.h_shapes[m.sender]:
            self.transport.count("bad_shape")
        else:
            self.received[m.sender][(m.episode, m.step, m.round)] = m.array.copy()

    def _handle(self, packet: list[Message], planning: bool) -> bool:
        """Dispatch one packet; False once told to stop. While ``planning``, observations and stops wait."""
        kind, sender = packet[0].kind, packet[0].sender
        if kind == Kind.CONSENSUS:
            self._consensus_message(packet)
        elif kind in (Kind.OBSERVATION, Kind.STOP) and sender == SIMULATOR:
            if planning:
                self.deferred.append(packet)
            elif kind == Kind.STOP:
                counts = np.array([self.transport.counts[c] for c in COUNTERS], dtype=np.int64)
                self.transport.send(SIMULATOR, [Message(Kind.REPORT, self.name, SIMULATOR, "counts", counts)])
                return False
            else:
                self._observe(packet)
        else:
            self.transport.count("not_neighbour")  # a kind this sender may not send to an agent
        return True

    def _latest(self, step: int, rnd: int) -> dict[str, torch.Tensor]:
        """Per neighbour, its newest message of this episode tagged ``<= (step, rnd)``; older ones are forgotten."""
        out = {}
        for v, messages in self.received.items():
            due = [key for key in messages if key[0] == self.episode and key[1:] <= (step, rnd)]
            if due:
                newest = max(due)
                for key in due:
                    if key != newest:
                        del messages[key]
                out[v] = torch.from_numpy(messages[newest])
        return out

    def _wait_round(self, step: int, rnd: int, deadline: float) -> None:
        while any((self.episode, step, rnd) not in self.received[v] for v in self.neighbours):
            remaining = deadline - time.monotonic()
            packet = self.transport.recv(remaining) if remaining > 0 else None
            if packet is None:
                return
            self._handle(packet, planning=True)

    # ------------------------------------------------------------------ one control step
    def _observe(self, packet: list[Message]) -> None:
        frame = {m.key: m.array for m in packet}
        m = packet[0]
        ok = (set(frame) == set(self.obs_shapes) and len(frame) == len(packet)
              and all(frame[k].shape == s and frame[k].dtype == observation_dtype(k) for k, s in self.obs_shapes.items())
              and all(x.episode == m.episode and x.step == m.step for x in packet))
        if not ok:
            self.transport.count("bad_shape")
            return
        if m.episode != self.episode or m.step == 0:
            self._reset(m.episode)
        if not self.history:
            self.history.extend([frame] * self.window)
        else:
            self.history.append(frame)
        scheduled = m.step % self.k == 0
        if scheduled or m.step > self.covered_until:
            self._plan(m.step, alone=not scheduled)

    @torch.no_grad()
    def _plan(self, step: int, alone: bool) -> None:
        start = time.perf_counter()
        obs = {key: torch.from_numpy(np.stack([f[key] for f in self.history]))[None] for key in self.obs_shapes}
        h_ego, h_con = self.agent.encode(obs)
        encoded = time.perf_counter()
        sent = (self.transport.counts["sent_bytes"], self.transport.counts["sent_packets"])
        if self.rounds:
            h_con = self._rounds(h_con, step, alone)
        exchanged = time.perf_counter()
        traffic = np.array([self.transport.counts["sent_bytes"] - sent[0], self.transport.counts["sent_packets"] - sent[1]], np.int64)
        chunk = self.agent.act(obs, h_con=h_con, h_ego=h_ego, noise=self._noise(step // self.k))[0]
        done = time.perf_counter()
        self.covered_until = step + self.k - 1
        timing = np.array([encoded - start, exchanged - encoded, done - exchanged, done - start], np.float64)
        tag = dict(episode=self.episode, step=step)
        self.transport.send(SIMULATOR, [
            Message(Kind.CHUNK, self.name, SIMULATOR, "action", chunk.numpy().astype(np.float32), **tag),
            Message(Kind.CHUNK, self.name, SIMULATOR, "timing", timing, **tag),
            Message(Kind.CHUNK, self.name, SIMULATOR, "traffic", traffic, **tag),
        ])

    def _rounds(self, h: torch.Tensor, step: int, alone: bool) -> torch.Tensor:
        weight = self.agent.consensus_weight(h)
        for rnd in range(self.rounds):
            if not alone:
                payload = h.numpy().astype(np.float32)
                for v in self.neighbours:
                    self.transport.send(v, [Message(Kind.CONSENSUS, self.name, v, "h_con", payload,
                                                    episode=self.episode, step=step, round=rnd)])
                self._wait_round(step, rnd, time.monotonic() + self.round_deadline)
            h = self.agent.consensus_step(h, self._latest(step, rnd), weight)
        return h

    # ------------------------------------------------------------------ the loop
    def connect(self, timeout: float) -> None:
        """Wait for the links to the neighbours (at most ``timeout`` s, then go on: they may be down)
        and to the simulator, then say hello."""
        end = time.monotonic() + timeout
        for peer in self.neighbours:
            self.transport.wait_connected(peer, max(0.0, end - time.monotonic()))
        if not self.transport.wait_connected(SIMULATOR, max(0.0, end - time.monotonic())) or not self.transport.send(
                SIMULATOR, [Message(Kind.HELLO, self.name, SIMULATOR, "hello", np.zeros(0, np.float32))]):
            raise TimeoutError(f"{self.name}: the simulator did not answer within {timeout:g} s")

    def serve(self, idle_exit: float | None = None) -> dict[str, int]:
        """Handle packets until a STOP (or ``idle_exit`` seconds without any); returns the counters."""
        while True:
            packet = self.deferred.popleft() if self.deferred else self.transport.recv(idle_exit)
            if packet is None or not self._handle(packet, planning=False):
                return dict(self.transport.counts)
