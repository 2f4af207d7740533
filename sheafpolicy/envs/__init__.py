"""Multi-arm MuJoCo scenes with the PettingZoo ``ParallelEnv`` API and scripted experts."""

import os

# Offscreen rendering on a machine without a display: EGL (software Mesa works; OSMesa does not).
# Must be set before mujoco is first imported; an explicit MUJOCO_GL always wins.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

from sheafpolicy.envs.base import MultiArmEnv
from sheafpolicy.envs.registry import TASKS, make, make_expert, run_controller_episode, run_expert_episode
from sheafpolicy.envs.scene import Scene, SceneSpec, build_scene_xml, ring_bases
from sheafpolicy.envs.video import save_video, record_episode

__all__ = ["MultiArmEnv", "TASKS", "make", "make_expert", "run_controller_episode", "run_expert_episode", "Scene", "SceneSpec", "build_scene_xml",
           "ring_bases", "save_video", "record_episode"]
