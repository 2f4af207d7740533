"""Fault injection at evaluation: per-agent freeze, observation delay, message drop, consensus noise.

Spec grammar (``--faults``)::

    SPEC   := ENTRY (";" ENTRY)*
    ENTRY  := AGENT "=" FAULT ("," FAULT)*        AGENT := arm<i> | <i> | all
    FAULT  := freeze:START:LEN | delay:K | drop:P | noise:SIGMA

e.g. ``arm0=freeze:20:15;arm1=noise:0.1,drop:0.5``. Meaning, for the agent it names:

- ``freeze:START:LEN``: for control steps ``START <= t < START+LEN`` the arm holds still (its
  action is replaced by the env's hold-still action); its policy keeps running on what it sees.
- ``delay:K``: its observations arrive ``K`` control steps late (the first ``K`` steps see the
  first observation).
- ``drop:P``: each consensus-embedding message it receives is lost with probability ``P``;
  it then uses the last message it received from that neighbour (only methods that exchange
  messages, i.e. ``latenttom_sl``, are affected).
- ``noise:SIGMA``: Gaussian noise of std ``SIGMA`` on its consensus observation (``con/*``
  keys; images in [0, 1] units, clipped to the uint8 range).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Any

import numpy as np

__all__ = ["AgentFaults", "FaultInjector", "format_faults", "inactive_faults", "parse_faults"]

#: START, LEN and K count control steps; larger values cannot be meant (and overflow a delay buffer).
MAX_STEPS = 10**9
_FAULT_ARITY = {"freeze": 2, "delay": 1, "drop": 1, "noise": 1}
_FORMAT = "AGENT=FAULT[,FAULT...][;AGENT=...] with FAULT one of freeze:START:LEN, delay:K, drop:P, noise:SIGMA"


@dataclasses.dataclass(frozen=True)
class AgentFaults:
    """The faults of one agent; the defaults are no fault."""

    freeze_start: int = 0
    freeze_length: int = 0
    delay: int = 0
    drop: float = 0.0
    noise: float = 0.0

    def frozen(self, t: int) -> bool:
        return self.freeze_start <= t < self.freeze_start + self.freeze_length

    def __str__(self) -> str:
        parts = []
        if self.freeze_length:
            parts.append(f"freeze:{self.freeze_start}:{self.freeze_length}")
        if self.delay:
            parts.append(f"delay:{self.delay}")
        if self.drop:
            parts.append(f"drop:{self.drop:g}")
        if self.noise:
            parts.append(f"noise:{self.noise:g}")
        return ",".join(parts)


def _number(text: str, kind: type, what: str, entry: str) -> Any:
    try:
        value = kind(text)
    except ValueError:
        raise ValueError(f"fault {entry!r}: {what} must be {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if kind is int and value > MAX_STEPS:
        raise ValueError(f"fault {entry!r}: {what} counts control steps and must be <= {MAX_STEPS}, got {text}")
    return value


def _parse_fault(text: str, faults: dict[str, Any]) -> None:
    name, *args = text.strip().split(":")
    if name not in _FAULT_ARITY:
        raise ValueError(f"unknown fault {name!r} in {text!r}; expected {_FORMAT}")
    if len(args) != _FAULT_ARITY[name]:
        raise ValueError(f"fault {text!r}: {name} takes {_FAULT_ARITY[name]} argument(s) separated by ':'")
    if name in faults or (name == "freeze" and "freeze_length" in faults):
        raise ValueError(f"fault {name!r} given twice for the same agent")
    if name == "freeze":
        start, length = (_number(a, int, w, text) for a, w in zip(args, ("START", "LEN")))
        if start < 0 or length < 1:
            raise ValueError(f"fault {text!r}: need START >= 0 and LEN >= 1")
        faults["freeze_start"], faults["freeze_length"] = start, length
    elif name == "delay":
        k = _number(args[0], int, "K", text)
        if k < 0:
            raise ValueError(f"fault {text!r}: K must be >= 0")
        faults["delay"] = k
    elif name == "drop":
        p = _number(args[0], float, "P", text)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"fault {text!r}: P must lie in [0, 1]")
        faults["drop"] = p
    else:
        sigma = _number(args[0], float, "SIGMA", text)
        if not (sigma >= 0.0 and np.isfinite(sigma)):
            raise ValueError(f"fault {text!r}: SIGMA must be a finite number >= 0")
        faults["noise"] = sigma


def parse_faults(spec: str | None, agents: list[str]) -> dict[str, AgentFaults]:
    """Parse a fault spec into ``{agent: AgentFaults}`` for every agent in ``agents``."""
    plan = {agent: AgentFaults() for agent in agents}
    if spec is None or not spec.strip():
        return plan
    seen: set[str] = set()
    for entry in spec.split(";"):
        if not entry.strip():
            continue
        who, sep, what = entry.partition("=")
        who = who.strip()
        if not sep or not what.strip():
            raise ValueError(f"fault entry {entry!r} is not of the form {_FORMAT}")
        if who == "all":
            targets = list(agents)
        else:
            name = f"arm{who}" if who.isdigit() else who
            if name not in plan:
                raise ValueError(f"fault entry {entry!r}: unknown agent {who!r}; agents are {', '.join(agents)} (or 'all')")
            targets = [name]
        faults: dict[str, Any] = {}
        for item in what.split(","):
            _parse_fault(item, faults)
        for target in targets:
            if target in seen:
                raise ValueError(f"faults for {target} given twice in {spec!r}; list them in one entry")
            seen.add(target)
            plan[target] = AgentFaults(**faults)
    return plan


def inactive_faults(plan: dict[str, AgentFaults], max_steps: int) -> list[str]:
    """The faults of ``plan`` that cannot act in an episode of ``max_steps`` control steps
    (a freeze that starts after the last step, a delay as long as the episode)."""
    found = []
    for agent, faults in plan.items():
        if faults.freeze_length and faults.freeze_start >= max_steps:
            found.append(f"{agent}=freeze:{faults.freeze_start}:{faults.freeze_length} starts after the last step ({max_steps - 1})")
        if faults.delay >= max_steps:
            found.append(f"{agent}=delay:{faults.delay} is not shorter than the episode ({max_steps} steps)")
    return found


def format_faults(plan: dict[str, AgentFaults]) -> str:
    """The canonical spec of ``plan`` (``"none"`` when there is no fault)."""
    text = ";".join(f"{agent}={faults}" for agent, faults in plan.items() if str(faults))
    return text or "none"


class FaultInjector:
    """Applies a fault plan to one episode; ``rng`` makes noise and drops reproducible.

    Per control step ``t`` the rollout calls ``observe(obs)`` (what each agent sees),
    ``act(t, actions, hold)`` (what each arm executes) and, for every message ``sender ->
    receiver``, ``deliver(receiver)`` (whether it arrives).
    """

    def __init__(self, plan: dict[str, AgentFaults], rng: np.random.Generator):
        self.plan = plan
        self.rng = rng
        self._history: dict[str, deque] = {agent: deque(maxlen=f.delay + 1) for agent, f in plan.items()}

    def _noisy(self, obs: dict[str, np.ndarray], sigma: float) -> dict[str, np.ndarray]:
        out = dict(obs)
        for key, value in obs.items():
            if not key.startswith("con/"):
                continue
            if value.dtype == np.uint8:
                noise = self.rng.normal(0.0, sigma * 255.0, value.shape)
                out[key] = np.clip(value.astype(np.float64) + noise, 0, 255).astype(np.uint8)
            else:
                out[key] = (value + self.rng.normal(0.0, sigma, value.shape)).astype(value.dtype)
        return out

    def observe(self, obs: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
        """Noise on the consensus view, then the delay buffer; returns what each agent sees."""
        seen = {}
        for agent, agent_obs in obs.items():
            faults = self.plan[agent]
            if faults.noise > 0:
                agent_obs = self._noisy(agent_obs, faults.noise)
            history = self._history[agent]
            history.append(agent_obs)
            seen[agent] = history[0]  # K steps old once the buffer is full, else the first frame
        return seen

    def act(self, t: int, actions: dict[str, np.ndarray], hold: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Replace the actions of arms frozen at step ``t`` by their hold-still action."""
        return {agent: (hold[agent] if self.plan[agent].frozen(t) else a) for agent, a in actions.items()}

    def deliver(self, receiver: str) -> bool:
        """Whether one message to ``receiver`` arrives (drawn with its drop probability)."""
        p = self.plan[receiver].drop
        return p <= 0.0 or bool(self.rng.random() >= p)

    @property
    def drops_messages(self) -> bool:
        return any(f.drop > 0 for f in self.plan.values())
