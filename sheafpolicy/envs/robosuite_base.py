"""A robosuite two-Panda task as a :class:`~sheafpolicy.envs.base.MultiArmEnv`: what ``lift2`` and
``handover2`` share.

robosuite (1.5.2) is imported when the env is built, never by ``import sheafpolicy``. The env is
made with ``robosuite.make`` (no on-screen renderer; the off-screen one and camera observations
only for ``obs_mode`` "rgb" / "both") and keeps MultiArmEnv's action semantics, validation, spaces
and PettingZoo API; robosuite's simulation replaces the simple-shape
:class:`~sheafpolicy.envs.scene.Scene` (``env.scene`` does not exist here; ``env.robosuite`` is
robosuite's env).

Agent ``arm{i}`` is robosuite's robot ``i``. ``env_configuration="parallel"`` (default): both arms
on the table's -x side, arm 0 at -y; ``"opposed"``: the arms face each other across the table's y
axis. Observation (world frame; the task adds ``con/state``):

    ego/eef        float32 [8]   own grip site position (3), orientation quaternion (w, x, y, z;
                                 w >= 0) (4), finger opening (m) (1)
    ego/wrist_rgb  uint8 [H, W, 3]  own eye-in-hand camera          (obs_mode rgb / both)
    con/camera_rgb uint8 [H, W, 3]  robosuite's ``agentview`` camera (obs_mode rgb / both)

Action of one arm, ``(x, y, z, yaw, gripper)``: it moves the arm's command ``(x, y, z, yaw)`` --
the grip site's target position (world, m) and its yaw about the vertical relative to the arm's
nominal downward-pointing orientation (rad, in [-pi/2, pi/2]; roll and pitch stay nominal) -- by
``MAX_STEP`` per unit (``action_mode="delta"``) or is the command itself (``"absolute"``),
clamped to ``COMMAND_LOW..COMMAND_HIGH`` and to ``WINDUP`` of the measured pose, as in every
MultiArmEnv. Each control step (20 Hz) sends robosuite's default OSC_POSE controller (world
frame) the move from the measured pose to the command. The last component is MultiArmEnv's
gripper: ``> 0.5`` closes, ``< -0.5`` opens, between keeps.

A task sets ``ROBOSUITE_ENV`` and implements :meth:`~RobosuiteTwoArmEnv.setup_references`,
``reset_task`` (record the episode's start after robosuite's reset), ``con_fields``,
``update_metrics`` (which sets ``self.outcome``: "timeout" until the episode ends) and ``metrics``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from sheafpolicy.envs.base import CON_VIEWS, Field, MultiArmEnv, express, wrap_angle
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


class RobosuiteTwoArmEnv(MultiArmEnv):
    """Two Pandas in robosuite's ``ROBOSUITE_ENV`` (module docstring). Options beyond MultiArmEnv's:
    ``env_configuration`` ("parallel" or "opposed"); a subclass passes its own as ``task_options``."""

    ROBOSUITE_ENV = ""
    control_hz = 20
    ACTUATED = (0, 1, 2, 3)
    MAX_STEP = np.array([0.02, 0.02, 0.02, 0.15])
    WINDUP = 0.04
    COMMAND_LOW = np.array([-0.45, -0.6, 0.8, -np.pi / 2])
    COMMAND_HIGH = np.array([0.45, 0.6, 1.4, np.pi / 2])
    GRIPPER = True
    #: an expert's tolerances for a reached pose (:meth:`reached`): m, rad
    REACHED, YAW_TOL = 0.012, 0.1

    def __init__(self, task_options: dict, env_configuration: str = "parallel", obs_mode: str = "state",
                 con_view: str = "shared", image_size: int = 84, max_steps: int | None = None,
                 seed: int | None = None, action_mode: str = "delta", graph: str | None = None,
                 render_size: tuple[int, int] = (240, 320), render_mode: str = "rgb_array"):
        if env_configuration not in ENV_CONFIGURATIONS:
            raise ValueError(f"env_configuration must be one of {ENV_CONFIGURATIONS}, got {env_configuration!r}")
        if con_view != "shared":
            raise ValueError(f"{self.name} has only con_view='shared' (its state is in the world frame), got "
                             f"{con_view!r}; {CON_VIEWS} are the simple-arm scenes' views")
        self.env_configuration = env_configuration
        self.task_options = {"env_configuration": env_configuration, **task_options}
        super().__init__(2, obs_mode=obs_mode, image_size=image_size, max_steps=max_steps, seed=seed,
                         render_mode=render_mode, action_mode=action_mode, graph=graph, render_size=render_size)
        # ``make(name, **env.config)`` rebuilds it: only the options a robosuite task takes
        self.base_options = {k: self.base_options[k]
                             for k in ("obs_mode", "con_view", "image_size", "max_steps", "action_mode", "graph")}

    def robosuite_options(self) -> dict:
        """Extra keyword arguments of ``robosuite.make`` for this task (none by default)."""
        return {}

    def build_simulator(self) -> None:
        """robosuite's ``ROBOSUITE_ENV`` with OSC_POSE in the world frame (no Scene)."""
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        controller = load_composite_controller_config(controller="BASIC", robot="Panda")
        controller["body_parts"] = {"right": {**controller["body_parts"]["right"], "input_ref_frame": "world"}}
        images = self.obs_mode != "state"
        self.robosuite = robosuite.make(
            self.ROBOSUITE_ENV, robots=["Panda", "Panda"], env_configuration=self.env_configuration,
            controller_configs=controller, has_renderer=False, has_offscreen_renderer=images,
            use_camera_obs=images, camera_names=list(CAMERAS), camera_heights=self.image_size,
            camera_widths=self.image_size, control_freq=self.control_hz, horizon=10 ** 9, ignore_done=True,
            hard_reset=False, reward_shaping=False, **self.robosuite_options())
        if images:  # robosuite's off-screen context is open: close it before the EGL exit hooks
            close_renderers_at_exit(self)
        rs = self.robosuite
        m = rs.sim.model
        self._grip_sites = [m.site_name2id(f"gripper{i}_right_grip_site") for i in range(2)]
        self._finger_qpos = [r._ref_gripper_joint_pos_indexes["right"] for r in rs.robots]
        base_yaw = [np.arctan2(r.base_ori[1, 0], r.base_ori[0, 0]) for r in rs.robots]
        self._nominal = [rot_z(yaw) @ NOMINAL_GRIP for yaw in base_yaw]
        self._gripper = np.full(2, -1.0)
        self._obs: dict = {}
        self._renderer = None  # state mode: made by the first render()
        self.setup_references()

    def setup_references(self) -> None:
        """Look up the task's ids in robosuite's model (called once, after it is built)."""
        raise NotImplementedError

    # -- measured state -------------------------------------------------------------------------
    def grip_pos(self, arm: int) -> np.ndarray:
        return np.array(self.robosuite.sim.data.site_xpos[self._grip_sites[arm]])

    def grip_mat(self, arm: int) -> np.ndarray:
        return np.array(self.robosuite.sim.data.site_xmat[self._grip_sites[arm]]).reshape(3, 3)

    def grip_yaw(self, arm: int) -> float:
        """Measured yaw of arm ``arm``'s grip site relative to its nominal orientation (rad)."""
        rel = self.grip_mat(arm) @ self._nominal[arm].T
        return float(np.arctan2(rel[1, 0], rel[0, 0]))

    def yaw_across(self, arm: int, bar_yaw: float, prefer: float | None = None) -> float:
        """The yaw command putting arm ``arm``'s fingers across a horizontal bar of world yaw ``bar_yaw``
        (rad): of the two equivalent ones, the one nearest the arm's nominal (in [-pi/2, pi/2]), or with
        ``prefer`` the one in the command's range nearest ``prefer`` (both count for a bar within 0.2 rad
        of the range's edge, so the choice does not flip there)."""
        base = np.arctan2(self._nominal[arm][1, 0], self._nominal[arm][0, 0])  # nominal finger axis (site x)
        yaw = float(wrap_angle(2 * (bar_yaw + np.pi / 2 - base)) / 2)
        if prefer is None:
            return yaw
        low, high = self.COMMAND_LOW[3], self.COMMAND_HIGH[3]
        options = [y for y in (yaw - np.pi, yaw, yaw + np.pi) if low - 0.2 <= y <= high + 0.2]
        return float(np.clip(min(options, key=lambda y: abs(y - prefer)), low, high))

    def toward(self, arm: int, goal: np.ndarray, speed: float) -> np.ndarray:
        """The command move ``[4]`` (units of ``MAX_STEP``) toward ``goal (x, y, z, yaw)``, each
        component at most ``speed``: what an expert's action moves."""
        return np.clip((goal - self.targets[arm]) / self.MAX_STEP, -speed, speed)

    def reached(self, arm: int, goal: np.ndarray, yaw_tol: float = np.inf) -> bool:
        """Arm ``arm``'s grip site within ``REACHED`` of ``goal (x, y, z, yaw)``, its yaw within ``yaw_tol``."""
        return (np.linalg.norm(self.grip_pos(arm) - goal[:3]) < self.REACHED
                and abs(wrap_angle(self.grip_yaw(arm) - goal[3])) < yaw_tol)

    def grasp_move(self, arm: int, phase: str, point: np.ndarray, yaw: float, above: float) -> tuple[np.ndarray, str]:
        """An expert's grasp: in ``phase`` "approach" the move ``[4]`` to ``above`` over ``point`` at
        ``yaw`` (full speed), in "descend" onto ``point`` (0.6); and the next phase ("descend" once the
        approach is reached within ``YAW_TOL``, "close" once the descent is)."""
        if phase == "approach":
            goal = np.array([*point[:2], point[2] + above, yaw])
            return self.toward(arm, goal, 1.0), "descend" if self.reached(arm, goal, self.YAW_TOL) else phase
        goal = np.array([*point, yaw])
        return self.toward(arm, goal, 0.6), "close" if self.reached(arm, goal) else phase

    def finger_opening(self, arm: int) -> float:
        q = self.robosuite.sim.data.qpos[self._finger_qpos[arm]]
        return float(q[0] - q[1])

    # -- MultiArmEnv hooks --------------------------------------------------------------------
    def seed_robosuite(self, rng: np.random.Generator) -> None:
        """Make robosuite's reset (initial joint noise, object placement) draw from ``rng``."""
        rs = self.robosuite
        rs.rng = rs.placement_initializer.rng = rng

    def reset_simulation(self, rng: np.random.Generator) -> None:
        """robosuite's reset drawing from ``rng``, then the task's :meth:`reset_task`."""
        self.seed_robosuite(rng)
        self._obs = self.robosuite.reset()
        self._gripper[:] = -1.0
        self.outcome = "timeout"
        self.reset_task(rng)

    def ego_state(self, arm: int) -> list[Field]:
        return [Field("point3", self.grip_pos(arm), f"arm{arm}"), Field("scalar", quaternion(self.grip_mat(arm))),
                Field("scalar", self.finger_opening(arm))]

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
