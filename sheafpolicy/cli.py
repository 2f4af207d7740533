"""The ``sheafpolicy`` command line: one entry point, each sub-command in its own layer."""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

#: sub-command -> ("module", "description"); each module exposes ``main(argv) -> int``.
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("sheafpolicy.data.collect", "run a scripted expert and write a zarr dataset"),
    "train": ("sheafpolicy.evaluate.train_command", "train a policy on a zarr dataset (optional periodic rollouts)"),
    "eval": ("sheafpolicy.evaluate.cli", "evaluate a trained policy with seeded rollouts"),
    "demo": ("sheafpolicy.evaluate.demo", "the main job on an embedded default"),
    "reproduce": ("sheafpolicy.evaluate.reproduce", "the paper's protocol for one task"),
    "sweep": ("sheafpolicy.evaluate.sweep", "success and cost against the number of arms, per method and graph"),
    "export": ("sheafpolicy.deploy.export", "write one folder per agent (its own weights and settings) for deployment"),
    "agent": ("sheafpolicy.deploy.agent_cli", "one robot's policy process: own observations in, actions out"),
    "deploy": ("sheafpolicy.deploy.cli", "episodes with one process per agent over a real transport (loopback)"),
}


def _one_line(command: str):
    """``warnings.showwarning`` for a sub-command: ``sheafpolicy <command>: warning: <message>`` on stderr."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        kind = "" if category is UserWarning else f" ({category.__name__})"
        print(f"sheafpolicy {command}: warning{kind}: {' '.join(str(message).split())}", file=sys.stderr)

    return show


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="sheafpolicy", description=__doc__)
    parser.add_argument("command", choices=sorted(COMMANDS), help="sub-command")
    width = max(map(len, COMMANDS))
    parser.epilog = "\n".join(f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items())
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    args = parser.parse_args(argv[:1])
    warnings.showwarning = _one_line(args.command)
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
