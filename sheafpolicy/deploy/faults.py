"""Real faults of a deployment: killed and restarted agent processes, and faulty links.

Grammar::

    --kill AGENT@step=T        the agent's process is killed (SIGKILL) before control step T of
                               every episode; it is started again before the next episode
    --restart AGENT@step=T     the same kill, then a fresh process is started at once; it rejoins
                               at the first control step after it is up
    --link SPEC                SPEC := LINK (";" LINK)*   LINK := A "-" B "=" FAULT ("," FAULT)*
                               FAULT := delay:<ms>ms | delay:<s>s | drop:P

e.g. ``--link "arm0-arm1=delay:50ms,drop:0.3"``. A link fault acts in the transport of both ends
on what they send over that graph edge (``ZmqTransport``): each consensus message is lost with
probability ``P`` (drawn per message from a generator seeded by the episode seed and the
ordered pair) and the others leave ``delay`` later. A link must be an edge of the agent graph:
only neighbours exchange messages.
"""

from __future__ import annotations

import dataclasses
import math
import re

__all__ = ["LinkFault", "ProcessFault", "format_links", "parse_links", "parse_process_faults"]

_LINK_FORMAT = 'A-B=FAULT[,FAULT...][;A-B=...] with FAULT one of delay:<ms>ms, delay:<s>s, drop:P'


@dataclasses.dataclass(frozen=True)
class LinkFault:
    """What one graph edge does to every consensus message over it (both directions)."""

    delay: float = 0.0  # seconds
    drop: float = 0.0  # probability

    def __str__(self) -> str:
        parts = [f"delay:{self.delay * 1000:g}ms"] if self.delay else []
        return ",".join(parts + ([f"drop:{self.drop:g}"] if self.drop else []))


@dataclasses.dataclass(frozen=True)
class ProcessFault:
    """Agent ``agent``'s process is killed before control step ``step``; ``restart``: started again at once."""

    agent: str
    step: int
    restart: bool = False

    def __str__(self) -> str:
        return f"{'restart' if self.restart else 'kill'}:{self.agent}@step={self.step}"


def _delay(text: str, entry: str) -> float:
    match = re.fullmatch(r"([0-9]*\.?[0-9]+)(ms|s)", text.strip())
    if not match:
        raise ValueError(f"link fault {entry!r}: delay must be a number with a unit, e.g. delay:50ms or delay:0.05s")
    value = float(match.group(1)) / (1000.0 if match.group(2) == "ms" else 1.0)
    if not math.isfinite(value) or value > 60.0:
        raise ValueError(f"link fault {entry!r}: delay must be at most 60 s")
    return value


def parse_links(spec: str | None, agents: list[str], edges: list[list[int]]) -> dict[tuple[str, str], LinkFault]:
    """``{(a, b): LinkFault}`` for each link of ``spec`` (``a`` before ``b`` in ``agents``); a link that
    is not an edge of ``edges`` (pairs of agent indices) is refused."""
    if spec is None or not spec.strip():
        return {}
    graph = {tuple(sorted(e)) for e in edges}
    links: dict[tuple[str, str], LinkFault] = {}
    for entry in filter(str.strip, spec.split(";")):
        pair, sep, what = entry.partition("=")
        ends = [x.strip() for x in pair.split("-")]
        if not sep or len(ends) != 2 or not what.strip():
            raise ValueError(f"link fault {entry!r} is not of the form {_LINK_FORMAT}")
        unknown = [x for x in ends if x not in agents]
        if unknown:
            raise ValueError(f"link fault {entry!r}: unknown agent {unknown[0]!r}; agents are {', '.join(agents)}")
        i, j = sorted(agents.index(x) for x in ends)
        if (i, j) not in graph:
            raise ValueError(f"link fault {entry!r}: {agents[i]} and {agents[j]} are not neighbours in the agent graph, "
                             "so no message travels between them")
        key = (agents[i], agents[j])
        if key in links:
            raise ValueError(f"link {key[0]}-{key[1]} given twice in {spec!r}; list its faults in one entry")
        fields: dict[str, float] = {}
        for item in what.split(","):
            name, _, arg = item.strip().partition(":")
            if name not in ("delay", "drop") or not arg:
                raise ValueError(f"link fault {entry!r}: unknown fault {item.strip()!r}; expected {_LINK_FORMAT}")
            if name in fields:
                raise ValueError(f"link fault {entry!r}: {name} given twice")
            if name == "delay":
                fields["delay"] = _delay(arg, entry)
            else:
                try:
                    fields["drop"] = float(arg)
                except ValueError:
                    raise ValueError(f"link fault {entry!r}: P must be a number, got {arg!r}") from None
                if not 0.0 <= fields["drop"] <= 1.0:
                    raise ValueError(f"link fault {entry!r}: P must lie in [0, 1]")
        links[key] = LinkFault(**fields)
    return links


def format_links(links: dict[tuple[str, str], LinkFault]) -> str:
    """The canonical spec of ``links`` (``""`` for none)."""
    return ";".join(f"{a}-{b}={fault}" for (a, b), fault in sorted(links.items()) if str(fault))


def parse_process_faults(kills: list[str], restarts: list[str], agents: list[str]) -> list[ProcessFault]:
    """``["arm1@step=20"]`` lists of ``--kill`` and ``--restart`` -> faults sorted by step; one per agent."""
    faults = []
    for items, restart in ((kills, False), (restarts, True)):
        flag = "--restart" if restart else "--kill"
        for item in items:
            match = re.fullmatch(r"\s*([^@\s]+)@step=(\d+)\s*", item)
            if not match:
                raise ValueError(f"{flag} {item!r} is not of the form AGENT@step=T (e.g. arm1@step=20)")
            agent, step = match.group(1), int(match.group(2))
            if agent not in agents:
                raise ValueError(f"{flag} {item!r}: unknown agent {agent!r}; agents are {', '.join(agents)}")
            faults.append(ProcessFault(agent, step, restart))
    seen = [f.agent for f in faults]
    twice = sorted({a for a in seen if seen.count(a) > 1})
    if twice:
        raise ValueError(f"agent {twice[0]} has more than one --kill/--restart; give each agent one")
    return sorted(faults, key=lambda f: (f.step, f.agent))
