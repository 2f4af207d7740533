"""The ranks' work in tests/test_distributed.py (CPU processes, gloo on loopback); not a test itself.

The test starts ``main`` on 2 ranks with torch's elastic launcher (what torchrun runs); by hand::

    torchrun --nproc-per-node 2 tests/ddp_job.py OUT DATASET

Four trainings and a refused one, each into ``OUT/<name>`` (the first ``fit`` joins the process group, the CLI leaves it):

- ``regression``: the deterministic stand-in at global batch 8 for 5 steps (the test compares it
  with one process at batch 8);
- ``full``: the real policy (random noise and timesteps) for 6 steps, uninterrupted;
- ``split``: the same run stopped after step 3, then resumed by a fresh Trainer holding a fresh
  policy, with every rank's RNG scrambled first: only the checkpoint can make it equal ``full``;
- a fresh run into ``full`` again, which every rank must refuse (rank 0 decides);
- ``cli``: ``sheafpolicy train`` on the zarr store ``DATASET`` (what ``torchrun -m sheafpolicy
  train`` runs in each process).

Each rank writes ``OUT/rank<r>.json`` with the losses it saw and the train command's exit status.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_distributed import POLICY_CONFIG, TINY_CLI, Regression, regression_config, regression_data  # noqa: E402
from test_train import SyntheticSequences, tiny_policy  # noqa: E402

from sheafpolicy.cli import main as sheafpolicy_main  # noqa: E402
from sheafpolicy.train import Trainer  # noqa: E402
from sheafpolicy.train.distributed import Distributed  # noqa: E402


def main(out: Path, dataset: Path) -> int:
    torch.set_num_threads(1)
    rank = Distributed.from_env().rank
    losses = {}
    torch.manual_seed(0)
    losses["regression"] = Trainer(regression_config(), Regression(), regression_data(), out / "regression").fit()
    torch.manual_seed(123)
    losses["full"] = Trainer(POLICY_CONFIG, tiny_policy(), SyntheticSequences(), out / "full").fit()
    torch.manual_seed(123)
    first = Trainer(POLICY_CONFIG, tiny_policy(), SyntheticSequences(), out / "split").fit(stop_at=3)
    torch.manual_seed(1000 + rank)  # another initial policy and other RNG states on every rank
    second = Trainer(POLICY_CONFIG, tiny_policy(), SyntheticSequences(), out / "split").fit(resume=True)
    losses["split"] = first + second
    try:  # a fresh run into a directory holding one: rank 0 refuses it, and so must every rank
        Trainer(POLICY_CONFIG, tiny_policy(), SyntheticSequences(), out / "full").fit()
    except FileExistsError as exc:
        losses["refused"] = str(exc)
    status = sheafpolicy_main(["train", "--task", "pusht2", "--method", "latenttom", "--data", str(dataset),
                               "--out", str(out / "cli"), *TINY_CLI, "steps=2", "batch_size=4", "progress=false"])
    (out / f"rank{rank}.json").write_text(json.dumps({**losses, "cli_status": status}))
    return status


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
