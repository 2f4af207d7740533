"""Multi-arm MuJoCo scenes with the PettingZoo ``ParallelEnv`` API and scripted experts."""

from sheafpolicy.envs.base import MultiArmEnv
from sheafpolicy.envs.registry import TASKS, make, make_expert
from sheafpolicy.envs.scene import Scene, SceneSpec, build_scene_xml, ring_bases
from sheafpolicy.envs.video import save_video, record_episode

__all__ = ["MultiArmEnv", "TASKS", "make", "make_expert", "Scene", "SceneSpec", "build_scene_xml",
           "ring_bases", "save_video", "record_episode"]
