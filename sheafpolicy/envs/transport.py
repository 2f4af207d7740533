"""``transport_n``: N >= 3 arms carry one plate round a keep-out zone to a goal, level and unrotated.

The arms stand on a ring and hold the plate's rim through soft welds (the grasp).  A
keep-out zone (the red disc at the table centre, radius ``ZONE_RADIUS``) lies between the
start and the goal; the plate may not pass over it (its centre must stay farther than
``PLATE_RADIUS + ZONE_RADIUS`` from the zone's), so it goes round, north or south.
A zone rather than a post, because a post at the centre would be hit by the arms' links.
Success: final position error <= ``POS_TOL``, tilt <= ``TILT_TOL`` and yaw change <=
``YAW_TOL`` over the whole episode, no arm-arm contact and the zone never entered.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sheafpolicy.envs.arm import OBJECT_BITS, WRIST_CAMERA_LEVEL
from sheafpolicy.envs.base import Field, MultiArmEnv, wrap_angle
from sheafpolicy.envs.pusht2 import yaw_of_quat
from sheafpolicy.envs.scene import SceneSpec, ring_bases

POS_TOL = 0.02
TILT_TOL = np.deg2rad(10.0)
YAW_TOL = np.deg2rad(10.0)
PLATE_RADIUS, PLATE_HALF_THICK = 0.08, 0.008
ZONE_RADIUS = 0.025
CARRY_Z = 0.1
MAX_STEP = 0.02
DETOUR_Y = 0.16  # the plate centre passes the zone along y = +-DETOUR_Y


class TransportEnv(MultiArmEnv):
    """N arms jointly carry a plate; action per arm = (dx, dy, dz) of its tool tip."""

    name = "transport_n"
    action_dim = 3
    default_max_steps = 150

    def __init__(self, n_arms: int = 4, **kwargs):
        if n_arms < 3:
            raise ValueError(f"transport_n needs n_arms >= 3, got {n_arms}")
        self.task_options = {}
        super().__init__(n_arms=n_arms, **kwargs)
        m = self.scene.model
        self.plate_body = m.body("plate").id
        self.plate_qadr = m.jnt_qposadr[m.joint("plate").id]
        self.welds = [m.equality(f"grasp{i}").id for i in range(n_arms)]

    def graph(self):
        from sheafpolicy.graph import AgentGraph

        return AgentGraph.ring(self.n_arms)  # each arm touches the plate next to its two neighbours

    def scene_spec(self) -> SceneSpec:
        ct, ca = OBJECT_BITS
        objects = (
            f'<body name="plate" pos="0 0 {PLATE_HALF_THICK}"><freejoint name="plate"/>'
            f'<geom name="plate" type="cylinder" size="{PLATE_RADIUS} {PLATE_HALF_THICK}" mass="0.1" '
            f'contype="{ct}" conaffinity="{ca}" rgba="0.6 0.55 0.45 1"/></body>'
            f'<geom name="zone" type="cylinder" size="{ZONE_RADIUS} 0.0005" pos="0 0 0.0005" '
            f'contype="0" conaffinity="0" rgba="0.85 0.2 0.2 0.6"/>'
            f'<body name="goal" mocap="true"><geom type="cylinder" size="{PLATE_RADIUS} 0.0005" '
            f'contype="0" conaffinity="0" rgba="0.2 0.8 0.3 0.4"/></body>'
        )
        equality = "".join(
            f'<weld name="grasp{i}" body1="arm{i}/l4" body2="plate" solref="0.02 1"/>' for i in range(self.n_arms))
        # a welded tool does not also collide with the plate it holds
        excludes = "".join(f'<exclude body1="arm{i}/l4" body2="plate"/>' for i in range(self.n_arms))
        return SceneSpec(bases=ring_bases(self.n_arms, 0.52), objects=objects, equality=equality, contact=excludes,
                         wrist_camera=WRIST_CAMERA_LEVEL, table_friction=0.5)

    # -- state ----------------------------------------------------------------------------
    def plate_pose(self) -> tuple[np.ndarray, float, float]:
        """Plate centre ``[3]``, yaw and tilt (angle of its normal from vertical)."""
        d = self.scene.data
        q = d.qpos[self.plate_qadr: self.plate_qadr + 7]
        normal = d.xmat[self.plate_body].reshape(3, 3)[:, 2]
        return q[:3].copy(), yaw_of_quat(q[3:7]), float(np.arccos(np.clip(normal[2], -1, 1)))

    def grasp_offsets(self) -> np.ndarray:
        """Tip minus plate centre of each arm at grasp time, ``[N, 3]`` (fixed per episode)."""
        return self._grasp

    def reset_task(self, rng: np.random.Generator) -> None:
        d, m = self.scene.data, self.scene.model
        start = np.array([rng.uniform(-0.16, -0.12), rng.uniform(-0.02, 0.02)])
        self.goal = np.array([rng.uniform(0.12, 0.16), rng.uniform(-0.02, 0.02)])
        yaw = rng.uniform(-0.3, 0.3)
        d.qpos[self.plate_qadr: self.plate_qadr + 7] = [*start, PLATE_HALF_THICK, np.cos(yaw / 2), 0, 0,
                                                        np.sin(yaw / 2)]
        d.mocap_pos[m.body_mocapid[m.body("goal").id]] = [*self.goal, 0.0]
        self.yaw0 = yaw
        centre = np.array([*start, PLATE_HALF_THICK])
        self._grasp = np.zeros((self.n_arms, 3))
        for i in range(self.n_arms):
            to_base = self.scene.base_pose[i, :2] - start
            rim = centre + np.array([*(PLATE_RADIUS * to_base / np.linalg.norm(to_base)), 0.0])
            self.scene.set_arm(i, rim, 0.0)
            self._grasp[i] = rim - centre
        mujoco.mj_forward(m, d)
        for i, eq in enumerate(self.welds):  # weld each tool to the plate where it touches now
            l4 = m.body(f"arm{i}/l4").id
            r1 = d.xmat[l4].reshape(3, 3)
            rel_pos = r1.T @ (d.xpos[self.plate_body] - d.xpos[l4])
            q1_inv = np.zeros(4)
            mujoco.mju_negQuat(q1_inv, d.xquat[l4])
            rel_quat = np.zeros(4)
            mujoco.mju_mulQuat(rel_quat, q1_inv, d.xquat[self.plate_body])
            m.eq_data[eq, 3:6] = rel_pos
            m.eq_data[eq, 6:10] = rel_quat
            m.eq_data[eq, :3] = 0.0
        self.targets = [np.array([*self.scene.tips()[i], 0.0]) for i in range(self.n_arms)]
        self.max_tilt = self.max_yaw = 0.0
        self.zone_entered = False

    def apply_action(self, arm: int, action_world: np.ndarray) -> None:
        self.integrate_target(arm, MAX_STEP * action_world[:3])

    def ego_state(self, arm: int) -> list[Field]:
        return [Field("point3", self.scene.data.site_xpos[self.scene.tip_ids[arm]].copy())]

    def con_fields(self) -> list[Field]:
        pos, yaw, tilt = self.plate_pose()
        return [Field("point3", pos), Field("yaw", yaw), Field("scalar", tilt), Field("point2", self.goal)]

    # -- metrics ----------------------------------------------------------------------------
    def update_metrics(self) -> None:
        pos, yaw, tilt = self.plate_pose()
        self.pos_err = float(np.linalg.norm(pos[:2] - self.goal))
        self.yaw_err = float(abs(wrap_angle(yaw - self.yaw0)))
        self.max_tilt, self.max_yaw = max(self.max_tilt, tilt), max(self.max_yaw, self.yaw_err)
        self.zone_entered |= bool(np.linalg.norm(pos[:2]) < PLATE_RADIUS + ZONE_RADIUS)
        self.placed = pos[2] < PLATE_HALF_THICK + 0.01

    def is_done(self) -> bool:
        return self.pos_err <= POS_TOL and self.placed

    def success(self) -> bool:
        return (self.is_done() and self.max_tilt <= TILT_TOL and self.max_yaw <= YAW_TOL
                and not self.arm_collision and not self.zone_entered)

    def metrics(self) -> dict:
        return dict(pos_err=self.pos_err, max_tilt=self.max_tilt, max_yaw_err=self.max_yaw,
                    zone_entered=bool(self.zone_entered), arm_collision=bool(self.arm_collision),
                    success=self.success())

    def reward(self) -> float:
        return -self.pos_err


class TransportExpert:
    """Carry the plate: lift, sideways to ``y = side * DETOUR_Y`` (north or south, drawn per
    episode), east along that line to the goal's x, to the goal, set down.

    The phase is read off the plate's position (state feedback).  Every arm moves its tip by
    the same plate displacement from where the arms' formation (mean of tip minus grasp
    offset) puts the plate, so the tips keep the rigid-grasp shape and the plate follows.
    """

    SPEED = 0.5  # of MAX_STEP

    def __init__(self, rng: np.random.Generator | None = None):
        self.rng = rng or np.random.default_rng()

    def reset(self, env: TransportEnv) -> None:
        self.side = float(self.rng.choice([-1.0, 1.0]))
        self.speed = self.SPEED * self.rng.uniform(0.8, 1.2)

    def act(self, env: TransportEnv) -> dict[str, np.ndarray]:
        pos, _, _ = env.plate_pose()
        side_y = self.side * DETOUR_Y
        if env.pos_err <= POS_TOL * 0.5:  # above the goal: set it down
            target = np.array([*env.goal, PLATE_HALF_THICK])
        elif pos[2] < CARRY_Z - 0.02 and pos[0] < 0.0:  # at the start: lift
            target = np.array([pos[0], pos[1], CARRY_Z])
        elif pos[0] < 0.0 and abs(pos[1]) < DETOUR_Y - 0.01:  # sideways, out of the zone's way
            target = np.array([pos[0], side_y, CARRY_Z])
        elif pos[0] < env.goal[0] - 0.005:  # along the detour line
            target = np.array([env.goal[0], side_y, CARRY_Z])
        else:  # towards the goal
            target = np.array([*env.goal, CARRY_Z])
        step = target - pos
        step = step * min(1.0, self.speed * MAX_STEP / max(np.linalg.norm(step), 1e-9))
        tips = env.scene.tips()
        formation = (tips - env.grasp_offsets()).mean(0)  # where the rigid grasp puts the plate
        actions = {}
        for i in range(env.n_arms):
            desired = formation + step + env.grasp_offsets()[i]
            a = (desired - tips[i]) / MAX_STEP
            actions[f"arm{i}"] = env.action_from_world(i, a / max(1.0, np.linalg.norm(a)))
        return actions
