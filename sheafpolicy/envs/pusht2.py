"""``pusht2``: two arms push a T-block to a goal position while keeping its initial yaw.

Two arms stand side by side at the near edge; their tools point down and slide at a fixed
height.  The goal is a translation of the T (goal yaw = initial yaw).  Metrics per step:
position error, yaw error against the initial yaw (max over the episode and final),
coverage of the goal T and arm-arm collision.  ``friction="asymmetric"`` gives the left
and right halves of the T's underside different friction (the paper's OOD case).

Success: position error <= ``POS_TOL``, final yaw error <= ``YAW_TOL``, max yaw error over
the episode <= ``MAX_YAW_TOL`` and no arm-arm contact.  The episode terminates as soon as
position and yaw are within tolerance.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sheafpolicy.envs.arm import OBJECT_BITS
from sheafpolicy.envs.base import Field, MultiArmEnv, wrap_angle
from sheafpolicy.envs.scene import SceneSpec

POS_TOL = 0.015
YAW_TOL = np.deg2rad(5.0)
MAX_YAW_TOL = np.deg2rad(15.0)
TIP_HEIGHT = 0.02
MAX_STEP = 0.02  # metres of tip motion per control step at |action| = 1

# T geometry in its own frame (origin at the centre of mass): two rectangles (cx, cy, hx, hy).
_BAR = (0.0, 0.0343, 0.08, 0.02)
_STEM = (0.0, -0.0457, 0.02, 0.06)
T_HALF_HEIGHT = 0.015
HEADING_SPREAD = np.deg2rad(10.0)
YAW_SPREAD = np.deg2rad(25.0)
AWAY_FROM_ARMS = np.array([0.0, 1.0])
#: lateral positions (T frame x) of the two contact lines for a push along the T's local
#: +-y axis: the rays meet the flat bar faces (beside the stem, or its top face).
_CONTACT_LINES = (-0.05, 0.05)
T_GROUP = 2


def t_block_xml(friction_left: float, friction_right: float, mass: float = 0.2) -> str:
    """Free T body ``tblock`` from four boxes: left/right halves of bar and stem."""
    ct, ca = OBJECT_BITS
    boxes = []
    for cx, cy, hx, hy in (_BAR, _STEM):
        for side, mu in ((-1, friction_left), (1, friction_right)):
            boxes.append(
                f'<geom type="box" pos="{cx + side * hx / 2:.4f} {cy:.4f} 0" size="{hx / 2:.4f} {hy:.4f} {T_HALF_HEIGHT}" '
                f'friction="{mu} 0.005 0.0001" group="{T_GROUP}" contype="{ct}" conaffinity="{ca}" '
                f'mass="{mass / 4:.4f}" rgba="0.55 0.6 0.7 1"/>'
            )
    goal = []
    for cx, cy, hx, hy in (_BAR, _STEM):
        goal.append(
            f'<geom type="box" pos="{cx:.4f} {cy:.4f} 0.0005" size="{hx:.4f} {hy:.4f} 0.0005" '
            f'contype="0" conaffinity="0" rgba="0.2 0.8 0.3 0.45"/>'
        )
    return (
        f'<body name="tblock" pos="0 0 {T_HALF_HEIGHT}"><freejoint name="tblock"/>{"".join(boxes)}</body>'
        f'<body name="tgoal" mocap="true" pos="0 0 0">{"".join(goal)}</body>'
    )


def t_points(spacing: float = 0.005) -> np.ndarray:
    """Grid points ``[P, 2]`` covering the T in its own frame (for the coverage metric)."""
    pts = []
    for cx, cy, hx, hy in (_BAR, _STEM):
        xs = np.arange(cx - hx + spacing / 2, cx + hx, spacing)
        ys = np.arange(cy - hy + spacing / 2, cy + hy, spacing)
        pts.append(np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2))
    return np.concatenate(pts)


def inside_t(p_local: np.ndarray) -> np.ndarray:
    """Whether points ``[P, 2]`` (T frame) lie inside the T."""
    inside = np.zeros(len(p_local), bool)
    for cx, cy, hx, hy in (_BAR, _STEM):
        inside |= (np.abs(p_local[:, 0] - cx) <= hx) & (np.abs(p_local[:, 1] - cy) <= hy)
    return inside


def push_axis(yaw: float, direction: np.ndarray) -> np.ndarray:
    """The T's local +-y axis (in world coordinates ``[2]``) closest to ``direction``."""
    axes = rot2(yaw) @ np.array([[0, 0], [1, -1]], float)
    return axes[:, int(np.argmax(direction @ axes))]


def yaw_of_quat(q: np.ndarray) -> float:
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


class PushT2Env(MultiArmEnv):
    """Two-arm Push-T with orientation keeping; action = 2-D tip displacement per arm."""

    name = "pusht2"
    action_dim = 2
    default_max_steps = 120

    def __init__(self, friction: str = "symmetric", friction_left: float = 0.25, friction_right: float = 0.9,
                 friction_nominal: float = 0.5, **kwargs):
        if friction not in ("symmetric", "asymmetric"):
            raise ValueError(f"friction must be 'symmetric' or 'asymmetric', got {friction!r}")
        for nm, v in (("friction_left", friction_left), ("friction_right", friction_right),
                      ("friction_nominal", friction_nominal)):
            if v <= 0:
                raise ValueError(f"{nm} must be > 0, got {v}")
        self.friction = friction
        self.mu = (friction_left, friction_right) if friction == "asymmetric" else (friction_nominal,) * 2
        self.task_options = dict(friction=friction, friction_left=friction_left, friction_right=friction_right,
                            friction_nominal=friction_nominal)
        kwargs.setdefault("n_arms", 2)
        if kwargs["n_arms"] != 2:
            raise ValueError(f"pusht2 has exactly 2 arms, got n_arms={kwargs['n_arms']}")
        super().__init__(**kwargs)
        m = self.scene.model
        self.t_body = m.body("tblock").id
        self.t_qadr = m.jnt_qposadr[m.joint("tblock").id]
        self.goal_mocap = m.body_mocapid[m.body("tgoal").id]
        self.t_grid = t_points()

    def scene_spec(self) -> SceneSpec:
        return SceneSpec(bases=[(-0.2, -0.4, np.pi / 2), (0.2, -0.4, np.pi / 2)],
                         objects=t_block_xml(*self.mu), table_half=(0.5, 0.5))

    # -- state ----------------------------------------------------------------------------
    def t_pose(self) -> tuple[np.ndarray, float]:
        q = self.scene.data.qpos[self.t_qadr: self.t_qadr + 7]
        return q[:2].copy(), yaw_of_quat(q[3:7])

    def reset_task(self, rng: np.random.Generator) -> None:
        d = self.scene.data
        pos = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.12, -0.04)])
        # The T's bar faces the arms (stem towards or away from them), turned by up to
        # YAW_SPREAD; the push goes along the T's axis of symmetry, give or take HEADING_SPREAD.
        yaw0 = float(wrap_angle(rng.integers(2) * np.pi + rng.uniform(-YAW_SPREAD, YAW_SPREAD)))
        axis = push_axis(yaw0, AWAY_FROM_ARMS)
        heading = np.arctan2(axis[1], axis[0]) + rng.uniform(-HEADING_SPREAD, HEADING_SPREAD)
        dist = rng.uniform(0.1, 0.16)
        self.goal = pos + dist * np.array([np.cos(heading), np.sin(heading)])
        self.yaw0 = yaw0
        d.qpos[self.t_qadr: self.t_qadr + 3] = [pos[0], pos[1], T_HALF_HEIGHT]
        d.qpos[self.t_qadr + 3: self.t_qadr + 7] = [np.cos(yaw0 / 2), 0, 0, np.sin(yaw0 / 2)]
        d.mocap_pos[self.goal_mocap] = [self.goal[0], self.goal[1], 0]
        d.mocap_quat[self.goal_mocap] = [np.cos(yaw0 / 2), 0, 0, np.sin(yaw0 / 2)]
        for i, x in enumerate((-0.2, 0.2)):
            rest = np.array([x + rng.uniform(-0.03, 0.03), -0.25 + rng.uniform(-0.03, 0.02), TIP_HEIGHT])
            self.scene.set_arm(i, rest, -np.pi / 2)
        self.max_yaw_err = 0.0

    def apply_action(self, arm: int, action_world: np.ndarray) -> None:
        tip = self.scene.data.site_xpos[self.scene.tip_ids[arm]]
        target = np.array([tip[0] + MAX_STEP * action_world[0], tip[1] + MAX_STEP * action_world[1], TIP_HEIGHT])
        target[:2] = np.clip(target[:2], -0.45, 0.45)
        self.scene.command_arm(arm, target, -np.pi / 2)

    def ego_state(self, arm: int) -> list[Field]:
        return [Field("point2", self.scene.data.site_xpos[self.scene.tip_ids[arm], :2].copy())]

    def con_fields(self) -> list[Field]:
        pos, yaw = self.t_pose()
        return [Field("point2", pos), Field("yaw", yaw), Field("point2", self.goal), Field("yaw", self.yaw0)]

    # -- metrics ----------------------------------------------------------------------------
    def update_metrics(self) -> None:
        pos, yaw = self.t_pose()
        self.pos_err = float(np.linalg.norm(pos - self.goal))
        self.yaw_err = float(abs(wrap_angle(yaw - self.yaw0)))
        self.max_yaw_err = max(self.max_yaw_err, self.yaw_err)

    def coverage(self) -> float:
        """Share of the goal T's area covered by the T now."""
        pos, yaw = self.t_pose()
        world = self.t_grid @ rot2(self.yaw0).T + self.goal
        local = (world - pos) @ rot2(yaw)
        return float(inside_t(local).mean())

    def is_done(self) -> bool:
        return self.pos_err <= POS_TOL and self.yaw_err <= YAW_TOL

    def success(self) -> bool:
        return self.is_done() and self.max_yaw_err <= MAX_YAW_TOL and not self.arm_collision

    def metrics(self) -> dict:
        return dict(pos_err=self.pos_err, yaw_err=self.yaw_err, max_yaw_err=self.max_yaw_err,
                    coverage=self.coverage(), arm_collision=bool(self.arm_collision), success=self.success())

    def reward(self) -> float:
        return self.coverage()


class PushT2Expert:
    """State-feedback pusher pair.

    The push axis ``d`` is the T's local +-y axis closest to "away from the arms" (the goal
    lies within ``HEADING_SPREAD`` of it by construction); :data:`_CONTACT_LINES` gives two
    lines parallel to ``d`` that meet the bar's flat faces, normal to ``d``.  A ray along
    each line finds the contact point ``q_k``; the arm on the left of ``d`` takes the left
    line.  Each arm goes ``STAGE`` behind its point, slides in, and once both touch both
    push along ``d`` turned by ``atan2(K_LAT * lateral_error, along_error)`` (at most
    ``MAX_DEVIATION``).  Speed falls with the distance to the goal and arm k's speed is scaled by ``1 + K_YAW * yaw_err * sign(l_k)``, where ``l_k`` is its
    lateral position: a push left of the centre of mass turns the T clockwise.  The phase
    (approach / slide in / push / done) is a function of the current state only.
    """

    STAGE = 0.05
    SPEED = 0.5  # of MAX_STEP
    K_DIST = 20.0
    K_YAW = 4.0
    MAX_DEVIATION = np.deg2rad(45.0)
    K_LAT = 8.0

    def __init__(self, rng: np.random.Generator | None = None):
        self.rng = rng or np.random.default_rng()

    def reset(self, env: PushT2Env) -> None:
        self.speed = self.SPEED * self.rng.uniform(0.8, 1.2)

    @staticmethod
    def _ray(env: PushT2Env, start: np.ndarray, d: np.ndarray) -> np.ndarray:
        group = np.zeros(6, np.uint8)
        group[T_GROUP] = 1
        p = np.array([*start, T_HALF_HEIGHT])
        dist = mujoco.mj_ray(env.scene.model, env.scene.data, p, np.array([*d, 0.0]), group, 1, -1,
                             np.zeros(1, np.int32))
        return start + max(dist, 0.0) * d

    def act(self, env: PushT2Env) -> dict[str, np.ndarray]:
        centre, yaw = env.t_pose()
        to_goal = env.goal - centre
        dist = float(np.linalg.norm(to_goal))
        d = push_axis(yaw, AWAY_FROM_ARMS)
        n = np.array([-d[1], d[0]])
        # the push direction: steer the lateral error out (gain K_LAT), within MAX_DEVIATION of d
        dev = np.clip(np.arctan2(self.K_LAT * (to_goal @ n), to_goal @ d), -self.MAX_DEVIATION, self.MAX_DEVIATION)
        push = np.cos(dev) * d + np.sin(dev) * n
        yaw_err = float(wrap_angle(yaw - env.yaw0))
        lines = [rot2(yaw) @ np.array([offset, 0.0]) for offset in _CONTACT_LINES]
        lines.sort(key=lambda v: -(v @ n))  # arm 0 (left of d) takes the line with the larger n
        tips = env.scene.tips()[:, :2]
        radius = env.scene.geometry.tool_radius
        targets, touching, lateral, contacts = [], [], [], []
        for arm, off in enumerate(lines):
            q = self._ray(env, centre + off - 0.4 * d, d)
            contacts.append(q)
            e = tips[arm] - q
            behind, lat = e @ d, e @ n
            touching.append(-0.025 < behind < -radius * 0.5 and abs(lat) < 0.01)
            lateral.append((off @ n, lat))
            on_line = abs(lat) < 0.01 and behind < 0.0
            targets.append(q - (radius + 0.002) * d if on_line else q - self.STAGE * d)
        done = env.is_done() or to_goal @ d < 0.0  # at the goal, or past it (pushers cannot pull)
        pushing = all(touching) and not done
        actions = {}
        for arm in range(2):
            if pushing:  # keep the contact along d, move by this step's displacement
                side = np.sign(lateral[arm][0])
                v = self.speed * MAX_STEP * min(1.0, self.K_DIST * dist) * max(0.0, 1.0 + self.K_YAW * yaw_err * side)
                gap = (contacts[arm] - (radius - 0.003) * d - tips[arm]) @ d
                target = tips[arm] + gap * d + v * push
            else:
                target = tips[arm] if done else targets[arm]
            a = (target - tips[arm]) / MAX_STEP
            a = a / max(1.0, np.linalg.norm(a))
            actions[f"arm{arm}"] = env.action_from_world(arm, a)
        return actions
