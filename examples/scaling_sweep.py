"""A sweep over N and graphs through the public API: collect, train, evaluate, count the messages.

    MUJOCO_GL=egl python examples/scaling_sweep.py [--n-arms 3 4 6] [--graphs chain complete] [--steps 300]

For each N one relay_n dataset; for each graph a LatentToM+SL run trained on it, its success over
seeded episodes (with a Wilson interval) and the messages one ``predict_action`` call sends. Reruns
reuse what is there. ``sheafpolicy sweep`` is the full version (methods, maps, seeds, latency, memory).
"""

import argparse
from pathlib import Path

from sheafpolicy import TrainConfig, collect, evaluate_checkpoint, load_policy, make, observation_batch, train_run
from sheafpolicy.envs.properties import wilson_interval


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n-arms", type=int, nargs="+", default=[3, 4, 6])
    ap.add_argument("--graphs", nargs="+", default=["chain", "complete"])
    ap.add_argument("--demos", type=int, default=20)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("runs/example_sweep"))
    args = ap.parse_args()
    print("N  graph     success [95% CI]       messages per call")
    for n in args.n_arms:
        data = args.out / f"relay_n{n}.zarr"
        if not data.exists():
            collect("relay_n", args.demos, data, options={"n_arms": n}, progress=False)
        for graph in args.graphs:
            run = args.out / f"n{n}_{graph}"
            if not (run / "config.json").exists():
                config = TrainConfig(task="relay_n", method="latenttom_sl", data=str(data), graph=graph,
                                     steps=args.steps, warmup_steps=10, progress=False, policy={"head": "mlp"})
                train_run(config, run)
            rows = evaluate_checkpoint(run, args.episodes, progress=False)
            wins = sum(bool(r["success"]) for r in rows)
            low, high = wilson_interval(wins, len(rows))
            policy, _ = load_policy(run)
            obs, _ = make("relay_n", n_arms=n).reset(seed=0)
            sent = []
            policy.predict_action(observation_batch([obs], policy.cfg.n_obs_steps),
                                  message_hook=lambda _round, messages: sent.append(len(messages)) or messages)
            print(f"{n:<2} {graph:<9} {wins}/{len(rows)} [{100 * low:.0f}%, {100 * high:.0f}%]".ljust(33), sum(sent))


if __name__ == "__main__":
    main()
