"""``sheafpolicy agent``: one robot's policy process (``AgentRuntime`` over ZeroMQ).

    sheafpolicy agent --dir DIR/arm0 --listen tcp://0.0.0.0:5601 \\
        --connect sim=tcp://10.0.0.1:5600 --connect arm1=tcp://10.0.0.3:5602 [--round-deadline-ms 100]

It binds ``--listen`` (its inbox), connects to the simulator (or the robot's driver, named
``sim``) and to each graph neighbour named in ``agent.json`` (every one needs a ``--connect``;
any other name is refused), takes packets only from those, and serves control steps until the
simulator says stop. ``--link`` injects link faults on what it sends (``sheafpolicy.deploy.faults``).
It needs the agent folder and torch: no env, no dataset.
"""

from __future__ import annotations

import argparse
import sys

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.deploy.artifacts import load_agent
from sheafpolicy.deploy.faults import parse_links
from sheafpolicy.deploy.runtime import SIMULATOR, AgentRuntime
from sheafpolicy.deploy.transport import ZmqTransport

__all__ = ["main", "parse_connect"]

#: per-round wait for the neighbours' consensus messages (docs/deploy.md: loopback rounds take < 1 ms)
ROUND_DEADLINE_MS = 100.0


def parse_connect(items: list[str], allowed: list[str]) -> dict[str, str]:
    """``["sim=tcp://...", "arm1=tcp://..."]`` -> ``{name: endpoint}``; names must be in ``allowed``."""
    peers = {}
    for item in items:
        name, sep, endpoint = item.partition("=")
        name, endpoint = name.strip(), endpoint.strip()
        if not sep or not name or "://" not in endpoint:
            raise ValueError(f"--connect {item!r} is not of the form NAME=tcp://HOST:PORT")
        if name not in allowed:
            raise ValueError(f"--connect {item!r}: {name} is neither the simulator ({SIMULATOR!r}) nor a graph neighbour "
                             f"(neighbours: {', '.join(allowed[1:]) or 'none'})")
        if name in peers:
            raise ValueError(f"--connect names {name} twice")
        peers[name] = endpoint
    missing = [n for n in allowed if n not in peers]
    if missing:
        raise ValueError(f"--connect lacks {', '.join(missing)} (the simulator and every graph neighbour need an endpoint)")
    return peers


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sheafpolicy agent", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", required=True, help="the agent's folder (written by `sheafpolicy export`)")
    parser.add_argument("--listen", required=True, help="this agent's endpoint, e.g. tcp://0.0.0.0:5601")
    parser.add_argument("--connect", action="append", default=[], metavar="NAME=ENDPOINT",
                        help="the simulator (sim=...) and each graph neighbour (arm1=...)")
    parser.add_argument("--round-deadline-ms", type=float, default=ROUND_DEADLINE_MS,
                        help=f"how long one SL round waits for the neighbours' messages (default {ROUND_DEADLINE_MS:g})")
    parser.add_argument("--link", default=None, help="link faults on what this agent sends, e.g. 'arm0-arm1=delay:50ms,drop:0.3'")
    parser.add_argument("--connect-timeout", type=float, default=60.0, help="seconds to wait for the links at start-up")
    parser.add_argument("--idle-exit", type=float, default=None,
                        help="exit after this many seconds without any packet (default: wait for the simulator forever)")
    return parser


def main(argv: list[str] | None = None) -> int:
    import torch

    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)  # batch-1 inference; several agents may share a machine's cores
    transport = None
    try:
        if not args.round_deadline_ms > 0:
            raise ValueError(f"--round-deadline-ms must be > 0, got {args.round_deadline_ms:g}")
        agent, spec = load_agent(args.dir)
        peers = parse_connect(args.connect, [SIMULATOR, *spec["neighbours"]])
        links = parse_links(args.link, agent.cfg.agents, agent.cfg.edges)
        mine = {(b if a == agent.name else a): fault for (a, b), fault in links.items() if agent.name in (a, b)}
        transport = ZmqTransport(agent.name, args.listen, peers, accept=peers, links=mine)
        runtime = AgentRuntime(agent, spec, transport, args.round_deadline_ms / 1000.0)
        runtime.connect(args.connect_timeout)
        runtime.serve(args.idle_exit)
    except (*USER_ERRORS, TimeoutError) as exc:
        return report("agent", exc)
    finally:
        if transport is not None:
            transport.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
