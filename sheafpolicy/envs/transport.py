"""``transport_n``: N >= 3 arms carry one plate round a keep-out zone to a goal, level and unrotated.

The arms stand on a ring and hold the plate's rim through soft welds (the grasp).  A
keep-out zone (the red disc at the table centre, radius ``ZONE_RADIUS``) lies between the
start and the goal; the plate may not pass over it (its centre must stay farther than
``PLATE_RADIUS + ZONE_RADIUS`` from the zone's), so it goes round, north or south.
A zone rather than a post, because a post at the centre would be hit by the arms' links.
Success: final position error <= ``POS_TOL``, tilt <= ``TILT_TOL`` and yaw change <=
``YAW_TOL`` over the whole episode, no arm-arm contact and the zone never entered.

The layout grows with N: up to ``ARMS_AT_UNIT_SCALE`` arms it is as written below; beyond, the
whole scene (ring, plate, zone, path, arms' links, steps and tolerances) is scaled by
``N / ARMS_AT_UNIT_SCALE``, so neighbouring tools keep the same spacing on the plate's rim and
the arms never touch. Lengths below are at unit scale; ``env.scale`` is the factor.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dataclasses import replace

from sheafpolicy.envs.arm import OBJECT_BITS, WRIST_CAMERA_LEVEL, ArmGeometry
from sheafpolicy.envs.base import Field, MultiArmEnv, check_option, wrap_angle
from sheafpolicy.envs.pusht2 import yaw_of_quat
from sheafpolicy.envs.scene import SceneSpec, ring_bases

POS_TOL = 0.02
TILT_TOL = np.deg2rad(10.0)
YAW_TOL = np.deg2rad(10.0)
PLATE_RADIUS, PLATE_HALF_THICK = 0.08, 0.008
ZONE_RADIUS = 0.025
CARRY_Z = 0.1
DETOUR_Y = 0.16  # the plate centre passes the zone along y = +-DETOUR_Y
RING_RADIUS = 0.52
ARMS_AT_UNIT_SCALE = 8
#: the largest N laid out and checked (the expert's success at it is in docs/benchmarks.md)
MAX_ARMS = 24


class TransportEnv(MultiArmEnv):
    """N arms jointly carry a plate; action per arm = (dx, dy, dz) of its tool tip."""

    name = "transport_n"
    default_max_steps = 150
    ACTUATED = (0, 1, 2)
    GRAPH = "ring"  # each arm touches the plate next to its two neighbours

    def __init__(self, n_arms: int = 4, **kwargs):
        n_arms = check_option("n_arms", n_arms, integer=True, low=3)
        if n_arms > MAX_ARMS:
            raise ValueError(f"transport_n lays out at most {MAX_ARMS} arms (the largest N that fits and is "
                             f"checked), got n_arms={n_arms}")
        self.scale = max(1.0, n_arms / ARMS_AT_UNIT_SCALE)
        self.MAX_STEP = MultiArmEnv.MAX_STEP * np.array([self.scale] * 3 + [1.0])
        self.WINDUP = MultiArmEnv.WINDUP * self.scale
        # the table stays at z = 0; the command's floor is the plate resting on it (the tip is at the
        # plate's centre). The arms' 2 cm floor held a resting command 1.2 cm up, above the 1 cm that
        # counts as placed, so a set-down succeeded only by overshooting its command.
        self.COMMAND_LOW = MultiArmEnv.COMMAND_LOW * np.array([self.scale] * 2 + [1.0, 1.0])
        self.COMMAND_LOW[2] = PLATE_HALF_THICK
        self.COMMAND_HIGH = MultiArmEnv.COMMAND_HIGH * np.array([self.scale] * 3 + [1.0])
        self.plate_radius, self.zone_radius = PLATE_RADIUS * self.scale, ZONE_RADIUS * self.scale
        self.pos_tol, self.carry_z, self.detour_y = POS_TOL * self.scale, CARRY_Z * self.scale, DETOUR_Y * self.scale
        self.task_options = {}
        super().__init__(n_arms=n_arms, **kwargs)
        m = self.scene.model
        self.plate_body = m.body("plate").id
        self.plate_qadr = m.jnt_qposadr[m.joint("plate").id]
        self.welds = [m.equality(f"grasp{i}").id for i in range(n_arms)]

    def scene_spec(self) -> SceneSpec:
        ct, ca = OBJECT_BITS
        k = self.scale
        objects = (
            f'<body name="plate" pos="0 0 {PLATE_HALF_THICK}"><freejoint name="plate"/>'
            f'<geom name="plate" type="cylinder" size="{self.plate_radius} {PLATE_HALF_THICK}" mass="{0.1 * k * k:.4f}" '
            f'contype="{ct}" conaffinity="{ca}" rgba="0.6 0.55 0.45 1"/></body>'
            f'<geom name="zone" type="cylinder" size="{self.zone_radius} 0.0005" pos="0 0 0.0005" '
            f'contype="0" conaffinity="0" rgba="0.85 0.2 0.2 0.6"/>'
            f'<body name="goal" mocap="true"><geom type="cylinder" size="{self.plate_radius} 0.0005" '
            f'contype="0" conaffinity="0" rgba="0.2 0.8 0.3 0.4"/></body>'
        )
        equality = "".join(
            f'<weld name="grasp{i}" body1="arm{i}/l4" body2="plate" solref="0.02 1"/>' for i in range(self.n_arms))
        # a welded tool does not also collide with the plate it holds
        excludes = "".join(f'<exclude body1="arm{i}/l4" body2="plate"/>' for i in range(self.n_arms))
        g = ArmGeometry()
        geometry = replace(g, shoulder_height=g.shoulder_height * k, upper=g.upper * k, forearm=g.forearm * k,
                           tool=g.tool * k)
        return SceneSpec(bases=ring_bases(self.n_arms, RING_RADIUS * k), geometry=geometry, objects=objects,
                         equality=equality, contact=excludes, wrist_camera=WRIST_CAMERA_LEVEL, table_friction=0.5,
                         table_half=(0.6 * k, 0.6 * k), view_scale=k, joint_gain_scale=k**3)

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
        k = self.scale
        start = k * np.array([rng.uniform(-0.16, -0.12), rng.uniform(-0.02, 0.02)])
        self.goal = k * np.array([rng.uniform(0.12, 0.16), rng.uniform(-0.02, 0.02)])
        yaw = rng.uniform(-0.3, 0.3)
        d.qpos[self.plate_qadr: self.plate_qadr + 7] = [*start, PLATE_HALF_THICK, np.cos(yaw / 2), 0, 0,
                                                        np.sin(yaw / 2)]
        d.mocap_pos[m.body_mocapid[m.body("goal").id]] = [*self.goal, 0.0]
        self.yaw0 = yaw
        centre = np.array([*start, PLATE_HALF_THICK])
        self._grasp = np.zeros((self.n_arms, 3))
        for i in range(self.n_arms):
            to_base = self.scene.base_pose[i, :2] - start
            rim = centre + np.array([*(self.plate_radius * to_base / np.linalg.norm(to_base)), 0.0])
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
        self.max_tilt = self.max_yaw = 0.0
        self.zone_entered = False

    def ego_state(self, arm: int) -> list[Field]:
        return [Field("point3", self.scene.data.site_xpos[self.scene.tip_ids[arm]].copy())]

    def con_fields(self) -> list[Field]:
        """What a camera over the table sees: the plate, its tilt, the goal and every arm's tip."""
        pos, yaw, tilt = self.plate_pose()
        tips = self.scene.tips()
        return [Field("point3", pos, "plate"), Field("yaw", yaw, "plate"), Field("scalar", tilt, "plate"),
                Field("point2", self.goal), *(Field("point3", tips[i], f"arm{i}") for i in range(self.n_arms))]

    # -- metrics ----------------------------------------------------------------------------
    def update_metrics(self) -> None:
        pos, yaw, tilt = self.plate_pose()
        self.pos_err = float(np.linalg.norm(pos[:2] - self.goal))
        self.yaw_err = float(abs(wrap_angle(yaw - self.yaw0)))
        self.max_tilt, self.max_yaw = max(self.max_tilt, tilt), max(self.max_yaw, self.yaw_err)
        self.zone_entered |= bool(np.linalg.norm(pos[:2]) < self.plate_radius + self.zone_radius)
        self.height = float(pos[2] - PLATE_HALF_THICK)
        self.placed = self.height < 0.01 * self.scale

    def is_done(self) -> bool:
        return self.pos_err <= self.pos_tol and self.placed

    def success(self) -> bool:
        return (self.is_done() and self.max_tilt <= TILT_TOL and self.max_yaw <= YAW_TOL
                and not self.arm_collision and not self.zone_entered)

    def metrics(self) -> dict:
        return dict(pos_err=self.pos_err, height=self.height, max_tilt=self.max_tilt, max_yaw_err=self.max_yaw,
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
    ``sides`` (one per arm) overrides the draw: arms that disagree on the side pull the plate
    two ways (the miscoordination that independent sampling can produce).
    """

    SPEED = 0.5  # of MAX_STEP

    def __init__(self, rng: np.random.Generator | None = None, sides: list[float] | None = None):
        self.rng = rng or np.random.default_rng()
        self.sides = sides

    def reset(self, env: TransportEnv) -> None:
        self.side = float(self.rng.choice([-1.0, 1.0]))
        self.speed = self.SPEED * self.rng.uniform(0.8, 1.2)
        if self.sides is not None and len(self.sides) != env.n_arms:
            raise ValueError(f"sides needs one entry per arm ({env.n_arms}), got {len(self.sides)}")

    def _plate_step(self, env: TransportEnv, pos: np.ndarray, side: float) -> np.ndarray:
        """The plate displacement ``[3]`` this control step for a carry on ``side``."""
        side_y = side * env.detour_y
        slack = 0.01 * env.scale
        if env.pos_err <= env.pos_tol * 0.5:  # above the goal: set it down
            target = np.array([*env.goal, PLATE_HALF_THICK])
        elif pos[2] < env.carry_z - 2 * slack and pos[0] < 0.0:  # at the start: lift
            target = np.array([pos[0], pos[1], env.carry_z])
        elif pos[0] < 0.0 and abs(pos[1]) < env.detour_y - slack:  # sideways, out of the zone's way
            target = np.array([pos[0], side_y, env.carry_z])
        elif pos[0] < env.goal[0] - slack / 2:  # along the detour line
            target = np.array([env.goal[0], side_y, env.carry_z])
        else:  # towards the goal
            target = np.array([*env.goal, env.carry_z])
        step = target - pos
        return step * min(1.0, self.speed * env.MAX_STEP[0] / max(np.linalg.norm(step), 1e-9))

    def act(self, env: TransportEnv) -> dict[str, np.ndarray]:
        pos, _, _ = env.plate_pose()
        sides = self.sides or [self.side] * env.n_arms
        steps = {s: self._plate_step(env, pos, s) for s in set(sides)}
        tips = env.scene.tips()
        formation = (tips - env.grasp_offsets()).mean(0)  # where the rigid grasp puts the plate
        actions = {}
        for i in range(env.n_arms):
            desired = formation + steps[sides[i]] + env.grasp_offsets()[i]
            a = (desired - tips[i]) / env.MAX_STEP[:3]
            actions[f"arm{i}"] = env.action_from_world(i, a / max(1.0, np.linalg.norm(a)))
        return actions
