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
``con_view="partial"`` is ``"local"`` with a partial ``con/state``: each arm sees an object only
while it is in view (:meth:`MultiArmEnv.in_view`: within the arm's reach unless the task says
otherwise) and only its own and its graph neighbours' tool tips (``env.graph()``); a field out of
view is zero-filled and one visibility flag (1 seen, 0 not) per field group is appended, so the
shape never changes.
Actions are in the same frame as the observation. Each arm has a *command* ``(x, y, z, tilt)``
(tool-tip target and tool elevation) that its servos track; a task moves some of its components
(``ACTUATED``). ``action_mode="delta"`` (default): an action in ``[-1, 1]`` moves the command by
``MAX_STEP`` per unit; ``"absolute"``: the action is the commanded components themselves (metres,
radians); ``"relative"``: the action is the command's offset from the measured tip
(:meth:`MultiArmEnv.measured_command`; metres, radians), which for a compliant tip is the spring's
stretch, so the force it pushes with is ``kp * action``. Every mode keeps the command within
``COMMAND_LOW..COMMAND_HIGH`` and within ``WINDUP`` of the measured tip (no wind-up when an arm
is blocked). A task with ``GRIPPER``
has one more action component, last, the same in both modes: ``> 0.5`` closes the arm's gripper,
``< -0.5`` opens it, anything between keeps it as it is (so ``hold_action`` keeps it too).
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import mujoco
import numpy as np
from pettingzoo import ParallelEnv

from sheafpolicy.envs.scene import Scene, SceneSpec

OBS_MODES = ("state", "rgb", "both")
CON_VIEWS = ("shared", "local", "partial")
ACTION_MODES = ("delta", "absolute", "relative")


def check_option(name: str, value, *, integer: bool = False, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False):
    """``value`` as an int or float, or a ``ValueError`` that names the option and its allowed range.

    ``low``/``high`` bound it (open bounds with ``low_open``/``high_open``); NaN and infinities are refused.
    """
    bounds = (f"{'(' if low_open else '['}{'-inf' if low is None else low}, "
              f"{'inf' if high is None else high}{')' if high_open else ']'}")
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be {kind} in {bounds}, got {value!r}")
    if integer and float(value) != int(value):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    v = int(value) if integer else float(value)
    if not np.isfinite(v) or (low is not None and (v <= low if low_open else v < low)) or (
            high is not None and (v >= high if high_open else v > high)):
        raise ValueError(f"{name} must be {kind} in {bounds}, got {value!r}")
    return v


@dataclass
class Field:
    """One piece of an observed state: ``kind`` is "point2", "point3" (positions), "vector2" (a planar
    direction or displacement: rotated into a local frame, not moved), "yaw" or "scalar".

    ``group`` says what the field shows, for partial views: ``None`` (always seen, e.g. the goal),
    ``"arm{j}"`` (arm ``j``'s tool tip) or the name of an object (seen while it is in view)."""

    kind: str
    value: np.ndarray | float
    group: str | None = None

    def size(self) -> int:
        return {"point2": 2, "point3": 3, "vector2": 2, "yaw": 2}.get(self.kind, int(np.size(self.value)))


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
        elif f.kind == "vector2":
            out += [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
        elif f.kind == "yaw":
            out += [np.cos(v - yaw0), np.sin(v - yaw0)]
        elif f.kind == "scalar":
            out += list(np.atleast_1d(v))
        else:
            raise ValueError(f"unknown field kind {f.kind!r}")
    return np.asarray(out, dtype=np.float32)


def view_groups(fields: list[Field]) -> list[str]:
    """The field groups a partial view can hide, in order of first appearance (one flag each)."""
    return list(dict.fromkeys(f.group for f in fields if f.group is not None))


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class MultiArmEnv(ParallelEnv):
    """Base class; subclasses set ``name``, ``ACTUATED`` (and the command constants) and implement the task hooks."""

    name = "multiarm"
    control_hz = 10
    default_max_steps = 150
    #: indices into the command ``(x, y, z, tilt)`` that an action moves
    ACTUATED: tuple[int, ...] = (0, 1, 2)
    #: command change per control step at |action| = 1 (m, m, m, rad)
    MAX_STEP = np.array([0.02, 0.02, 0.02, 0.25])
    #: the command stays this close to the measured tip (m; tilt: 5x this in rad)
    WINDUP = 0.04
    #: bounds of the command in the world frame (m, m, m, rad)
    COMMAND_LOW = np.array([-0.6, -0.6, 0.02, -2.4])
    COMMAND_HIGH = np.array([0.6, 0.6, 0.45, 0.3])
    #: the action has a last gripper component (module docstring) that :meth:`set_gripper` receives
    GRIPPER = False
    #: the agent graph the task is meant for, a :func:`~sheafpolicy.graph.parse_graph` spec
    GRAPH = "complete"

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
        action_mode: str = "delta",
        graph: str | None = None,
    ):
        for name, value, allowed in (("obs_mode", obs_mode, OBS_MODES), ("con_view", con_view, CON_VIEWS),
                                     ("action_mode", action_mode, ACTION_MODES), ("render_mode", render_mode,
                                                                                 ("rgb_array",))):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        con_noise = check_option("con_noise", con_noise, low=0.0)
        con_dropout = check_option("con_dropout", con_dropout, low=0.0, high=1.0, high_open=True)
        if con_view == "shared" and (con_noise > 0 or con_dropout > 0):
            raise ValueError("con_noise / con_dropout make each agent's view differ: use con_view='local' or 'partial'")
        image_size = check_option("image_size", image_size, integer=True, low=8, high=1024)
        max_steps = self.default_max_steps if max_steps is None else check_option(
            "max_steps", max_steps, integer=True, low=1)
        if seed is not None:
            seed = check_option("seed", seed, integer=True, low=0)
        if (not isinstance(render_size, (tuple, list)) or len(render_size) != 2
                or not all(isinstance(v, (int, np.integer)) and 8 <= v <= 4096 for v in render_size)):
            raise ValueError(f"render_size must be (height, width) in pixels, got {render_size!r}")
        self.n_arms = check_option("n_arms", n_arms, integer=True, low=1)
        from sheafpolicy.graph import parse_graph

        self._graph, self.graph_spec = parse_graph(self.GRAPH if graph is None else graph, self.n_arms)
        self.obs_mode, self.con_view, self.action_mode = obs_mode, con_view, action_mode
        self.con_noise, self.con_dropout = con_noise, con_dropout
        self.image_size, self.render_size = image_size, tuple(int(v) for v in render_size)
        self.max_steps = max_steps
        self.base_options = dict(n_arms=self.n_arms, obs_mode=obs_mode, con_view=con_view, con_noise=con_noise,
                                 con_dropout=con_dropout, image_size=image_size, max_steps=max_steps,
                                 action_mode=action_mode, graph=self.graph_spec)
        self.render_mode = render_mode
        self.possible_agents = [f"arm{i}" for i in range(self.n_arms)]
        self.agents: list[str] = []
        self.build_simulator()
        self.metadata = {"name": self.name, "render_modes": ["rgb_array"], "render_fps": self.control_hz}
        self._rng = np.random.default_rng(seed)
        self._last_con: dict[int, dict[str, np.ndarray]] = {}
        self._obs_spaces: dict[str, gymnasium.spaces.Dict] = {}
        self._action_spaces: dict[str, gymnasium.spaces.Box] = {}
        self.targets = np.zeros((self.n_arms, 4))
        self.t = 0
        self._placed = False
        self._reset_called = False
        self._neighbours = [set(self._graph.neighbors(i)) for i in range(self.n_arms)]

    task_options: dict = {}

    @property
    def action_dim(self) -> int:
        return len(self.ACTUATED) + int(self.GRIPPER)

    @property
    def config(self) -> dict:
        """Every option needed to rebuild this env with ``make(self.name, **self.config)`` (JSON-able)."""
        return {**self.task_options, **self.base_options}

    def graph(self):
        """The scene's agent graph: the ``graph`` option (a :func:`~sheafpolicy.graph.parse_graph` spec),
        by default the one the task is meant for (``GRAPH``; every pair of arms shares the workspace
        unless the task says otherwise). It decides whose tips a partial view shows and is the
        dataset's graph (``collect``), the default training graph."""
        return self._graph

    def build_simulator(self) -> None:
        """Build what the env simulates, once, after the options are checked: the task's
        :class:`Scene` (a robosuite task builds its robosuite env instead)."""
        spec = self.scene_spec()
        spec.image_size = self.image_size
        self.scene = Scene(spec)
        self.n_substeps = max(1, round(1.0 / (self.control_hz * self.scene.model.opt.timestep)))

    # -- hooks for tasks ---------------------------------------------------------------
    def scene_spec(self) -> SceneSpec:
        raise NotImplementedError

    def reset_task(self, rng: np.random.Generator) -> None:
        """Place arms and objects (``self.scene.data`` is freshly reset); the commands start at the arms' poses."""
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

    def set_gripper(self, arm: int, command: float) -> None:
        """A ``GRIPPER`` task's hook: the gripper component of arm ``arm``'s action (module docstring)."""
        raise NotImplementedError

    def in_view(self, arm: int, group: str, fields: list[Field]) -> bool:
        """Whether arm ``arm`` sees the field group ``group`` now (partial views): its own and its graph
        neighbours' tips; an object while its first position lies within the arm's reach."""
        if group.startswith("arm") and group[3:].isdigit():
            j = int(group[3:])
            return j == arm or j in self._neighbours[arm]
        point = next(np.asarray(f.value, dtype=float) for f in fields if f.group == group and f.kind.startswith("point"))
        g = self.scene.geometry
        return bool(np.linalg.norm(point[:2] - self.scene.base_pose[arm, :2]) <= g.reach + g.tool)

    # -- commands ------------------------------------------------------------------------
    def measured_command(self, arm: int) -> np.ndarray:
        """The command ``[4]`` (world) that arm ``arm`` is at now: its measured tool tip and tool elevation."""
        return np.array([*self.scene.data.site_xpos[self.scene.tip_ids[arm]], self.scene.tool_elevation(arm)])

    def send_command(self, arm: int, command: np.ndarray) -> None:
        """Hand a clamped command ``[4]`` to arm ``arm``'s servos."""
        self.scene.command_arm(arm, command[:3], command[3])

    def set_command(self, arm: int, command: np.ndarray) -> None:
        """Clamp ``command [4]`` (world) to the bounds and within the wind-up limit of
        :meth:`measured_command`, store and send it."""
        measured, reach = self.measured_command(arm), self.command_reach()
        cmd = np.clip(np.clip(command, measured - reach, measured + reach), *self.command_bounds(arm))
        self.targets[arm] = cmd
        self.send_command(arm, cmd)

    def command_reach(self) -> np.ndarray:
        """How far ``[4]`` a command may lead the measured one (the wind-up limit; tilt 5x ``WINDUP``)."""
        return np.array([self.WINDUP] * 3 + [5 * self.WINDUP])

    def command_bounds(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """World-frame bounds ``(low, high)`` of arm ``arm``'s command (``COMMAND_LOW/HIGH``; a task may
        give each arm its own reach)."""
        return self.COMMAND_LOW, self.COMMAND_HIGH

    def apply_action(self, arm: int, action_world: np.ndarray) -> None:
        """Move arm ``arm``'s command by a world-frame action (already checked and clipped)."""
        if self.GRIPPER:
            self.set_gripper(arm, float(action_world[-1]))
            action_world = action_world[:-1]
        cmd = self.targets[arm].copy()
        idx = list(self.ACTUATED)
        if self.action_mode == "delta":
            cmd[idx] = cmd[idx] + self.MAX_STEP[idx] * action_world
        elif self.action_mode == "relative":
            cmd[idx] = self.measured_command(arm)[idx] + action_world
        else:
            cmd[idx] = action_world
        self.set_command(arm, cmd)

    # -- frames --------------------------------------------------------------------------
    def frame(self, arm: int) -> tuple[float, float, float]:
        """Origin ``(x, y, yaw)`` of the frame arm ``arm`` observes and acts in."""
        return tuple(self.scene.base_pose[arm]) if self.con_view != "shared" else (0.0, 0.0, 0.0)

    def _to_frame(self, arm: int, a: np.ndarray, inverse: bool) -> np.ndarray:
        """Rotate (delta, relative) or move (absolute) the action's x, y between the world and ``arm``'s frame."""
        x0, y0, yaw = self.frame(arm)
        a = np.asarray(a, dtype=float).copy()
        c, s = np.cos(yaw), np.sin(-yaw if inverse else yaw)
        absolute = self.action_mode == "absolute"
        if inverse and absolute:
            a[0], a[1] = a[0] - x0, a[1] - y0
        a[0], a[1] = c * a[0] - s * a[1], s * a[0] + c * a[1]
        if not inverse and absolute:
            a[0], a[1] = a[0] + x0, a[1] + y0
        return a

    def action_to_world(self, arm: int, action: np.ndarray) -> np.ndarray:
        """An agent's action (its own frame) as a world-frame action, clipped to the action space."""
        space = self.action_space(self.possible_agents[arm])
        return self._to_frame(arm, np.clip(np.asarray(action, dtype=float), space.low, space.high), inverse=False)

    def action_from_world(self, arm: int, delta_world: np.ndarray, gripper: float = 0.0) -> np.ndarray:
        """The action (arm's frame, this env's ``action_mode``) that moves arm ``arm``'s command by
        ``MAX_STEP * delta_world`` (world frame, unitless, clipped to [-1, 1]): what an expert emits.
        ``gripper`` is the last component of a ``GRIPPER`` task's action (0 keeps the gripper)."""
        delta = np.clip(np.asarray(delta_world, dtype=float), -1.0, 1.0)
        idx = list(self.ACTUATED)
        if self.action_mode == "absolute":
            delta = self.targets[arm][idx] + self.MAX_STEP[idx] * delta
        elif self.action_mode == "relative":
            delta = self.targets[arm][idx] + self.MAX_STEP[idx] * delta - self.measured_command(arm)[idx]
        action = self._to_frame(arm, delta, inverse=True)
        if self.GRIPPER:
            action = np.append(action, gripper)
        space = self.action_space(self.possible_agents[arm])
        return np.clip(action, space.low, space.high).astype(np.float32)

    def hold_action(self, agent: str) -> np.ndarray:
        """The action that keeps ``agent``'s command (and gripper) where it is now."""
        return self.action_from_world(self._index(agent), np.zeros(len(self.ACTUATED)))

    def perturb_action(self, agent: str, action: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
        """``action`` with its command moved by Gaussian noise, clipped to the action space.

        ``a' = clip(a + std * MAX_STEP * eps)`` with ``eps ~ N(0, I)`` per actuated component
        (absolute and relative actions, metres / radians), or ``a + std * eps`` (delta actions, whose unit is
        ``MAX_STEP``): the same perturbation of the command in both modes. A gripper component is
        left as it is. Used to collect demonstrations off the expert's own path (DART).
        """
        i = self._index(agent)
        out = np.asarray(action, dtype=float).copy()
        idx = list(self.ACTUATED)
        scale = np.ones(len(idx)) if self.action_mode == "delta" else self.MAX_STEP[idx]
        out[:len(idx)] += std * scale * rng.standard_normal(len(idx))
        space = self.action_space(self.possible_agents[i])
        return np.clip(out, space.low, space.high).astype(np.float32)

    # -- spaces ----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Dict:
        self._index(agent)
        if agent in self._obs_spaces:
            return self._obs_spaces[agent]
        if not self._placed:  # before the first reset: any valid state gives the shapes
            self._place(np.random.default_rng(0))
        i = self._index(agent)
        spaces = {"ego/eef": gymnasium.spaces.Box(-np.inf, np.inf, (sum(f.size() for f in self.ego_state(i)),), np.float32)}
        img = gymnasium.spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        if self.obs_mode in ("rgb", "both"):
            spaces["ego/wrist_rgb"] = img
            spaces["con/camera_rgb"] = img
        if self.obs_mode in ("state", "both"):
            fields = self.con_fields()
            size = sum(f.size() for f in fields) + (len(view_groups(fields)) if self.con_view == "partial" else 0)
            spaces["con/state"] = gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self._obs_spaces[agent] = gymnasium.spaces.Dict(spaces)
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        """``[-1, 1]^A`` (delta), the command bounds (absolute) or the wind-up box ``+-command_reach``
        (relative) in the agent's frame; one object per agent."""
        i = self._index(agent)
        if agent not in self._action_spaces:
            idx = list(self.ACTUATED)
            if self.action_mode == "delta":
                low, high = -np.ones(len(idx)), np.ones(len(idx))
            else:  # the box around the world bounds' corners, seen from the agent's frame
                reach = self.command_reach()[idx]
                lo, hi = (bound[idx] for bound in self.command_bounds(i)) if self.action_mode == "absolute" else (-reach, reach)
                corners = np.array(np.meshgrid(*[[lo[k], hi[k]] for k in range(len(idx))])).reshape(len(idx), -1).T
                local = np.array([self._to_frame(i, c, inverse=True) for c in corners])
                low, high = local.min(0), local.max(0)
            if self.GRIPPER:
                low, high = np.append(low, -1.0), np.append(high, 1.0)
            self._action_spaces[agent] = gymnasium.spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                                              dtype=np.float32)
        return self._action_spaces[agent]

    def _index(self, agent: str) -> int:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")
        return int(agent[3:])

    # -- API ---------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(check_option("seed", seed, integer=True, low=0))
        self._place(self._rng)
        self._reset_called = True
        self.agents = list(self.possible_agents)
        return self._observe(), {a: self.metrics() for a in self.agents}

    def reset_simulation(self, rng: np.random.Generator) -> None:
        """Reset the physics and place the task's objects (:meth:`reset_task`) with ``rng``."""
        mujoco.mj_resetData(self.scene.model, self.scene.data)
        self.reset_task(rng)
        mujoco.mj_forward(self.scene.model, self.scene.data)

    def _place(self, rng: np.random.Generator) -> None:
        self.reset_simulation(rng)
        self.targets = np.array([self.measured_command(i) for i in range(self.n_arms)])
        self.t = 0
        self._last_con = {}
        self.arm_collision = False
        self.update_metrics()
        self._placed = True

    def _checked_actions(self, actions) -> dict[str, np.ndarray]:
        """Every live agent's action as a float array, or a ``ValueError`` before any is applied."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"missing actions for {sorted(missing)}")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions for agents that are not live: {sorted(map(str, unknown))}; "
                             f"live agents are {self.agents}")
        checked = {}
        for agent in self.agents:
            a = np.asarray(actions[agent], dtype=float)
            if a.shape != (self.action_dim,):
                raise ValueError(f"action of {agent} must have shape ({self.action_dim},), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"action of {agent} is not finite: {a}")
            checked[agent] = a
        return checked

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        self.simulate(self._checked_actions(actions))
        self.t += 1
        self.update_metrics()
        done = bool(self.is_done())
        trunc = self.t >= self.max_steps
        obs = self._observe()
        r = float(self.reward())
        info = self.metrics()
        agents = self.agents
        if done or trunc:
            self.agents = []
        return (obs, {a: r for a in agents}, {a: done for a in agents},
                {a: trunc and not done for a in agents}, {a: dict(info) for a in agents})

    def simulate(self, actions: dict[str, np.ndarray]) -> None:
        """Apply every agent's checked action and advance the physics by one control step."""
        m, d = self.scene.model, self.scene.data
        ctrl_start = d.ctrl.copy()
        for agent, a in actions.items():
            i = self._index(agent)
            self.apply_action(i, self.action_to_world(i, a))
        # Servo targets move linearly over the control period (no stop-and-go kicks).
        ctrl_end = d.ctrl.copy()
        for k in range(self.n_substeps):
            d.ctrl[:] = ctrl_start + (k + 1) / self.n_substeps * (ctrl_end - ctrl_start)
            mujoco.mj_step(m, d)
            if self.scene.any_arm_contact():
                self.arm_collision = True

    def state(self) -> np.ndarray:
        """Centralized view (CDP baseline): every arm's ego state and the world-frame scene state."""
        if not self._reset_called:
            raise RuntimeError("state() called before reset(); call reset() first")
        ego = [express(self.ego_state(i), (0.0, 0.0, 0.0)) for i in range(self.n_arms)]
        return np.concatenate(ego + [express(self.con_fields(), (0.0, 0.0, 0.0))])

    def render(self) -> np.ndarray:
        h, w = self.render_size
        return self.scene.render("top", h, w)

    def close(self) -> None:
        self.scene.close()

    # -- observation assembly ----------------------------------------------------------------
    def _partial(self, arm: int, fields: list[Field], v: np.ndarray) -> np.ndarray:
        """``v`` (``fields`` expressed for ``arm``) with the groups out of view zeroed, and the flags appended."""
        groups = view_groups(fields)
        seen = {g: self.in_view(arm, g, fields) for g in groups}
        mask = np.concatenate([np.full(f.size(), f.group is None or seen[f.group], np.float32) for f in fields])
        return np.concatenate([v * mask, np.array([seen[g] for g in groups], np.float32)])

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
                if self.con_view == "partial":
                    v = self._partial(i, fields, v)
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
