"""The agent processes of a deployment on this machine: started, killed and stopped by their ids.

Two ways to start one, both running ``sheafpolicy agent``'s ``main`` in a process of its own:

- ``"fork"`` (default): forked from a fork server that imported torch and the runtime once
  (``multiprocessing``'s ``forkserver`` with a preload), so an agent starts in well under a second
  instead of paying torch's import (seconds, times N on shared cores) -- and a restarted agent
  rejoins quickly. The processes are as separate as exec'd ones: own interpreter state, own
  sockets, own pid.
- ``"exec"``: ``python -m sheafpolicy agent ...``, exactly what a robot runs.

Endpoints are loopback TCP ports chosen free by the OS (:func:`free_endpoints`).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["LAUNCH_MODES", "AgentProcesses", "free_endpoints"]

LAUNCH_MODES = ("fork", "exec")


def free_endpoints(names: list[str], host: str = "127.0.0.1") -> dict[str, str]:
    """``{name: "tcp://host:port"}`` with ports the OS reports free (all held open while choosing)."""
    held = []
    try:
        for _ in names:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.bind((host, 0))
            held.append(sock)
        return {name: f"tcp://{host}:{sock.getsockname()[1]}" for name, sock in zip(names, held)}
    finally:
        for sock in held:
            sock.close()


def _run_agent(argv: list[str]) -> None:
    from sheafpolicy.deploy.agent_cli import main

    sys.exit(main(argv))


class AgentProcesses:
    """``with AgentProcesses(export_dir, endpoints, neighbours, ...) as procs: procs.start("arm0")``;
    leaving the block stops every process still running (``stop``), by its pid."""

    def __init__(self, export_dir: str | Path, endpoints: dict[str, str], neighbours: dict[str, list[str]],
                 round_deadline: float, links: str | None = None, launch: str = "fork", idle_exit: float = 120.0):
        if launch not in LAUNCH_MODES:
            raise ValueError(f"launch must be one of {LAUNCH_MODES}, got {launch!r}")
        self.export_dir, self.endpoints, self.neighbours = Path(export_dir), endpoints, neighbours
        self.round_deadline, self.links, self.launch, self.idle_exit = round_deadline, links, launch, idle_exit
        self.running: dict[str, object] = {}
        self.started: list[int] = []  # every pid ever started
        if launch == "fork":
            self._context = multiprocessing.get_context("forkserver")
            self._context.set_forkserver_preload(["sheafpolicy.deploy.agent_cli"])

    def argv(self, name: str) -> list[str]:
        argv = ["--dir", str(self.export_dir / name), "--listen", self.endpoints[name],
                "--round-deadline-ms", f"{self.round_deadline * 1000:g}", "--idle-exit", f"{self.idle_exit:g}"]
        for peer in ["sim", *self.neighbours[name]]:
            argv += ["--connect", f"{peer}={self.endpoints[peer]}"]
        return argv + (["--link", self.links] if self.links else [])

    def start(self, name: str) -> int:
        if name in self.running and self.alive(name):
            raise RuntimeError(f"agent {name} is already running (pid {self.pid(name)})")
        if self.launch == "fork":
            process = self._context.Process(target=_run_agent, args=(self.argv(name),), name=f"agent-{name}")
            process.start()
        else:
            process = subprocess.Popen([sys.executable, "-m", "sheafpolicy", "agent", *self.argv(name)])
        self.running[name] = process
        self.started.append(process.pid)
        return process.pid

    def pid(self, name: str) -> int:
        return self.running[name].pid

    def alive(self, name: str) -> bool:
        process = self.running.get(name)
        if process is None:
            return False
        return process.is_alive() if self.launch == "fork" else process.poll() is None

    def check(self) -> None:
        """Raise ``RuntimeError`` if an agent's process has exited (it could not start: see its stderr)."""
        for name, process in self.running.items():
            code = process.exitcode if self.launch == "fork" else process.poll()
            if code is not None:
                raise RuntimeError(f"agent {name}'s process (pid {process.pid}) exited with status {code}")

    def _reap(self, name: str, timeout: float) -> bool:
        process = self.running[name]
        if self.launch == "fork":
            process.join(timeout)
            return process.exitcode is not None
        try:
            process.wait(timeout)
            return True
        except subprocess.TimeoutExpired:
            return False

    def _sigkill(self, name: str) -> None:
        try:
            os.kill(self.pid(name), signal.SIGKILL)
        except ProcessLookupError:  # it exited meanwhile
            pass

    def kill(self, name: str) -> None:
        """SIGKILL agent ``name``'s process (a crash: no goodbye) and reap it."""
        self._sigkill(name)
        self._reap(name, 10.0)
        del self.running[name]

    def stop(self, timeout: float = 10.0) -> None:
        """Wait up to ``timeout`` s for every process to exit (after a STOP), then kill the rest by pid."""
        end = time.monotonic() + timeout
        for name in list(self.running):
            if not self._reap(name, max(0.0, end - time.monotonic())):
                self._sigkill(name)
                self._reap(name, 10.0)
            del self.running[name]

    def __enter__(self) -> "AgentProcesses":
        return self

    def __exit__(self, *exc) -> None:
        self.stop(timeout=0.0 if exc[0] is not None else 10.0)
