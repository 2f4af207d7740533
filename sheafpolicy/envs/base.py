"""The PettingZoo ``ParallelEnv`` shared by all multi-arm tasks.

A task subclass builds its :class:`~sheafpolicy.envs.scene.SceneSpec`, places its objects
on reset, maps an agent's action to a tool-tip target and describes the consensus state
as typed fields (points, yaws, scalars) so that the ``con_view="local"`` variant can
express it in each agent's own base frame.

Observation of agent ``arm{i}`` (a flat dict, see docs/architecture.md):

    ego/eef        float32 [E]          own tool tip (and tool angle where the task uses it)
    ego/wrist_rgb  uint8 [H, W, 3]      own wrist camera            (obs_mode rgb / both)
    con/state      float32 [C]          scene state: objects, goal  (obs_mode state / both)
    con/camera_rgb uint8 [H, W, 3]      shared top camera, or the agent's own side camera
                                        when con_view="local"       (obs_mode rgb / both)

With ``con_view="local"`` points and angles are expressed in the agent's base frame,
Gaussian noise of std ``con_noise`` is added to ``con/state`` and with probability
``con_dropout`` per step the agent's consensus view is stale (repeats its last value).
Actions are in the same frame as the observation.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import mujoco
import numpy as np
from pettingzoo import ParallelEnv

from sheafpolicy.envs.scene import Scene, SceneSpec

OBS_MODES = ("state", "rgb", "both")
CON_VIEWS = ("shared", "local")


@dataclass
class Field:
    """One piece of the consensus state: ``kind`` is "point2", "point3", "yaw" or "scalar"."""

    kind: str
    value: np.ndarray | float

    def size(self) -> int:
        return {"point2": 2, "point3": 3, "yaw": 2}.get(self.kind, int(np.size(self.value)))


def express(fields: list[Field], origin: tuple[float, float, float]) -> np.ndarray:
    """Flatten ``fields`` in the frame with origin ``(x, y, yaw)``; yaws become ``(cos, sin)``."""
    x0, y0, yaw0 = origin
    c, s = np.cos(yaw0), np.sin(yaw0)
    out = []
    for f in fields:
        v = np.asarray(f.value, dtype=float)
        if f.kind in ("point2", "point3"):
            dx, dy = v[0] - x0, v[1] - y0
            out += [c * dx + s * dy, -s * dx + c * dy] + list(v[2:3])
        elif f.kind == "yaw":
            out += [np.cos(v - yaw0), np.sin(v - yaw0)]
        elif f.kind == "scalar":
            out += list(np.atleast_1d(v))
        else:
            raise ValueError(f"unknown field kind {f.kind!r}")
    return np.asarray(out, dtype=np.float32)


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class MultiArmEnv(ParallelEnv):
    """Base class; subclasses set ``name``, ``action_dim`` and implement the task hooks."""

    name = "multiarm"
    action_dim = 2
    control_hz = 10
    default_max_steps = 150

    def __init__(
        self,
        n_arms: int,
        obs_mode: str = "state",
        con_view: str = "shared",
        con_noise: float = 0.0,
        con_dropout: float = 0.0,
        image_size: int = 96,
        render_size: tuple[int, int] = (240, 320),
        max_steps: int | None = None,
        seed: int | None = None,
        render_mode: str = "rgb_array",
    ):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if con_view not in CON_VIEWS:
            raise ValueError(f"con_view must be one of {CON_VIEWS}, got {con_view!r}")
        if con_noise < 0 or not 0 <= con_dropout < 1:
            raise ValueError(f"need con_noise >= 0 and 0 <= con_dropout < 1, got {con_noise}, {con_dropout}")
        if con_view == "shared" and (con_noise > 0 or con_dropout > 0):
            raise ValueError("con_noise / con_dropout make each agent's view differ: use con_view='local'")
        self.n_arms = n_arms
        self.base_options = dict(n_arms=n_arms, obs_mode=obs_mode, con_view=con_view, con_noise=float(con_noise),
                                 con_dropout=float(con_dropout), image_size=int(image_size),
                                 max_steps=int(max_steps or self.default_max_steps))
        self.obs_mode, self.con_view = obs_mode, con_view
        self.con_noise, self.con_dropout = float(con_noise), float(con_dropout)
        self.image_size, self.render_size = int(image_size), tuple(render_size)
        self.max_steps = int(max_steps or self.default_max_steps)
        self.render_mode = render_mode
        self.possible_agents = [f"arm{i}" for i in range(n_arms)]
        self.agents: list[str] = []
        spec = self.scene_spec()
        spec.image_size = self.image_size
        self.scene = Scene(spec)
        self.n_substeps = max(1, round(1.0 / (self.control_hz * self.scene.model.opt.timestep)))
        self.metadata = {"name": self.name, "render_modes": ["rgb_array"], "render_fps": self.control_hz}
        self._rng = np.random.default_rng(seed)
        self._last_con: dict[int, dict[str, np.ndarray]] = {}
        self._obs_spaces: dict[str, gymnasium.spaces.Dict] = {}
        self.t = 0
        self._placed = False

    task_options: dict = {}

    @property
    def config(self) -> dict:
        """Every option needed to rebuild this env with ``make(self.name, **self.config)`` (JSON-able)."""
        return {**self.task_options, **self.base_options}

    def graph(self):
        """The agent graph the task is meant for (default: every pair of arms shares the workspace)."""
        from sheafpolicy.graph import AgentGraph

        return AgentGraph.complete(self.n_arms)

    # -- hooks for tasks ---------------------------------------------------------------
    def scene_spec(self) -> SceneSpec:
        raise NotImplementedError

    def reset_task(self, rng: np.random.Generator) -> None:
        """Place arms and objects (``self.scene.data`` is freshly reset)."""
        raise NotImplementedError

    def apply_action(self, arm: int, action_world: np.ndarray) -> None:
        """Turn an action (world frame, clipped to [-1, 1]) into servo targets."""
        raise NotImplementedError

    def ego_state(self, arm: int) -> list[Field]:
        raise NotImplementedError

    def con_fields(self) -> list[Field]:
        raise NotImplementedError

    def update_metrics(self) -> None:
        """Called after every control step."""
        raise NotImplementedError

    def metrics(self) -> dict:
        raise NotImplementedError

    def is_done(self) -> bool:
        """The task is complete (the episode terminates)."""
        raise NotImplementedError

    def reward(self) -> float:
        raise NotImplementedError

    #: the commanded tip stays this close to the measured one (no wind-up when blocked)
    WINDUP = 0.04

    def integrate_target(self, arm: int, delta_tip: np.ndarray, delta_tilt: float = 0.0,
                         tilt_range: tuple[float, float] = (-2.4, 0.3)) -> None:
        """Move arm ``arm``'s commanded ``(tip, tilt)`` in ``self.targets`` by the deltas and command it.

        Integrating the command (instead of adding to the measured tip) keeps a loaded arm
        from sagging step by step; the command is held within ``WINDUP`` of the measured tip.
        """
        tip = self.scene.data.site_xpos[self.scene.tip_ids[arm]]
        target = np.clip(self.targets[arm][:3] + delta_tip, tip - self.WINDUP, tip + self.WINDUP)
        target[2] = np.clip(target[2], 0.02, 0.45)
        tilt = self.scene.tool_elevation(arm)
        tilt = np.clip(self.targets[arm][3] + delta_tilt, tilt - 5 * self.WINDUP, tilt + 5 * self.WINDUP)
        self.targets[arm] = np.array([*target, np.clip(tilt, *tilt_range)])
        self.scene.command_arm(arm, target, self.targets[arm][3])

    # -- frames --------------------------------------------------------------------------
    def frame(self, arm: int) -> tuple[float, float, float]:
        """Origin ``(x, y, yaw)`` of the frame arm ``arm`` observes and acts in."""
        return tuple(self.scene.base_pose[arm]) if self.con_view == "local" else (0.0, 0.0, 0.0)

    def action_to_world(self, arm: int, action: np.ndarray) -> np.ndarray:
        yaw = self.frame(arm)[2]
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0).copy()
        c, s = np.cos(yaw), np.sin(yaw)
        a[0], a[1] = c * a[0] - s * a[1], s * a[0] + c * a[1]
        return a

    def action_from_world(self, arm: int, action_world: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`action_to_world` (what an expert computing in the world frame emits)."""
        yaw = self.frame(arm)[2]
        a = np.asarray(action_world, dtype=float).copy()
        c, s = np.cos(yaw), np.sin(yaw)
        a[0], a[1] = c * a[0] + s * a[1], -s * a[0] + c * a[1]
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    # -- spaces ----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Dict:
        i = self._index(agent)
        if agent in self._obs_spaces:
            return self._obs_spaces[agent]
        if not self._placed:  # before the first reset: any valid state gives the shapes
            self._place(np.random.default_rng(0))
        spaces = {"ego/eef": gymnasium.spaces.Box(-np.inf, np.inf, (sum(f.size() for f in self.ego_state(i)),), np.float32)}
        img = gymnasium.spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        if self.obs_mode in ("rgb", "both"):
            spaces["ego/wrist_rgb"] = img
            spaces["con/camera_rgb"] = img
        if self.obs_mode in ("state", "both"):
            size = sum(f.size() for f in self.con_fields())
            spaces["con/state"] = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self._obs_spaces[agent] = gymnasium.spaces.Dict(spaces)
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        self._index(agent)
        return gymnasium.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)

    def _index(self, agent: str) -> int:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")
        return int(agent[3:])

    # -- API ---------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._place(self._rng)
        self.agents = list(self.possible_agents)
        return self._observe(), {a: self.metrics() for a in self.agents}

    def _place(self, rng: np.random.Generator) -> None:
        mujoco.mj_resetData(self.scene.model, self.scene.data)
        self.reset_task(rng)
        mujoco.mj_forward(self.scene.model, self.scene.data)
        self.t = 0
        self._last_con = {}
        self.arm_collision = False
        self.update_metrics()
        self._placed = True

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"missing actions for {sorted(missing)}")
        m, d = self.scene.model, self.scene.data
        ctrl_start = d.ctrl.copy()
        for agent in self.agents:
            a = np.asarray(actions[agent], dtype=float)
            if a.shape != (self.action_dim,):
                raise ValueError(f"action of {agent} must have shape ({self.action_dim},), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"action of {agent} is not finite: {a}")
            i = self._index(agent)
            self.apply_action(i, self.action_to_world(i, a))
        # Servo targets move linearly over the control period (no stop-and-go kicks).
        ctrl_end = d.ctrl.copy()
        for k in range(self.n_substeps):
            d.ctrl[:] = ctrl_start + (k + 1) / self.n_substeps * (ctrl_end - ctrl_start)
            mujoco.mj_step(m, d)
            if self.scene.any_arm_contact():
                self.arm_collision = True
        self.t += 1
        self.update_metrics()
        done = self.is_done()
        trunc = self.t >= self.max_steps
        obs = self._observe()
        r = self.reward()
        info = self.metrics()
        agents = self.agents
        if done or trunc:
            self.agents = []
        return (obs, {a: r for a in agents}, {a: done for a in agents},
                {a: trunc and not done for a in agents}, {a: dict(info) for a in agents})

    def state(self) -> np.ndarray:
        """Centralized view (CDP baseline): every arm's ego state and the world-frame scene state."""
        ego = [express(self.ego_state(i), (0.0, 0.0, 0.0)) for i in range(self.n_arms)]
        return np.concatenate(ego + [express(self.con_fields(), (0.0, 0.0, 0.0))])

    def render(self) -> np.ndarray:
        h, w = self.render_size
        return self.scene.render("top", h, w)

    def close(self) -> None:
        self.scene.close()

    # -- observation assembly ----------------------------------------------------------------
    def _observe(self) -> dict[str, dict[str, np.ndarray]]:
        fields = self.con_fields() if self.obs_mode != "rgb" else None
        shared_img = None
        if self.obs_mode != "state" and self.con_view == "shared":
            shared_img = self.scene.render("top", self.image_size, self.image_size)
        out = {}
        for agent in self.possible_agents:
            i = self._index(agent)
            o = {"ego/eef": express(self.ego_state(i), self.frame(i))}
            con = {}
            if fields is not None:
                v = express(fields, self.frame(i))
                if self.con_noise > 0:
                    v = v + self._rng.normal(0.0, self.con_noise, v.shape).astype(np.float32)
                con["con/state"] = v
            if self.obs_mode != "state":
                o["ego/wrist_rgb"] = self.scene.render(f"{agent}/wrist", self.image_size, self.image_size)
                con["con/camera_rgb"] = (
                    shared_img if shared_img is not None
                    else self.scene.render(f"{agent}/side", self.image_size, self.image_size)
                )
            if self.con_dropout > 0 and i in self._last_con and self._rng.random() < self.con_dropout:
                con = self._last_con[i]
            self._last_con[i] = con
            o.update(con)
            out[agent] = o
        return out
