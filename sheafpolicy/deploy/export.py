"""``sheafpolicy export``: a trained run -> one folder per agent (``sheafpolicy.deploy.artifacts``).

    sheafpolicy export --ckpt runs/lt --out deploy/lt [--no-ema] [--sl [--sl-eta auto|ETA]]

``--ckpt`` is a run directory (its newest checkpoint) or a checkpoint directory; the EMA weights
are exported unless ``--no-ema`` (as ``eval``). ``--sl`` exports a ``latenttom`` run as
``latenttom_sl`` (its agents run the SL rounds; the two methods train identically, as ``eval --sl``),
``--sl-eta`` with another SL step than the run's (``auto``: the whole sheaf's stable step, resolved
to a number before the agents are split, since an agent holds only its own edges). The export is written into a temporary sibling
directory and moved into place at once, so ``--out`` holds a complete export or none; an
existing ``--out`` is replaced only if it is an earlier export (``deployment.json``) or empty.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.deploy.artifacts import DEPLOYMENT_JSON, FORMAT, write_agent
from sheafpolicy.evaluate.cli import parse_sl_eta

__all__ = ["export_agents", "main"]


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(20, "Not a directory", str(out))
    if out.is_dir() and any(out.iterdir()) and not (out / DEPLOYMENT_JSON).is_file():
        raise ValueError(f"--out {out} is not empty and holds no export ({DEPLOYMENT_JSON}); use another --out")


def export_agents(checkpoint: str | Path, out: str | Path, use_ema: bool = True,
                  consensus_at_inference: bool = False, sl_eta: float | str | None = None) -> list[Path]:
    """Write the export of ``checkpoint`` to ``out``; returns the agent folders. ``consensus_at_inference``:
    a ``latenttom`` run exported as ``latenttom_sl`` (:func:`~sheafpolicy.train.build.with_consensus_at_inference`),
    with SL step ``sl_eta`` (None: the run's; ``"auto"`` is resolved to the sheaf's number, which each agent carries)."""
    from sheafpolicy.train.build import load_policy
    from sheafpolicy.train.checkpoint import atomic_write_text, checkpoint_identity, current_umask, latest_checkpoint, require_state

    out = Path(out)
    _check_out(out)
    directory = latest_checkpoint(checkpoint)
    policy, state = load_policy(directory, use_ema=use_ema, consensus_at_inference=consensus_at_inference, sl_eta=sl_eta)
    require_state(directory, state, "dataset_meta")
    cfg, meta = policy.cfg, state["dataset_meta"]
    if cfg.method == "cdp":
        raise ValueError("method 'cdp' is one centralized network: there is no per-agent policy to deploy")
    source: dict[str, Any] = {**checkpoint_identity(directory), "weights": "ema" if use_ema else "raw",
                              **({"consensus_at_inference": True} if consensus_at_inference else {}),
                              **({} if sl_eta is None else {"sl_eta": sl_eta})}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        tmp.chmod(0o777 & ~current_umask())
        for i, name in enumerate(cfg.agents):
            write_agent(policy.agent(i), tmp / name, source)
        deployment = {"format": FORMAT, "task": meta["task"], "options": meta.get("options", {}), "method": cfg.method,
                      "agents": cfg.agents, "edges": cfg.edges, "n_obs_steps": cfg.n_obs_steps,
                      "n_action_steps": cfg.n_action_steps, "horizon": cfg.horizon, "source": source}
        atomic_write_text(tmp / DEPLOYMENT_JSON, json.dumps(deployment, indent=1) + "\n")
        old = None
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out / name for name in cfg.agents]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sheafpolicy export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a run directory (its newest checkpoint) or a checkpoint directory")
    parser.add_argument("--out", required=True, help="the export directory (one folder per agent)")
    parser.add_argument("--no-ema", action="store_true", help="export the raw weights instead of the EMA")
    parser.add_argument("--sl", action="store_true", help="export a latenttom run as latenttom_sl (with SL rounds)")
    parser.add_argument("--sl-eta", default=None, type=parse_sl_eta,
                        help="with --sl: SL's step, a number or 'auto' (default: the run's policy.sl_eta)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        folders = export_agents(args.ckpt, args.out, use_ema=not args.no_ema, consensus_at_inference=args.sl,
                                sl_eta=args.sl_eta)
    except USER_ERRORS as exc:
        return report("export", exc)
    for folder in folders:
        print(f"{folder.name}: {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
