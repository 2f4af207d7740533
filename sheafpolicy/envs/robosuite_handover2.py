"""``handover2``: robosuite's ``TwoArmHandover`` (one Franka Panda picks a hammer off the table and
hands it to the other) as a :class:`~sheafpolicy.envs.robosuite_base.RobosuiteTwoArmEnv`, and its
scripted state-feedback expert.

The env, its layouts, ``ego/`` keys, cameras and actions are the robosuite base's (its module
docstring). Arm 0 is the giver (the hammer lies on the table's strip on its side, out of arm 1's
reach), arm 1 the receiver (robosuite's roles). robosuite draws the hammer's size once, when the
env is built: ``HAMMER_SEED`` fixes it (a 24 cm handle). The consensus state (world frame):

    con/state      float32 [13]  hammer position (the handle's centre) (3), hammer quaternion
                                 (w, x, y, z; w >= 0; body z along the handle, toward the head) (4),
                                 both grip sites (3 + 3)

The episode succeeds (terminates) when arm 1 grasps the handle, arm 0 does not grasp the hammer
(a grasp: both finger pads touch it) and the hammer's lowest point is ``HEIGHT`` (10 cm) above the
table (robosuite's success).
It fails at once when a hammer lifted by ``DROP_FROM`` falls back below ``DROP_BELOW``
(``outcome="drop"``); else it is truncated at ``max_steps`` (``"timeout"``).
"""

from __future__ import annotations

import numpy as np

from sheafpolicy.envs.base import Field
from sheafpolicy.envs.robosuite_base import RobosuiteTwoArmEnv, quaternion

#: robosuite's seed at construction, which draws the hammer (handle 24.3 cm x 3.5 cm, 0.073 kg)
HAMMER_SEED = 1


class Handover2Env(RobosuiteTwoArmEnv):
    """Arm 0 hands a hammer to arm 1 (module docstring). Options beyond MultiArmEnv's:
    ``env_configuration`` ("parallel" or "opposed")."""

    name = "handover2"
    ROBOSUITE_ENV = "TwoArmHandover"
    default_max_steps = 300
    HEIGHT = 0.10
    DROP_FROM, DROP_BELOW = 0.05, 0.02

    def __init__(self, env_configuration: str = "parallel", obs_mode: str = "state", con_view: str = "shared",
                 image_size: int = 84, max_steps: int | None = None, seed: int | None = None,
                 action_mode: str = "delta", graph: str | None = None, render_size: tuple[int, int] = (240, 320),
                 render_mode: str = "rgb_array"):
        super().__init__({}, env_configuration=env_configuration, obs_mode=obs_mode, con_view=con_view,
                         image_size=image_size, max_steps=max_steps, seed=seed, action_mode=action_mode,
                         graph=graph, render_size=render_size, render_mode=render_mode)

    def robosuite_options(self) -> dict:
        return {"seed": HAMMER_SEED}

    def setup_references(self) -> None:
        self.handle_length = float(self.robosuite.hammer.handle_length)

    def seed_robosuite(self, rng: np.random.Generator) -> None:
        """Also the hammer's own draw (which way up it lies)."""
        super().seed_robosuite(rng)
        self.robosuite.hammer.rng = rng

    # -- measured state -------------------------------------------------------------------------
    def hammer_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Hammer position ``[3]`` (the handle's centre) and rotation matrix ``[3, 3]``."""
        d, body = self.robosuite.sim.data, self.robosuite.hammer_body_id
        return np.array(d.body_xpos[body]), np.array(d.body_xmat[body]).reshape(3, 3)

    def handle_point(self, along: float) -> np.ndarray:
        """The point ``[3]`` on the handle's axis ``along`` metres from its centre toward the head."""
        pos, mat = self.hammer_pose()
        return pos + along * mat[:, 2]

    def handle_yaw(self) -> float:
        """World yaw (rad) of the handle's axis (toward the head), projected on the table."""
        _, mat = self.hammer_pose()
        return float(np.arctan2(mat[1, 2], mat[0, 2]))

    # -- task hooks -----------------------------------------------------------------------------
    def reset_task(self, rng: np.random.Generator) -> None:
        self.max_height = 0.0

    def con_fields(self) -> list[Field]:
        pos, mat = self.hammer_pose()
        return [Field("point3", pos, "hammer"), Field("scalar", quaternion(mat), "hammer"),
                Field("point3", self.grip_pos(0), "arm0"), Field("point3", self.grip_pos(1), "arm1")]

    def update_metrics(self) -> None:
        self.arm0_grasp, self.arm1_grasp, height, table = self.robosuite._get_task_info()
        self.height = float(height - table)
        self.max_height = max(self.max_height, self.height)
        if self.arm1_grasp and not self.arm0_grasp and self.height > self.HEIGHT:
            self.outcome = "success"
        elif self.max_height >= self.DROP_FROM and self.height < self.DROP_BELOW:
            self.outcome = "drop"

    def metrics(self) -> dict:
        """``height``: the hammer's lowest point above the table top (m); ``arm0_grasp``: both of arm
        0's finger pads touch the hammer; ``arm1_grasp``: both of arm 1's touch the handle."""
        return {"success": self.outcome == "success", "height": self.height, "max_height": self.max_height,
                "arm0_grasp": bool(self.arm0_grasp), "arm1_grasp": bool(self.arm1_grasp), "outcome": self.outcome}


class Handover2Expert:
    """State-feedback hand-over. The giver (arm 0) goes above one half of the handle (``GRASP_AT``
    from the centre) with its fingers across the handle, descends, closes, lifts by ``CLEAR`` and
    carries the hammer to the episode's hand-off point, turning its hand to the yaw that lays the
    handle along y with the other half at +y, toward arm 1 (it takes the half that this turn
    leaves at -y, so which half is set by how the hammer lies). Meanwhile the receiver (arm 1)
    waits ``STANDBY`` above where it expects the other half; once the giver holds the hammer still
    with that half within ``CATCH_XY`` / ``CATCH_Z`` of there, it goes above the half (tracking the
    hammer's pose), descends and closes; after ``CLOSE_STEPS`` the giver opens and rises. ``idle``
    arms hold still and are not waited for: a giver whose receiver is idle lets go once it has
    presented the hammer; a receiver whose giver is idle reaches for the hammer where it lies.

    Per episode it draws the mode, the hand-off height (low or high, ``HANDOFF_Z``), the rest of
    the hand-off point (``HANDOFF_XY``) and the approach height. ``independent=True`` lets the
    receiver draw its own hand-off point (what arms that sample the mode on their own do): in the
    other height band it never reaches for the hammer, and the hand-off stalls.
    """

    GRASP_AT = 0.06  # m from the handle's centre
    #: the horizontal box the hand-off point is drawn from, per layout (within both arms' reach), and
    #: its two heights (the modes: low, high)
    HANDOFF_XY = {"parallel": (np.array([-0.25, -0.03]), np.array([-0.12, 0.03])),
                  "opposed": (np.array([-0.07, -0.07]), np.array([0.07, -0.05]))}
    HANDOFF_Z = {"parallel": ((0.98, 1.02), (1.12, 1.16)), "opposed": ((0.93, 0.95), (1.04, 1.06))}
    STANDBY = 0.05  # the receiver waits this much higher than its approach height (m)
    #: the receiver reaches for a presented hammer whose free half is this close to where it expects
    #: it (m: horizontally, vertically): any point of its band, not the other (parallel: 10 cm apart)
    CATCH_XY, CATCH_Z = 0.20, 0.07
    CLEAR = 0.10  # the giver lifts the hammer this high above its grasp before carrying it (m)
    CLOSE_STEPS = 10
    OPEN_STEPS = 10
    #: of two equivalent yaw commands, the arms take the one nearer this (where their wrists have room)
    PREFER_YAW = np.pi / 2

    def __init__(self, rng: np.random.Generator | None = None, idle: tuple[int, ...] = (),
                 independent: bool = False):
        self.rng = rng or np.random.default_rng()
        self.idle, self.independent = tuple(idle), independent

    def _draw_handoff(self, env: Handover2Env) -> tuple[int, np.ndarray]:
        mode = int(self.rng.integers(2))
        return mode, np.array([*self.rng.uniform(*self.HANDOFF_XY[env.env_configuration]),
                               self.rng.uniform(*self.HANDOFF_Z[env.env_configuration][mode])])

    def reset(self, env: Handover2Env) -> None:
        self.mode, self.handoff = self._draw_handoff(env)
        expected = self._draw_handoff(env)[1] if self.independent else self.handoff  # independent: the receiver's own draw
        self.expected = expected + [0.0, 2 * self.GRASP_AT, 0.0]  # where the receiver expects its half
        self.above = self.rng.uniform(0.06, 0.10)
        self.grasp_yaw = env.yaw_across(0, env.handle_yaw(), env.targets[0, 3])  # the hammer lies still
        self.present_yaw = env.yaw_across(0, np.pi / 2, self.PREFER_YAW)  # the giver's, the handle along y
        # turning the hand from grasp_yaw to present_yaw turns the handle by as much: the giver takes
        # the half that then lies at -y, the receiver the other
        head = env.handle_yaw() + self.present_yaw - self.grasp_yaw
        self.halves = (1.0, -1.0) if np.sin(head) < 0 else (-1.0, 1.0)
        self.phase = ["approach", "standby"]
        self.count = [0, 0]
        self.lift_z = 0.0

    def _giver(self, env: Handover2Env) -> tuple[np.ndarray, float]:
        phase, arm = self.phase[0], 0
        point = env.handle_point(self.halves[0] * self.GRASP_AT)
        yaw = env.yaw_across(0, env.handle_yaw(), self.grasp_yaw)
        if phase in ("approach", "descend"):
            move, self.phase[arm] = env.grasp_move(arm, phase, point, yaw, self.above)
            return move, -1.0
        if phase == "close":
            self.count[0] += 1
            if self.count[0] >= self.CLOSE_STEPS:
                self.phase[0], self.lift_z = "lift", env.grip_pos(arm)[2] + self.CLEAR
            return np.zeros(4), 1.0
        if phase == "lift":
            goal = np.array([*env.targets[arm, :2], self.lift_z, env.targets[arm, 3]])
            if env.grip_pos(arm)[2] > self.lift_z - env.REACHED:
                self.phase[0] = "carry"
            return env.toward(arm, goal, 0.6), 1.0
        if phase in ("carry", "present"):
            goal = np.array([*self.handoff, self.present_yaw])
            if phase == "carry" and env.reached(arm, goal, env.YAW_TOL):
                self.phase[0] = "present"
            if phase == "present" and (self.phase[1] == "hold" or 1 in self.idle):
                self.phase[0], self.count[0] = "release", 0
            return env.toward(arm, goal, 0.6), 1.0
        if phase == "release":
            self.count[0] += 1
            if self.count[0] >= self.OPEN_STEPS:
                self.phase[0] = "retreat"
            return np.zeros(4), -1.0
        goal = np.array([*self.handoff[:2], self.handoff[2] + 0.12, self.present_yaw])  # retreat: straight up
        return env.toward(arm, goal, 0.6), -1.0

    def _receiver(self, env: Handover2Env) -> tuple[np.ndarray, float]:
        phase, arm = self.phase[1], 1
        point = env.handle_point(self.halves[1] * self.GRASP_AT)
        yaw = env.yaw_across(1, env.handle_yaw(), self.PREFER_YAW)
        if phase == "standby":
            off = point - self.expected
            if 0 in self.idle or (self.phase[0] == "present" and np.hypot(*off[:2]) < self.CATCH_XY
                                  and abs(off[2]) < self.CATCH_Z):
                self.phase[1] = "approach"
            goal = np.array([*self.expected[:2], self.expected[2] + self.above + self.STANDBY,
                             env.yaw_across(1, np.pi / 2, self.PREFER_YAW)])
            return env.toward(arm, goal, 1.0), -1.0
        if phase in ("approach", "descend"):
            move, self.phase[arm] = env.grasp_move(arm, phase, point, yaw, self.above)
            return move, -1.0
        if phase == "close":
            self.count[1] += 1
            if self.count[1] >= self.CLOSE_STEPS:
                self.phase[1] = "hold"
        return np.zeros(4), 1.0

    def act(self, env: Handover2Env) -> dict[str, np.ndarray]:
        actions = {}
        for arm, policy in ((0, self._giver), (1, self._receiver)):
            agent = env.possible_agents[arm]
            if arm in self.idle:
                actions[agent] = env.hold_action(agent)
                continue
            move, gripper = policy(env)
            actions[agent] = env.action_from_world(arm, move, gripper)
        return actions
