"""``lift2``: robosuite's ``TwoArmLift`` (two Franka Pandas lift a pot by its two handles) as a
:class:`~sheafpolicy.envs.base.MultiArmEnv`, and its scripted state-feedback expert.

robosuite (1.5.2) is imported when the env is built, never by ``import sheafpolicy``. The env is
made with ``robosuite.make`` (no on-screen renderer; the off-screen one and camera observations
only for ``obs_mode`` "rgb" / "both") and keeps MultiArmEnv's action semantics, validation, spaces
and PettingZoo API; robosuite's simulation replaces the simple-shape
:class:`~sheafpolicy.envs.scene.Scene` (``env.scene`` does not exist here; ``env.robosuite`` is
robosuite's env).

Agent ``arm{i}`` is robosuite's robot ``i``, which grasps handle ``i`` (robosuite's assignment).
``env_configuration="parallel"`` (default): both arms on the table's -x side, arm 0 at -y;
``"opposed"``: the arms face each other across the table's y axis. Observation (world frame):

    ego/eef        float32 [8]   own grip site position (3), orientation quaternion (w, x, y, z;
                                 w >= 0) (4), finger opening (m) (1)
    ego/wrist_rgb  uint8 [H, W, 3]  own eye-in-hand camera          (obs_mode rgb / both)
    con/state      float32 [19]  pot position (3), pot quaternion (w, x, y, z; w >= 0) (4),
                                 handle 0 and handle 1 positions (3 + 3), both grip sites (3 + 3)
    con/camera_rgb uint8 [H, W, 3]  robosuite's ``agentview`` camera (obs_mode rgb / both)

Action of one arm, ``(x, y, z, yaw, gripper)``: it moves the arm's command ``(x, y, z, yaw)`` --
the grip site's target position (world, m) and its yaw about the vertical relative to the arm's
nominal downward-pointing orientation (rad, in [-pi/2, pi/2]; roll and pitch stay nominal) -- by
``MAX_STEP`` per unit (``action_mode="delta"``) or is the command itself (``"absolute"``),
clamped to ``COMMAND_LOW..COMMAND_HIGH`` and to ``WINDUP`` of the measured pose, as in every
MultiArmEnv. Each control step (20 Hz) sends robosuite's default OSC_POSE controller (world
frame) the move from the measured pose to the command. The last component is MultiArmEnv's
gripper: ``> 0.5`` closes, ``< -0.5`` opens, between keeps.

The episode succeeds (terminates) once the pot is ``LIFT`` (10 cm) above its start while its tilt
(the angle between its axis and the vertical) has never exceeded ``tilt_limit`` degrees (10 by
default). It fails at once when the tilt exceeds the limit (``outcome="tilt"``) or when a pot
lifted by ``DROP_FROM`` falls back below ``DROP_BELOW`` (``"drop"``); else it is truncated at
``max_steps`` (``"timeout"``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from sheafpolicy.envs.base import CON_VIEWS, Field, MultiArmEnv, check_option, express, wrap_angle
from sheafpolicy.envs.scene import close_renderers_at_exit

ENV_CONFIGURATIONS = ("parallel", "opposed")
#: the grip site of a Panda base with yaw 0 pointing down, fingers closing along the base's y axis
NOMINAL_GRIP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
OSC_POS_MAX, OSC_ROT_MAX = 0.05, 0.5  # m and rad per unit of OSC_POSE's delta input (robosuite's default)
CAMERAS = ("agentview", "robot0_eye_in_hand", "robot1_eye_in_hand")


def quaternion(mat: np.ndarray) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` -> quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    x, y, z, w = Rotation.from_matrix(mat).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilt_angle(mat: np.ndarray) -> float:
    """Angle (rad) between the body z axis of rotation ``mat`` and the world vertical."""
    return float(np.arccos(np.clip(mat[2, 2], -1.0, 1.0)))


class Lift2Env(MultiArmEnv):
    """Two Pandas lift a pot level (module docstring). Options beyond MultiArmEnv's:
    ``env_configuration`` ("parallel" or "opposed") and ``tilt_limit`` (degrees, in (0, 90))."""

    name = "lift2"
    control_hz = 20
    default_max_steps = 200
    ACTUATED = (0, 1, 2, 3)
    MAX_STEP = np.array([0.02, 0.02, 0.02, 0.15])
    WINDUP = 0.04
    COMMAND_LOW = np.array([-0.45, -0.6, 0.8, -np.pi / 2])
    COMMAND_HIGH = np.array([0.45, 0.6, 1.4, np.pi / 2])
    GRIPPER = True
    LIFT = 0.10
    DROP_FROM, DROP_BELOW = 0.03, 0.01

    def __init__(self, env_configuration: str = "parallel", tilt_limit: float = 10.0, obs_mode: str = "state",
                 con_view: str = "shared", image_size: int = 84, max_steps: int | None = None,
                 seed: int | None = None, action_mode: str = "delta", graph: str | None = None,
                 render_size: tuple[int, int] = (240, 320), render_mode: str = "rgb_array"):
        if env_configuration not in ENV_CONFIGURATIONS:
            raise ValueError(f"env_configuration must be one of {ENV_CONFIGURATIONS}, got {env_configuration!r}")
        if con_view != "shared":
            raise ValueError(f"lift2 has only con_view='shared' (its state is in the world frame), got {con_view!r}; "
                             f"{CON_VIEWS} are the simple-arm scenes' views")
        self.env_configuration = env_configuration
        self.tilt_limit = check_option("tilt_limit", tilt_limit, low=0.0, high=90.0, low_open=True, high_open=True)
        self.task_options = {"env_configuration": env_configuration, "tilt_limit": self.tilt_limit}
        super().__init__(2, obs_mode=obs_mode, image_size=image_size, max_steps=max_steps, seed=seed,
                         render_mode=render_mode, action_mode=action_mode, graph=graph, render_size=render_size)
        # ``make("lift2", **env.config)`` rebuilds it: only the options lift2 takes
        self.base_options = {k: self.base_options[k]
                             for k in ("obs_mode", "con_view", "image_size", "max_steps", "action_mode", "graph")}

    def build_simulator(self) -> None:
        """robosuite's TwoArmLift with OSC_POSE in the world frame (no Scene)."""
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        controller = load_composite_controller_config(controller="BASIC", robot="Panda")
        controller["body_parts"] = {"right": {**controller["body_parts"]["right"], "input_ref_frame": "world"}}
        images = self.obs_mode != "state"
        self.robosuite = robosuite.make(
            "TwoArmLift", robots=["Panda", "Panda"], env_configuration=self.env_configuration,
            controller_configs=controller, has_renderer=False, has_offscreen_renderer=images,
            use_camera_obs=images, camera_names=list(CAMERAS), camera_heights=self.image_size,
            camera_widths=self.image_size, control_freq=self.control_hz, horizon=10 ** 9, ignore_done=True,
            hard_reset=False, reward_shaping=False)
        if images:  # robosuite's off-screen context is open: close it before the EGL exit hooks
            close_renderers_at_exit(self)
        rs = self.robosuite
        m = rs.sim.model
        self._grip_sites = [m.site_name2id(f"gripper{i}_right_grip_site") for i in range(2)]
        self._handle_sites = [rs.handle0_site_id, rs.handle1_site_id]
        self._finger_qpos = [r._ref_gripper_joint_pos_indexes["right"] for r in rs.robots]
        base_yaw = [np.arctan2(r.base_ori[1, 0], r.base_ori[0, 0]) for r in rs.robots]
        self._nominal = [rot_z(yaw) @ NOMINAL_GRIP for yaw in base_yaw]
        self._gripper = np.full(2, -1.0)
        self._obs: dict = {}
        self._renderer = None  # state mode: made by the first render()

    # -- measured state -------------------------------------------------------------------------
    def grip_pos(self, arm: int) -> np.ndarray:
        return np.array(self.robosuite.sim.data.site_xpos[self._grip_sites[arm]])

    def grip_mat(self, arm: int) -> np.ndarray:
        return np.array(self.robosuite.sim.data.site_xmat[self._grip_sites[arm]]).reshape(3, 3)

    def grip_yaw(self, arm: int) -> float:
        """Measured yaw of arm ``arm``'s grip site relative to its nominal orientation (rad)."""
        rel = self.grip_mat(arm) @ self._nominal[arm].T
        return float(np.arctan2(rel[1, 0], rel[0, 0]))

    def finger_opening(self, arm: int) -> float:
        q = self.robosuite.sim.data.qpos[self._finger_qpos[arm]]
        return float(q[0] - q[1])

    def handle_pos(self, handle: int) -> np.ndarray:
        return np.array(self.robosuite.sim.data.site_xpos[self._handle_sites[handle]])

    def pot_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Pot position ``[3]`` and rotation matrix ``[3, 3]``."""
        d, body = self.robosuite.sim.data, self.robosuite.pot_body_id
        return np.array(d.body_xpos[body]), np.array(d.body_xmat[body]).reshape(3, 3)

    def pot_yaw(self) -> float:
        _, mat = self.pot_pose()
        return float(np.arctan2(mat[1, 0], mat[0, 0]))

    # -- MultiArmEnv hooks --------------------------------------------------------------------
    def reset_simulation(self, rng: np.random.Generator) -> None:
        """robosuite's reset (initial joint noise, pot placement) drawing from ``rng``."""
        rs = self.robosuite
        rs.rng = rs.placement_initializer.rng = rng
        self._obs = rs.reset()
        self._gripper[:] = -1.0
        self.start_z = self.pot_pose()[0][2]
        self.max_tilt, self.max_lift = 0.0, 0.0
        self.outcome = "timeout"

    def ego_state(self, arm: int) -> list[Field]:
        return [Field("point3", self.grip_pos(arm), f"arm{arm}"), Field("scalar", quaternion(self.grip_mat(arm))),
                Field("scalar", self.finger_opening(arm))]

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

    def is_done(self) -> bool:
        return self.outcome != "timeout"

    def reward(self) -> float:
        return float(self.outcome == "success")

    def set_gripper(self, arm: int, command: float) -> None:
        if abs(command) > 0.5:
            self._gripper[arm] = np.sign(command)

    def measured_command(self, arm: int) -> np.ndarray:
        """The grip site's measured position and yaw ``[4]`` (the command that holds the arm still)."""
        return np.array([*self.grip_pos(arm), self.grip_yaw(arm)])

    def send_command(self, arm: int, command: np.ndarray) -> None:
        """Nothing to send: :meth:`simulate` turns ``self.targets`` into OSC actions every step."""

    # -- stepping -------------------------------------------------------------------------------
    def osc_action(self, arm: int) -> np.ndarray:
        """robosuite's action ``[7]`` of arm ``arm``: OSC_POSE's move from the measured pose to the
        command (position, axis-angle; in units of its output scale) and the gripper."""
        move = np.clip((self.targets[arm, :3] - self.grip_pos(arm)) / OSC_POS_MAX, -1.0, 1.0)
        goal = rot_z(self.targets[arm, 3]) @ self._nominal[arm]
        turn = Rotation.from_matrix(goal @ self.grip_mat(arm).T).as_rotvec()
        return np.concatenate([move, np.clip(turn / OSC_ROT_MAX, -1.0, 1.0), [self._gripper[arm]]])

    def simulate(self, actions: dict[str, np.ndarray]) -> None:
        """Move the commands, then one robosuite step (its OSC runs at 500 Hz inside) toward them."""
        for agent, a in actions.items():
            i = self._index(agent)
            self.apply_action(i, self.action_to_world(i, a))
        self._obs, _, _, _ = self.robosuite.step(np.concatenate([self.osc_action(i) for i in range(2)]))

    def _observe(self) -> dict[str, dict[str, np.ndarray]]:
        con = {}
        if self.obs_mode != "rgb":
            con["con/state"] = self.state_vector()
        if self.obs_mode != "state":
            con["con/camera_rgb"] = self._image("agentview")
        out = {}
        for agent in self.possible_agents:
            i = self._index(agent)
            o = {"ego/eef": self.ego_vector(i), **con}
            if self.obs_mode != "state":
                o["ego/wrist_rgb"] = self._image(f"robot{i}_eye_in_hand")
            out[agent] = o
        return out

    def ego_vector(self, arm: int) -> np.ndarray:
        return express(self.ego_state(arm), (0.0, 0.0, 0.0))

    def state_vector(self) -> np.ndarray:
        return express(self.con_fields(), (0.0, 0.0, 0.0))

    def _image(self, camera: str) -> np.ndarray:
        return np.ascontiguousarray(self._obs[f"{camera}_image"][::-1])  # robosuite's images are upside down

    def render(self) -> np.ndarray:
        """robosuite's ``agentview`` at ``render_size``, ``[H, W, 3]`` uint8. In ``obs_mode="state"``
        (no off-screen renderer built) a MuJoCo renderer is made on the first call, so nothing
        opens an EGL context before ``collect`` forks its workers."""
        h, w = self.render_size
        if self.obs_mode != "state":
            return np.ascontiguousarray(self.robosuite.sim.render(camera_name="agentview", height=h, width=w)[::-1])
        import mujoco

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.robosuite.sim.model._model, h, w)
            close_renderers_at_exit(self)
        self._renderer.update_scene(self.robosuite.sim.data._data, camera="agentview")
        return self._renderer.render()

    def close(self) -> None:
        """Free the renderers and robosuite's simulation; a second call does nothing."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.robosuite is not None:
            self.robosuite.close()
            self.robosuite = None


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
    REACHED = 0.012  # m
    YAW_TOL = 0.1  # rad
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
        """The yaw command putting arm ``arm``'s fingers across the pot's handle bars (the pot's y
        axis), the one of the two equivalent ones nearest the arm's nominal."""
        base = np.arctan2(env._nominal[arm][1, 0], env._nominal[arm][0, 0])  # nominal finger axis (site x)
        return float(wrap_angle(2 * (env.pot_yaw() + np.pi / 2 - base)) / 2)

    def _toward(self, env: Lift2Env, arm: int, goal: np.ndarray, speed: float) -> np.ndarray:
        """Command move (units of MAX_STEP) toward ``goal (x, y, z, yaw)``, at most ``speed``."""
        return np.clip((goal - env.targets[arm]) / env.MAX_STEP, -speed, speed)

    def act(self, env: Lift2Env) -> dict[str, np.ndarray]:
        actions = {}
        lifting = all(self.phase[arm] == "lift" for arm in range(2) if arm not in self.idle)
        heights = [env.handle_pos(h)[2] for h in range(2)]
        for arm in range(2):
            agent = env.possible_agents[arm]
            if arm in self.idle:
                actions[agent] = env.hold_action(agent)
                continue
            handle, yaw = env.handle_pos(arm), self.grasp_yaw(env, arm)
            grip, error = env.grip_pos(arm), abs(wrap_angle(env.grip_yaw(arm) - yaw))
            phase, gripper = self.phase[arm], -1.0
            if phase == "approach":
                goal = np.array([*handle[:2], handle[2] + self.above, yaw])
                if np.linalg.norm(grip - goal[:3]) < self.REACHED and error < self.YAW_TOL:
                    self.phase[arm] = "descend"
                move = self._toward(env, arm, goal, 1.0)
            elif phase == "descend":
                goal = np.array([*handle[:2], handle[2] - self.GRASP_DEPTH, yaw])
                if np.linalg.norm(grip - goal[:3]) < self.REACHED:
                    self.phase[arm] = "close"
                move = self._toward(env, arm, goal, 0.6)
            else:  # close, then lift together
                gripper, move = 1.0, np.zeros(4)
                self.closed[arm] += 1
                if phase == "close" and self.closed[arm] >= self.CLOSE_STEPS:
                    self.phase[arm] = "lift"
                if lifting:
                    move[2] = self.speed[arm] + self.tilt_gain * (np.mean(heights) - heights[arm]) / env.MAX_STEP[2]
            actions[agent] = env.action_from_world(arm, move, gripper)
        return actions
