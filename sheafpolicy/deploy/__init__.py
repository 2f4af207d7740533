"""Decentralized deployment: one process per robot, consensus messages only to graph neighbours.

The layer sits beside ``evaluate`` (its simulator side makes envs; its agent side needs only the
policy layer, torch and ZeroMQ). Modules: ``messages`` (the wire format), ``transport`` (the
``Transport`` interface and ``ZmqTransport``), ``faults`` (killed/restarted processes, faulty
links), ``artifacts`` (per-agent folders), ``export`` / ``agent_cli`` / ``cli`` (the ``export``,
``agent`` and ``deploy`` sub-commands), ``runtime`` (one robot's loop), ``simulator`` (the env's
side), ``launcher`` (agent processes on this machine) and ``deployment`` (``run_deployment``).
See docs/deploy.md. Nothing is imported here, so a robot's process loads only what it uses.
"""
