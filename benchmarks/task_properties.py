"""The task property table: what makes each scene cooperative, measured (docs/tasks.md).

    MUJOCO_GL=egl .venv/bin/python benchmarks/task_properties.py [--episodes 100] [--seed 900000] [--only ID ...]

Each row runs a scripted controller over ``--episodes`` seeds from ``--seed`` (disjoint from the
collection seeds 0.. and the evaluation seeds 100000.. / 555000..). Results go to
``benchmarks/results/task_properties.json`` after every row (a rerun with the same episodes and
seed skips finished rows) and the table replaces the block between the markers in docs/tasks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from sheafpolicy.envs import properties as P
from sheafpolicy.train.checkpoint import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "task_properties.json"
DOC = ROOT / "docs" / "tasks.md"
START, END = "<!-- task-properties:start -->", "<!-- task-properties:end -->"
NORTH, SOUTH = 1.0, -1.0


def rate_row(rate: P.Rate) -> dict:
    lo, hi = rate.interval
    return dict(successes=rate.successes, episodes=rate.episodes, rate=rate.rate, ci95=[lo, hi],
                outcomes=rate.outcomes, means=rate.means)


def rows(episodes: int, seed: int) -> list[tuple]:
    """``(id, property, target, run() -> measurement dict, passes(measurement) -> bool)``."""
    at_least = lambda x: (lambda m: m["rate"] >= x)  # noqa: E731
    at_most = lambda x: (lambda m: m["rate"] <= x)  # noqa: E731
    out = []
    for friction in ("symmetric", "asymmetric"):
        out.append((f"expert_pusht2_{friction}", f"expert success, pusht2, {friction} friction", ">= 95%",
                    lambda f=friction: rate_row(P.expert_rate("pusht2", episodes, seed, friction=f)), at_least(0.95)))
    for beans in (24, 48):
        out.append((f"expert_pour2_{beans}", f"expert success (FS), pour2, {beans} beans", ">= 95%",
                    lambda b=beans: rate_row(P.expert_rate("pour2", episodes, seed, n_beans=b)), at_least(0.95)))
    for n in (3, 4, 8, 12, 16, 24):
        out.append((f"expert_transport_{n}", f"expert success, transport_n, N = {n}", ">= 95%",
                    lambda n=n: rate_row(P.expert_rate("transport_n", episodes, seed, n_arms=n)), at_least(0.95)))
    for friction in ("symmetric", "asymmetric"):
        out.append((f"one_arm_{friction}", f"pusht2, the best one-arm controller (OneArmPusher), {friction} friction",
                    "<= 5%", lambda f=friction: rate_row(P.pusht2_one_arm_rate(episodes, seed, friction=f)),
                    at_most(0.05)))
    out.append(("no_yaw_feedback_symmetric", "pusht2 expert without its orientation feedback, nominal friction",
                ">= 80%", lambda: rate_row(P.pusht2_without_yaw_feedback_rate(episodes, seed)), at_least(0.80)))
    out.append(("no_yaw_feedback_asymmetric", "pusht2 expert without its orientation feedback, asymmetric friction",
                "<= 30%", lambda: rate_row(P.pusht2_without_yaw_feedback_rate(episodes, seed, friction="asymmetric")),
                at_most(0.30)))

    def open_loop() -> dict:
        nominal = np.abs(P.pusht2_open_loop_yaw(episodes, seed, "symmetric"))
        asym = np.abs(P.pusht2_open_loop_yaw(episodes, seed, "asymmetric"))
        return dict(starts=len(asym), nominal_mean_deg=float(nominal.mean()), asymmetric_mean_deg=float(asym.mean()),
                    extra_deg=float(asym.mean() - nominal.mean()),
                    extra_ci95_deg=list(np.percentile(
                        [np.random.default_rng(k).choice(asym, len(asym)).mean()
                         - np.random.default_rng(k + 10**6).choice(nominal, len(nominal)).mean() for k in range(2000)],
                        [2.5, 97.5])))

    out.append(("open_loop_yaw", "pusht2 open-loop straight push at equal speeds: extra absolute yaw change under "
                "asymmetric vs nominal friction over a 10 cm push (axial starts)", ">= 15 deg", open_loop,
                lambda m: m["extra_deg"] >= 15.0))
    out.append(("pour2_different_sides", "pour2, arms on different sides (cup north / pot south and the reverse)",
                "FS <= 10%, and the classifier says why",
                lambda: _merge(rate_row(P.pour2_sides_rate(episodes // 2, seed, (NORTH, SOUTH))),
                               rate_row(P.pour2_sides_rate(episodes - episodes // 2, seed + episodes // 2,
                                                           (SOUTH, NORTH)))),
                lambda m: m["rate"] <= 0.10 and m["outcomes"].get("CF", 0) >= 0.9 * m["episodes"]))
    for name, side in (("north", NORTH), ("south", SOUTH)):
        out.append((f"pour2_same_side_{name}", f"pour2, both arms on the same side ({name})", "FS >= 95%",
                    lambda s=side: rate_row(P.pour2_sides_rate(episodes, seed, (s, s))), at_least(0.95)))
    for n in (4, 8):
        out.append((f"transport_split_{n}", f"transport_n, arms split between the two strategies, N = {n}", "<= 10%",
                    lambda n=n: rate_row(P.transport_split_rate(n, episodes, seed)), at_most(0.10)))
    for n in (3, 4, 6, 8, 12, 16):
        out.append((f"expert_relay_{n}", f"expert success, relay_n, N = {n}", ">= 95%",
                    lambda n=n: rate_row(P.expert_rate("relay_n", episodes, seed, n_arms=n)), at_least(0.95)))
    for n in (3, 4, 8):
        out.append((f"relay_independent_{n}", f"relay_n expert, hand-off points drawn independently per arm, N = {n}",
                    "<= 20% (fails >= 80%)", lambda n=n: rate_row(P.relay_independent_rate(n, episodes, seed)),
                    at_most(0.20)))
    out.append(("relay_one_arm_4", "relay_n, the best one-arm controller (OneArmCarrier), N = 4", "<= 5%",
                lambda: rate_row(P.relay_one_arm_rate(4, episodes, seed)), at_most(0.05)))
    out.append(("expert_lift2", "expert success, lift2 (robosuite TwoArmLift, parallel)", ">= 90%",
                lambda: rate_row(P.expert_rate("lift2", episodes, seed)), at_least(0.90)))
    out.append(("lift2_one_arm", "lift2, arm 1 idle, arm 0 lifts its handle", "<= 5%",
                lambda: rate_row(P.lift2_one_arm_rate(episodes, seed)), at_most(0.05)))
    out.append(("lift2_no_tilt_feedback", "lift2 expert without its tilt feedback", "< 90% (fails more often)",
                lambda: rate_row(P.lift2_without_tilt_feedback_rate(episodes, seed)), at_most(0.89)))
    out.append(("lift2_independent_feedback", "lift2 expert, lift speeds drawn independently per arm, tilt feedback on",
                ">= 90% (the feedback absorbs the mismatch)",
                lambda: rate_row(P.lift2_independent_rate(episodes, seed, True)), at_least(0.90)))
    out.append(("lift2_independent_open_loop", "lift2 expert, lift speeds drawn independently per arm, tilt feedback off",
                "< 90% (fails more often)", lambda: rate_row(P.lift2_independent_rate(episodes, seed, False)),
                at_most(0.89)))
    out.append(("expert_handover2", "expert success, handover2 (robosuite TwoArmHandover, parallel)", ">= 90%",
                lambda: rate_row(P.expert_rate("handover2", episodes, seed)), at_least(0.90)))
    for idle, what in ((1, "arm 1 (the receiver) idle, arm 0 presents the hammer and lets go"),
                       (0, "arm 0 (the giver) idle, arm 1 reaches for the hammer on the table")):
        out.append((f"handover2_arm{idle}_idle", f"handover2, {what}", "<= 5%",
                    lambda i=idle: rate_row(P.handover2_one_arm_rate(i, episodes, seed)), at_most(0.05)))
    out.append(("handover2_independent", "handover2 expert, hand-off height drawn independently per arm",
                "< 90% (fails more often)", lambda: rate_row(P.handover2_independent_rate(episodes, seed)),
                at_most(0.89)))
    return out


def _merge(a: dict, b: dict) -> dict:
    successes, episodes = a["successes"] + b["successes"], a["episodes"] + b["episodes"]
    outcomes = {k: a["outcomes"].get(k, 0) + b["outcomes"].get(k, 0) for k in set(a["outcomes"]) | set(b["outcomes"])}
    means = {k: (a["means"][k] * a["episodes"] + b["means"][k] * b["episodes"]) / episodes for k in a["means"]}
    return dict(successes=successes, episodes=episodes, rate=successes / episodes,
                ci95=list(P.wilson_interval(successes, episodes)), outcomes=outcomes, means=means)


def measured_text(m: dict) -> str:
    if "extra_deg" in m:
        lo, hi = m["extra_ci95_deg"]
        return (f"{m['extra_deg']:.1f} deg [{lo:.1f}, {hi:.1f}] ({m['asymmetric_mean_deg']:.1f} vs "
                f"{m['nominal_mean_deg']:.1f} deg, {m['starts']} starts)")
    lo, hi = m["ci95"]
    text = f"{m['successes']}/{m['episodes']} = {100 * m['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
    if set(m["outcomes"]) - {"success", "fail"}:
        text += " (" + ", ".join(f"{k} {v}" for k, v in sorted(m["outcomes"].items())) + ")"
        if "spilled" in m["means"]:
            text += f", mean spilled {100 * m['means']['spilled']:.0f}%"
    return text


def table(results: dict, episodes: int, seed: int) -> str:
    lines = ["| property | target | measured (95% interval) | met | seconds |", "|---|---|---|---|---|"]
    for row_id, prop, target, _, _ in rows(episodes, seed):
        if row_id in results["rows"]:
            r = results["rows"][row_id]
            lines.append(f"| {prop} | {target} | {measured_text(r['measured'])} | {'yes' if r['met'] else '**no**'} "
                         f"| {r['seconds']:.0f} |")
    cmd = f"MUJOCO_GL=egl .venv/bin/python benchmarks/task_properties.py --episodes {episodes} --seed {seed}"
    return "\n".join([f"Command: `{cmd}` (raw: `benchmarks/results/task_properties.json`; machine: "
                      f"{results['machine']}).", "", *lines])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=900000)
    ap.add_argument("--only", nargs="*", help="row ids to (re)run")
    args = ap.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    if results.get("episodes") != args.episodes or results.get("seed") != args.seed:
        results = {"episodes": args.episodes, "seed": args.seed, "rows": {}}
    results["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"
    for row_id, prop, target, run, passes in rows(args.episodes, args.seed):
        if (args.only and row_id not in args.only) or (not args.only and row_id in results["rows"]):
            continue
        t0 = time.perf_counter()
        measured = run()
        results["rows"][row_id] = dict(property=prop, target=target, measured=measured, met=bool(passes(measured)),
                                       seconds=time.perf_counter() - t0)
        atomic_write_text(RESULTS, json.dumps(results, indent=1))
        print(f"{row_id}: {measured_text(measured)}  met={results['rows'][row_id]['met']}", flush=True)
    doc = DOC.read_text()
    if START in doc and END in doc:
        head, rest = doc.split(START, 1)
        DOC.write_text(head + START + "\n" + table(results, args.episodes, args.seed) + "\n" + END
                       + rest.split(END, 1)[1])
    print(table(results, args.episodes, args.seed))


if __name__ == "__main__":
    main()
