"""``sheafpolicy train``: train one method on a zarr dataset, with periodic evaluation rollouts.

    sheafpolicy train --task pusht2 --method latenttom --data data/pusht2.zarr --out runs/lt \\
        [--config cfg.yaml] [steps=2000 batch_size=32 policy.horizon=16 ...] [eval_every=500 eval_episodes=5] [--resume]

The run directory gets ``config.json`` (the full config), ``metrics.csv`` (losses, lr, speed),
``checkpoints/step_*/`` and, with ``eval_every=N``, ``eval_metrics.csv``: every ``N`` steps and
at the end, ``eval_episodes`` seeded episodes of the EMA policy in the dataset's env, one row of
episode means (``eval/success``, ``eval/pos_err``, ...) per evaluation. The evaluation seeds
start at :data:`PERIODIC_EVAL_SEED`, apart from ``sheafpolicy eval``'s, so watching them does not
select on the final test episodes. ``--resume`` continues from the newest checkpoint with the
saved config (only the keys of ``sheafpolicy.train.trainer.RESUMABLE_CHANGES`` may change). Bad input exits with
status 2 and one line naming the problem (so do a busy or unwritable ``--out``, a run already
in ``--out`` and a non-finite loss). SIGINT / SIGTERM finish the step, write a checkpoint and
exit with 130 / 143.

Under ``torchrun --nproc-per-node K -m sheafpolicy train ...`` every process trains its share of
the global batch and rank 0 alone evaluates, writes and prints.

The flags, the config and the run itself are ``sheafpolicy.train.cli`` (the train layer may not
import evaluation); this module only adds the rollouts.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from sheafpolicy.evaluate.evaluator import LOCKSTEP, evaluate_policy
from sheafpolicy.evaluate.loading import make_env_for
from sheafpolicy.evaluate.report import summarize
from sheafpolicy.data.errors import USER_ERRORS, report
from sheafpolicy.train.cli import parser, prepare_run, train_run
from sheafpolicy.train.config import TrainConfig
from sheafpolicy.train.distributed import Distributed, leave
from sheafpolicy.train.trainer import TrainingInterrupted

__all__ = ["PERIODIC_EVAL_SEED", "RolloutEvaluation", "main"]

#: seed of episode 0 of every periodic evaluation (``sheafpolicy eval`` starts at EVAL_SEED = 100_000).
PERIODIC_EVAL_SEED = 200_000


class RolloutEvaluation:
    """``on_evaluate`` for the trainer: ``(step, policy) -> {metric: mean over episodes}``.

    Runs ``episodes`` episodes with seeds ``seed, seed + 1, ...`` (the same ones at every
    evaluation, so the rows are comparable) in envs made from the dataset's meta, up to
    ``lockstep`` of them together where that is exact (``sheafpolicy.evaluate.evaluator``).
    """

    def __init__(self, meta: dict[str, Any], episodes: int, seed: int = PERIODIC_EVAL_SEED, lockstep: int = LOCKSTEP):
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        self.envs = [make_env_for(meta) for _ in range(max(1, min(lockstep, episodes)))]
        self.episodes = episodes
        self.seed = seed

    def __call__(self, step: int, policy: Any) -> dict[str, float]:
        rows = evaluate_policy(policy, self.envs, self.episodes, seed=self.seed, progress=False)
        summary = summarize(rows)
        return {name[: -len("_mean")]: value for name, value in summary.items() if name.endswith("_mean")}

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _dataset_meta(config: TrainConfig) -> dict[str, Any]:
    from sheafpolicy.data import ReplayBuffer

    data = Path(config.data)
    if not data.exists():
        raise FileNotFoundError(f"dataset not found: {data} (write one with `sheafpolicy collect`)")
    return ReplayBuffer.open(data).attrs


def main(argv: list[str] | None = None) -> int:
    command = parser()
    command.description = __doc__
    args = command.parse_args(sys.argv[1:] if argv is None else argv)
    evaluation = None
    main_process = Distributed.from_env().is_main  # under torchrun, rank 0 evaluates and reports
    try:
        config = prepare_run(args)
        if config.eval_every > 0 and main_process:
            evaluation = RolloutEvaluation(_dataset_meta(config), config.eval_episodes)
        summary = train_run(config, args.out, resume=args.resume, on_evaluate=evaluation)
    except USER_ERRORS as exc:
        return report("train", exc)
    except TrainingInterrupted as exc:
        print(f"sheafpolicy train: {exc}", file=sys.stderr)
        return 128 + exc.signum
    finally:
        if evaluation is not None:
            evaluation.close()
        leave()  # the torchrun process group, if this process joined one
    if not main_process:
        return 0
    out = Path(args.out)
    print(f"trained {config.method} on {config.task}: {summary['steps_run']} steps in {summary['seconds']:.0f} s"
          + (f", final loss {summary['final_loss']:.4f}" if summary["final_loss"] is not None else ""))
    print(f"  config:      {out / 'config.json'}")
    print(f"  metrics:     {out / 'metrics.csv'}")
    if config.eval_every > 0:
        print(f"  rollouts:    {out / 'eval_metrics.csv'}  ({config.eval_episodes} episodes every {config.eval_every} steps)")
    print(f"  checkpoints: {out / 'checkpoints'}")
    print(f"  evaluate:    sheafpolicy eval --ckpt {out} --episodes 20")
    return 0


if __name__ == "__main__":
    sys.exit(main())
