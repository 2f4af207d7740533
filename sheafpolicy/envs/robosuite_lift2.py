"""``lift2``: robosuite's ``TwoArmLift`` (two Franka Pandas lift a pot by its two handles) as a
:class:`~sheafpolicy.envs.robosuite_base.RobosuiteTwoArmEnv`, and its scripted state-feedback expert.

The env, its layouts, ``ego/`` keys, cameras and actions are the robosuite base's (its module
docstring). Agent ``arm{i}`` grasps handle ``i`` (robosuite's assignment). The consensus state
(world frame):

    con/state      float32 [19]  pot position (3), pot quaternion (w, x, y, z; w >= 0) (4),
                                 handle 0 and handle 1 positions (3 + 3), both grip sites (3 + 3)

The episode succeeds (terminates) once the pot is ``LIFT`` (10 cm) above its start while its tilt
(the angle between its axis and the vertical) has never exceeded ``tilt_limit`` degrees (10 by
default). It fails at once when the tilt exceeds the limit (``outcome="tilt"``) or when a pot
lifted by ``DROP_FROM`` falls back below ``DROP_BELOW`` (``"drop"``); else it is truncated at
``max_steps`` (``"timeout"``).
"""

from __future__ import annotations

import numpy as np

from sheafpolicy.envs.base import Field, check_option
from sheafpolicy.envs.robosuite_base import RobosuiteTwoArmEnv, quaternion


def tilt_angle(mat: np.ndarray) -> float:
    """Angle (rad) between the body z axis of rotation ``mat`` and the world vertical."""
    return float(np.arccos(np.clip(mat[2, 2], -1.0, 1.0)))


class Lift2Env(RobosuiteTwoArmEnv):
    """Two Pandas lift a pot level (module docstring). Options beyond MultiArmEnv's:
    ``env_configuration`` ("parallel" or "opposed") and ``tilt_limit`` (degrees, in (0, 90))."""

    name = "lift2"
    ROBOSUITE_ENV = "TwoArmLift"
    default_max_steps = 200
    LIFT = 0.10
    DROP_FROM, DROP_BELOW = 0.03, 0.01

    def __init__(self, env_configuration: str = "parallel", tilt_limit: float = 10.0, obs_mode: str = "state",
                 con_view: str = "shared", image_size: int = 84, max_steps: int | None = None,
                 seed: int | None = None, action_mode: str = "delta", graph: str | None = None,
                 render_size: tuple[int, int] = (240, 320), render_mode: str = "rgb_array"):
        self.tilt_limit = check_option("tilt_limit", tilt_limit, low=0.0, high=90.0, low_open=True, high_open=True)
        super().__init__({"tilt_limit": self.tilt_limit}, env_configuration=env_configuration, obs_mode=obs_mode,
                         con_view=con_view, image_size=image_size, max_steps=max_steps, seed=seed,
                         action_mode=action_mode, graph=graph, render_size=render_size, render_mode=render_mode)

    def setup_references(self) -> None:
        self._handle_sites = [self.robosuite.handle0_site_id, self.robosuite.handle1_site_id]

    # -- measured state -------------------------------------------------------------------------
    def handle_pos(self, handle: int) -> np.ndarray:
        return np.array(self.robosuite.sim.data.site_xpos[self._handle_sites[handle]])

    def pot_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Pot position ``[3]`` and rotation matrix ``[3, 3]``."""
        d, body = self.robosuite.sim.data, self.robosuite.pot_body_id
        return np.array(d.body_xpos[body]), np.array(d.body_xmat[body]).reshape(3, 3)

    def pot_yaw(self) -> float:
        _, mat = self.pot_pose()
        return float(np.arctan2(mat[1, 0], mat[0, 0]))

    # -- task hooks -----------------------------------------------------------------------------
    def reset_task(self, rng: np.random.Generator) -> None:
        """The pot's start height (robosuite has placed it)."""
        self.start_z = self.pot_pose()[0][2]
        self.max_tilt, self.max_lift = 0.0, 0.0

    def con_fields(self) -> list[Field]:
        pos, mat = self.pot_pose()
        return [Field("point3", pos, "pot"), Field("scalar", quaternion(mat), "pot"),
                Field("point3", self.handle_pos(0), "pot"), Field("point3", self.handle_pos(1), "pot"),
                Field("point3", self.grip_pos(0), "arm0"), Field("point3", self.grip_pos(1), "arm1")]

    def update_metrics(self) -> None:
        pos, mat = self.pot_pose()
        self.lift, self.tilt = float(pos[2] - self.start_z), tilt_angle(mat)
        self.max_tilt = max(self.max_tilt, self.tilt)
        self.max_lift = max(self.max_lift, self.lift)
        if self.max_tilt > np.radians(self.tilt_limit):
            self.outcome = "tilt"
        elif self.max_lift >= self.DROP_FROM and self.lift < self.DROP_BELOW:
            self.outcome = "drop"
        elif self.lift >= self.LIFT:
            self.outcome = "success"

    def metrics(self) -> dict:
        return {"success": self.outcome == "success", "lift": self.lift, "max_tilt": self.max_tilt,
                "tilt": self.tilt, "outcome": self.outcome}


class Lift2Expert:
    """State-feedback pot lift: each arm goes above its handle with its fingers across the handle,
    descends, closes; once both have closed for ``CLOSE_STEPS``, both lift at the episode's
    ``speed`` while the arm whose handle is lower lifts faster (its command rises by ``tilt_gain``
    times its handle's height below the handles' mean, per step; 0 turns the feedback off). ``idle`` arms hold still (and are not waited for).

    Per episode it draws the lift speed (a fraction of ``MAX_STEP`` in ``SPEEDS``, one for both
    arms: the mode the arms must agree on) and the approach height; ``independent=True`` draws the
    lift speed per arm (what arms that sample the mode on their own do).
    """

    SPEEDS = (0.1, 0.5)
    TILT_GAIN = 1.0

    CLOSE_STEPS = 10
    GRASP_DEPTH = 0.0  # grip site below the handle's site (m)

    def __init__(self, rng: np.random.Generator | None = None, tilt_gain: float = TILT_GAIN, idle: tuple[int, ...] = (),
                 independent: bool = False):
        self.rng = rng or np.random.default_rng()
        self.tilt_gain, self.idle, self.independent = tilt_gain, tuple(idle), independent

    def reset(self, env: Lift2Env) -> None:
        speeds = self.rng.uniform(*self.SPEEDS, 2 if self.independent else 1)
        self.speed = (speeds[0], speeds[-1])
        self.above = self.rng.uniform(0.06, 0.10)
        self.phase = ["approach", "approach"]
        self.closed = [0, 0]

    @staticmethod
    def grasp_yaw(env: Lift2Env, arm: int) -> float:
        """The yaw command putting arm ``arm``'s fingers along the pot's y axis, across its handle bars
        (which run along the pot's x axis)."""
        return env.yaw_across(arm, env.pot_yaw())

    def act(self, env: Lift2Env) -> dict[str, np.ndarray]:
        actions = {}
        lifting = all(self.phase[arm] == "lift" for arm in range(2) if arm not in self.idle)
        heights = [env.handle_pos(h)[2] for h in range(2)]
        for arm in range(2):
            agent = env.possible_agents[arm]
            if arm in self.idle:
                actions[agent] = env.hold_action(agent)
                continue
            phase, gripper = self.phase[arm], -1.0
            if phase in ("approach", "descend"):
                point = env.handle_pos(arm) - [0.0, 0.0, self.GRASP_DEPTH]
                move, self.phase[arm] = env.grasp_move(arm, phase, point, self.grasp_yaw(env, arm), self.above)
            else:  # close, then lift together
                gripper, move = 1.0, np.zeros(4)
                self.closed[arm] += 1
                if phase == "close" and self.closed[arm] >= self.CLOSE_STEPS:
                    self.phase[arm] = "lift"
                if lifting:
                    move[2] = self.speed[arm] + self.tilt_gain * (np.mean(heights) - heights[arm]) / env.MAX_STEP[2]
            actions[agent] = env.action_from_world(arm, move, gripper)
        return actions
