"""``relay_n``: N >= 3 arms along a line pass a box hand to hand from one end to a goal at the other.

The arms stand on both sides of a line (``y = 0``), alternately south and north, ``SPACING``
apart along it: arm ``i`` at ``x_i = (i - (N - 1) / 2) SPACING``, ``y = -+BASE_OFFSET``, facing
the line. Each arm reaches only its span, ``|x - x_i| <= SPAN_HALF`` (its command is held there),
so neighbouring spans overlap by ``2 SPAN_HALF - SPACING`` and nothing else: the box must pass
through every arm. The tools are level at ``CARRY_Z``, and an arm holds the box by its side face
(south arms the south face, north arms the north one) with a gripper: closing it while the tip is
within ``CAPTURE`` of that face welds the box, level, to the tool (``grasp{i}``, re-aimed every
control step so the box stays at the tip as the arm turns), opening it lets go.

Each overlap ``k`` (arms ``k`` and ``k + 1``) has two equally good hand-off points, ``x`` at its
middle ``-+HANDOFF_OFFSET`` (``handoff_points(k)``). A hand-off succeeds only when both arms act
together: the receiver must be at the point and close its gripper before the giver opens its own,
or the box falls (``dropped``, the episode ends). A receiver waiting at the other point never
gets the box; the relay stalls (no progress of the box for ``STALL_STEPS`` steps ends the
episode). Success: the box within ``POS_TOL`` of the goal, held by the last arm, no arm-arm
contact; ``outcome`` names the failure otherwise. The natural agent graph is the chain
(``GRAPH``): only neighbours share an overlap (``graph=complete`` is an option, and a wrong fit).

Observations: ``ego/eef`` [5] own tip (x, y, z), gripper closed (0/1), holding the box (0/1);
``con/state`` [5 + 3N] box (x, y, z), goal (x, y) and every arm's tip (x, y, z). With
``con_view="partial"`` an arm sees the box only over its span (``+- VIEW_MARGIN``) and only its own
and its graph neighbours' tips (the chain's by default). Action [3]: the tip's (x, y) move (or target) and the gripper.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sheafpolicy.envs.arm import OBJECT_BITS, TABLE_BITS, WRIST_CAMERA_LEVEL
from sheafpolicy.envs.base import Field, MultiArmEnv, check_option
from sheafpolicy.envs.scene import SceneSpec

SPACING = 0.2
BASE_OFFSET = 0.3
SPAN_HALF = 0.16
HANDOFF_OFFSET = 0.045
CARRY_Z = 0.12
BOX_HALF = 0.025
#: the tip holds the box this far outside its face (the tool does not collide with the box it holds)
GRIP_GAP = 0.006
CAPTURE = 0.015
POS_TOL = 0.02
STALL_STEPS = 30
#: an arm sees the box while it lies over its span, give or take this margin (partial views)
VIEW_MARGIN = 0.05
#: the tips wait this far back from the line (m) when not holding
REST_BACK = 0.09
MAX_ARMS = 24


def side(arm: int) -> float:
    """``-1`` for the south arms (even), ``+1`` for the north ones: the side of the line each stands on."""
    return -1.0 if arm % 2 == 0 else 1.0


class RelayEnv(MultiArmEnv):
    """N arms along a line pass a box hand to hand (module docstring); action per arm = (dx, dy, grip)."""

    name = "relay_n"
    ACTUATED = (0, 1)
    GRIPPER = True
    GRAPH = "chain"
    MAX_STEP = np.array([0.03, 0.03, 0.02, 0.25])

    def __init__(self, n_arms: int = 4, max_steps: int | None = None, **kwargs):
        n_arms = check_option("n_arms", n_arms, integer=True, low=3)
        if n_arms > MAX_ARMS:
            raise ValueError(f"relay_n lays out at most {MAX_ARMS} arms (the largest N checked), got n_arms={n_arms}")
        self.xs = (np.arange(n_arms) - (n_arms - 1) / 2) * SPACING
        half = self.xs[-1] + SPAN_HALF + 0.1
        self.COMMAND_LOW = np.array([-half, -BASE_OFFSET, CARRY_Z - 0.05, -0.3])
        self.COMMAND_HIGH = np.array([half, BASE_OFFSET, CARRY_Z + 0.05, 0.3])
        self.task_options = {}
        # about 1.3x the expert's longest episode: the carry at its slowest, plus the hand-offs
        self.default_max_steps = int(40 + 13 * n_arms)
        super().__init__(n_arms=n_arms, max_steps=max_steps, **kwargs)
        m = self.scene.model
        self.box_qadr = m.jnt_qposadr[m.joint("box").id]
        self.welds = [m.equality(f"grasp{i}").id for i in range(n_arms)]
        self.l4 = [m.body(f"arm{i}/l4").id for i in range(n_arms)]
        self.closed = np.zeros(n_arms, bool)
        self.holding = np.zeros(n_arms, bool)

    def scene_spec(self) -> SceneSpec:
        ct, ca = OBJECT_BITS
        n = self.n_arms
        bases = [(x, side(i) * BASE_OFFSET, -side(i) * np.pi / 2) for i, x in enumerate(self.xs)]
        length = self.xs[-1] + SPAN_HALF + 0.25
        objects = (
            f'<body name="box" pos="0 0 {CARRY_Z}"><freejoint name="box"/>'
            f'<geom name="box" type="box" size="{BOX_HALF} {BOX_HALF} {BOX_HALF}" mass="0.05" '
            f'contype="{ct}" conaffinity="{ca}" rgba="0.9 0.55 0.15 1"/></body>'
            f'<body name="goal" mocap="true"><geom type="cylinder" size="{POS_TOL + BOX_HALF} 0.0005" '
            f'contype="0" conaffinity="0" rgba="0.2 0.8 0.3 0.5"/></body>'
        )
        # the hand-off points, drawn on the table (the same two in every episode)
        for k in range(n - 1):
            for x in self.handoff_points(k):
                objects += (f'<geom type="cylinder" size="0.008 0.0005" pos="{x:.4f} 0 0.0005" contype="0" '
                            f'conaffinity="0" rgba="0.3 0.3 0.8 0.6"/>')
        equality = "".join(f'<weld name="grasp{i}" body1="arm{i}/l4" body2="box" solref="0.02 1" active="false"/>'
                           for i in range(n))
        excludes = "".join(f'<exclude body1="arm{i}/l4" body2="box"/>' for i in range(n))
        tt, ta = TABLE_BITS
        table = (f'<geom name="table" type="box" size="{length:.3f} {BASE_OFFSET + 0.15} 0.02" pos="0 0 -0.02" '
                 f'material="table" contype="{tt}" conaffinity="{ta}"/>')
        return SceneSpec(bases=bases, objects=objects, equality=equality, contact=excludes, table=table,
                         table_half=(length, BASE_OFFSET + 0.15), wrist_camera=WRIST_CAMERA_LEVEL,
                         view_scale=max(1.0, length / 0.6), timestep=0.005, iterations=20)

    # -- geometry ---------------------------------------------------------------------------
    def handoff_points(self, k: int) -> tuple[float, float]:
        """The two hand-off ``x`` of overlap ``k`` (between arms ``k`` and ``k + 1``), west first."""
        mid = (self.xs[k] + self.xs[k + 1]) / 2
        return mid - HANDOFF_OFFSET, mid + HANDOFF_OFFSET

    def grip_point(self, arm: int, box_x: float) -> np.ndarray:
        """Where arm ``arm``'s tip holds the box when its centre is at ``(box_x, 0, CARRY_Z)``."""
        return np.array([box_x, side(arm) * (BOX_HALF + GRIP_GAP), CARRY_Z])

    def rest_point(self, arm: int, x: float | None = None) -> np.ndarray:
        """A tip pose back from the line, clear of the box (at ``x``, default the arm's base)."""
        return np.array([self.xs[arm] if x is None else x, side(arm) * (BOX_HALF + GRIP_GAP + REST_BACK), CARRY_Z])

    def command_bounds(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """Arm ``arm``'s span along the line, its own side of it (module docstring)."""
        low, high = self.COMMAND_LOW.copy(), self.COMMAND_HIGH.copy()
        low[0], high[0] = self.xs[arm] - SPAN_HALF, self.xs[arm] + SPAN_HALF
        if side(arm) < 0:
            high[1] = -(BOX_HALF + GRIP_GAP) + 0.005
        else:
            low[1] = BOX_HALF + GRIP_GAP - 0.005
        return low, high

    def box_pos(self) -> np.ndarray:
        return self.scene.data.qpos[self.box_qadr: self.box_qadr + 3].copy()

    # -- gripper ------------------------------------------------------------------------------
    def set_gripper(self, arm: int, command: float) -> None:
        if command > 0.5:
            self.closed[arm] = True
        elif command < -0.5:
            self.closed[arm] = False
        if not self.closed[arm] and self.holding[arm]:
            self._release(arm)
        elif self.closed[arm] and not self.holding[arm] and not self.dropped:
            tip = self.scene.data.site_xpos[self.scene.tip_ids[arm]]
            box = self.box_pos()
            if np.linalg.norm(tip - self.grip_point(arm, box[0]) - [0, box[1], box[2] - CARRY_Z]) <= CAPTURE:
                self.holding[arm] = True
        if self.holding[arm]:
            self._aim(arm)

    def _aim(self, arm: int) -> None:
        """Weld the box, level, to arm ``arm``'s tool with its face ``GRIP_GAP`` from the tip.

        The tool turns with the arm's base as the tip moves along the line; re-aiming the weld
        every control step keeps the box at the tip (a wrist that holds it level) instead of
        swinging it around the tool.
        """
        m, d = self.scene.model, self.scene.data
        l4, eq = self.l4[arm], self.welds[arm]
        held_at = d.site_xpos[self.scene.tip_ids[arm]] - [0.0, side(arm) * (BOX_HALF + GRIP_GAP), 0.0]
        m.eq_data[eq, :3] = 0.0
        m.eq_data[eq, 3:6] = d.xmat[l4].reshape(3, 3).T @ (held_at - d.xpos[l4])
        inv = np.zeros(4)
        mujoco.mju_negQuat(inv, d.xquat[l4])
        m.eq_data[eq, 6:10] = inv  # the box level: its orientation in the tool's frame is the tool's inverse
        d.eq_active[eq] = 1

    def _release(self, arm: int) -> None:
        self.scene.data.eq_active[self.welds[arm]] = 0
        self.holding[arm] = False

    # -- episode ------------------------------------------------------------------------------
    def reset_task(self, rng: np.random.Generator) -> None:
        d, m = self.scene.data, self.scene.model
        d.eq_active[:] = 0
        self.closed[:] = False
        self.holding[:] = False
        self.dropped = False
        start_x = self.xs[0] - rng.uniform(0.06, 0.10)
        self.goal = np.array([self.xs[-1] + rng.uniform(0.06, 0.10), 0.0])
        self.start_x = start_x
        d.qpos[self.box_qadr: self.box_qadr + 7] = [start_x, 0.0, CARRY_Z, 1, 0, 0, 0]
        d.mocap_pos[m.body_mocapid[m.body("goal").id]] = [*self.goal, 0.0]
        for i in range(self.n_arms):
            tip = self.grip_point(0, start_x) if i == 0 else self.rest_point(i, self.xs[i] + rng.uniform(-0.03, 0.03))
            self.scene.set_arm(i, tip, 0.0)
        mujoco.mj_forward(m, d)
        self.closed[0] = self.holding[0] = True
        self._aim(0)  # arm 0 starts holding the box
        self.best_x, self.progress_t, self.handoffs = start_x, 0, 0

    def ego_state(self, arm: int) -> list[Field]:
        return [Field("point3", self.scene.data.site_xpos[self.scene.tip_ids[arm]].copy()),
                Field("scalar", np.array([float(self.closed[arm]), float(self.holding[arm])]))]

    def con_fields(self) -> list[Field]:
        """What a camera over the line sees: the box, the goal and every arm's tip."""
        tips = self.scene.tips()
        return [Field("point3", self.box_pos(), "box"), Field("point2", self.goal),
                *(Field("point3", tips[i], f"arm{i}") for i in range(self.n_arms))]

    def in_view(self, arm: int, group: str, fields: list[Field]) -> bool:
        """The box is in view over the arm's span (``+- VIEW_MARGIN``); tips as in the base class."""
        if group == "box":
            return bool(abs(self.box_pos()[0] - self.xs[arm]) <= SPAN_HALF + VIEW_MARGIN)
        return super().in_view(arm, group, fields)

    # -- metrics ------------------------------------------------------------------------------
    def update_metrics(self) -> None:
        pos = self.box_pos()
        if not self.holding.any() and self._placed_once():
            self.dropped = True
        self.pos_err = float(np.linalg.norm(pos[:2] - self.goal))
        if pos[0] > self.best_x + 0.01:
            self.best_x, self.progress_t = float(pos[0]), self.t
        self.stalled = self.t - self.progress_t >= STALL_STEPS
        holders = np.flatnonzero(self.holding)
        if holders.size:  # hand-offs completed: the furthest arm that has held the box
            self.handoffs = max(self.handoffs, int(holders.max()))
        self.progress = float(np.clip((pos[0] - self.start_x) / (self.goal[0] - self.start_x), 0.0, 1.0))

    def _placed_once(self) -> bool:
        """After the reset's grasp (``update_metrics`` also runs before it)."""
        return hasattr(self, "best_x")

    def is_done(self) -> bool:
        return self.success() or self.dropped or self.stalled

    def success(self) -> bool:
        return (self.pos_err <= POS_TOL and bool(self.holding[-1]) and not self.dropped and not self.arm_collision)

    def outcome(self) -> str:
        """``success``, ``dropped`` (let go in a gap), ``stalled`` (no progress for ``STALL_STEPS``: a
        receiver at the other hand-off point), ``collision`` (arms touched) or ``timeout``."""
        if self.success():
            return "success"
        if self.dropped:
            return "dropped"
        if self.arm_collision:
            return "collision"
        return "stalled" if self.stalled else "timeout"

    def metrics(self) -> dict:
        return dict(pos_err=self.pos_err, progress=self.progress, handoffs=self.handoffs, dropped=bool(self.dropped),
                    stalled=bool(self.stalled), arm_collision=bool(self.arm_collision), outcome=self.outcome(),
                    success=self.success())

    def reward(self) -> float:
        return -self.pos_err


def move_towards(env: RelayEnv, arm: int, target: np.ndarray, speed: float, grip: float) -> np.ndarray:
    """Arm ``arm``'s action towards the tip position ``target`` (x, y) at ``speed`` (of ``MAX_STEP``),
    with the gripper command ``grip``."""
    step = (target[:2] - env.scene.tips()[arm][:2]) / env.MAX_STEP[:2]
    return env.action_from_world(arm, step * min(1.0, speed / max(np.linalg.norm(step), 1e-9)), grip)


class RelayExpert:
    """State feedback: every arm waits at its receiving point, the holder carries the box to the next
    overlap's hand-off point, the receiver closes its gripper when the box is there, the giver opens
    its own once the receiver holds it and backs off, then the receiver carries on.

    ``give[k]`` and ``receive[k]`` (``0`` west / ``1`` east) are where the giver and the receiver of
    overlap ``k`` mean to hand off: one draw per overlap, shared by both. ``independent=True`` draws
    them separately (the giver's and the receiver's choices then agree only by chance: the
    miscoordination of independent sampling).
    """

    SPEED = 0.8  # of MAX_STEP

    def __init__(self, rng: np.random.Generator | None = None, independent: bool = False):
        self.rng = rng or np.random.default_rng()
        self.independent = independent

    def reset(self, env: RelayEnv) -> None:
        n = env.n_arms
        shared = self.rng.integers(0, 2, n - 1)
        self.give = self.rng.integers(0, 2, n - 1) if self.independent else shared
        self.receive = self.rng.integers(0, 2, n - 1) if self.independent else shared
        self.speed = self.SPEED * self.rng.uniform(0.85, 1.15)
        self.done_giving = np.zeros(n, bool)

    def act(self, env: RelayEnv) -> dict[str, np.ndarray]:
        n, box = env.n_arms, env.box_pos()
        tips = env.scene.tips()
        actions = {}

        def move(arm: int, target: np.ndarray, grip: float) -> np.ndarray:
            return move_towards(env, arm, target, self.speed, grip)

        for i in range(n):
            if env.holding[i] and not self.done_giving[i]:
                if i > 0 and env.holding[i - 1]:  # just received: hold still until the giver has let go
                    actions[f"arm{i}"] = move(i, tips[i], 1.0)
                elif i == n - 1:  # the last arm carries to the goal
                    actions[f"arm{i}"] = move(i, env.grip_point(i, env.goal[0]), 1.0)
                else:
                    x = env.handoff_points(i)[self.give[i]]
                    receiver_in_place = np.linalg.norm(tips[i + 1] - env.grip_point(i + 1, box[0])) <= CAPTURE * 0.7
                    if abs(box[0] - x) <= 0.006 and receiver_in_place and env.holding[i + 1]:
                        self.done_giving[i] = True  # the receiver holds it: let go, then back off
                        actions[f"arm{i}"] = move(i, tips[i], -1.0)
                    else:
                        actions[f"arm{i}"] = move(i, env.grip_point(i, x), 1.0)
            elif i > 0 and not self.done_giving[i] and not env.holding[i]:  # waiting to receive
                x = env.handoff_points(i - 1)[self.receive[i - 1]]
                box_here = abs(box[0] - x) <= 0.006 and env.holding[i - 1]
                actions[f"arm{i}"] = move(i, env.grip_point(i, x), 1.0 if box_here else -1.0)
            else:
                actions[f"arm{i}"] = move(i, env.rest_point(i, tips[i][0]), -1.0)  # done: stay clear
        return actions


class OneArmCarrier:
    """The best a single arm can do: arm 0 (which starts holding the box) carries it towards the goal
    alone, the others stay back with their grippers open. Its span ends at the first overlap."""

    SPEED = RelayExpert.SPEED

    def reset(self, env: RelayEnv) -> None:
        pass

    def act(self, env: RelayEnv) -> dict[str, np.ndarray]:
        return {f"arm{i}": move_towards(env, i, env.grip_point(0, env.goal[0]) if i == 0 else env.rest_point(i),
                                        self.SPEED, 1.0 if i == 0 else -1.0) for i in range(env.n_arms)}
