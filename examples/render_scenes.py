"""Render the scenes' frames used in docs/tasks.md: the top camera and arm 0's wrist camera, part-way
through an expert episode.

    MUJOCO_GL=egl python examples/render_scenes.py [--out docs/images] [--only relay_n relay_n12]
"""

import argparse
from pathlib import Path

import imageio.v2 as imageio

from sheafpolicy.envs import make, make_expert

#: (file stem, task, options, seed, expert steps before the frame, also a wrist frame)
SCENES = [
    ("pusht2", "pusht2", {}, 0, 25, True),
    ("pusht2_sideways", "pusht2", {"friction": "asymmetric"}, 2, 25, False),
    ("pour2", "pour2", {}, 0, 40, True),
    ("transport_n", "transport_n", {"n_arms": 4}, 0, 40, True),
    ("transport_n16", "transport_n", {"n_arms": 16}, 0, 40, False),
    ("relay_n", "relay_n", {"n_arms": 4}, 0, 14, True),
    ("relay_n12", "relay_n", {"n_arms": 12}, 0, 60, False),
    ("lift2", "lift2", {"obs_mode": "rgb", "image_size": 16}, 0, 50, False),  # robosuite's agentview
    ("handover2", "handover2", {"obs_mode": "rgb", "image_size": 16}, 0, 136, False),  # the receiver closing
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("docs/images"))
    ap.add_argument("--only", nargs="+", choices=[s[0] for s in SCENES], help="render these frames only")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for stem, task, options, seed, steps, wrist in SCENES:
        if args.only and stem not in args.only:
            continue
        env = make(task, **options)
        env.reset(seed=seed)
        expert = make_expert(env, seed)
        expert.reset(env)
        for _ in range(steps):
            if env.agents:
                env.step(expert.act(env))
        imageio.imwrite(args.out / f"{stem}_top.png", env.render())
        if wrist:
            imageio.imwrite(args.out / f"{stem}_wrist_arm0.png", env.scene.render("arm0/wrist", 240, 240))
        env.close()
        print(args.out / f"{stem}_top.png")


if __name__ == "__main__":
    main()
