"""``pusht2``: two compliant arms push a heavy T-block to a goal while keeping its initial yaw.

Two arms stand side by side at the near edge; their tools point down and slide 2 cm above the
table. The tips are compliant, force-limited Cartesian servos (:class:`~sheafpolicy.envs.arm.TipServo`):
a spring of stiffness ``kp_xy`` towards the commanded tip, at most ``force_xy`` newtons per axis.
The T (``t_mass`` kg, uniform density) needs more force than one arm has (``T_MASS * g * mu``
against ``force_xy``), so it only moves when both arms push; how it turns depends on where and
how hard each arm pushes and on the friction under it. ``friction="asymmetric"`` gives the two
halves of the table (``x < 0`` and ``x > 0``) different friction (the paper's out-of-distribution
case: the block looks the same but turns towards the rougher side under equal pushes).

The goal is a translation of the T (goal yaw = initial yaw; ``goal_yaw_spread_deg`` turns the
goal by up to that many degrees from the T's initial yaw, a wider start distribution for
demonstrations that must show the orientation feedback correcting an error). Start poses: the T's bar faces the
arms, faces away from them, or is turned sideways (yaw 0, 90, 180 or 270 degrees, give or take
``YAW_SPREAD``), and the goal lies along the T's axis nearest "away from the arms".

Success: position error <= ``POS_TOL``, final yaw error <= ``YAW_TOL``, max yaw error over the
episode <= ``MAX_YAW_TOL`` and no arm-arm contact. The episode terminates as soon as position and
yaw are within tolerance.
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.optimize import minimize

from sheafpolicy.envs.arm import OBJECT_BITS, TABLE_BITS, TipServo
from sheafpolicy.envs.base import Field, MultiArmEnv, check_option, wrap_angle
from sheafpolicy.envs.scene import SceneSpec

POS_TOL = 0.015
YAW_TOL = np.deg2rad(5.0)
MAX_YAW_TOL = np.deg2rad(15.0)
TIP_HEIGHT = 0.02
GRAVITY = 9.81

# T geometry in its own frame (origin at the centre of mass): two rectangles (cx, cy, hx, hy).
_BAR = (0.0, 0.0343, 0.08, 0.02)
_STEM = (0.0, -0.0457, 0.02, 0.06)
T_HALF_HEIGHT = 0.015
#: the T's own friction; below every table value, so the table decides (MuJoCo takes the larger of a pair)
T_FRICTION = 0.02
HEADING_SPREAD = np.deg2rad(5.0)
YAW_SPREAD = np.deg2rad(25.0)
AWAY_FROM_ARMS = np.array([0.0, 1.0])
T_GROUP = 2
#: the arms' tip servos: soft enough that friction and the push point decide how the T turns
#: the table halves' friction under ``friction="asymmetric"`` (0.3 / 0.8 before 2026-12-17; docs/tasks.md)
FRICTION_LEFT, FRICTION_RIGHT = 0.2, 0.8
#: the out-of-distribution condition as env overrides, whatever frictions a dataset's store recorded
ASYMMETRIC_FRICTION = {"friction": "asymmetric", "friction_left": FRICTION_LEFT, "friction_right": FRICTION_RIGHT}
#: how con/state shows the T (``object_view``): in the world, or relative to its goal pose
OBJECT_VIEWS = ("world", "goal")
PUSHER = TipServo(kp_xy=40.0, kv_xy=4.0, force_xy=4.5)


def t_block_xml(mass: float) -> str:
    """Free T body ``tblock`` of uniform density from two boxes, and its goal outline ``tgoal``."""
    ct, ca = OBJECT_BITS
    area = sum(hx * hy for _, _, hx, hy in (_BAR, _STEM))
    boxes = "".join(
        f'<geom type="box" pos="{cx:.4f} {cy:.4f} 0" size="{hx:.4f} {hy:.4f} {T_HALF_HEIGHT}" '
        f'friction="{T_FRICTION} 0.005 0.0001" group="{T_GROUP}" contype="{ct}" conaffinity="{ca}" '
        f'mass="{mass * hx * hy / area:.5f}" rgba="0.55 0.6 0.7 1"/>'
        for cx, cy, hx, hy in (_BAR, _STEM))
    goal = "".join(
        f'<geom type="box" pos="{cx:.4f} {cy:.4f} 0.0005" size="{hx:.4f} {hy:.4f} 0.0005" '
        f'contype="0" conaffinity="0" rgba="0.2 0.8 0.3 0.45"/>' for cx, cy, hx, hy in (_BAR, _STEM))
    return (
        f'<body name="tblock" pos="0 0 {T_HALF_HEIGHT}"><freejoint name="tblock"/>{boxes}</body>'
        f'<body name="tgoal" mocap="true" pos="0 0 0">{goal}</body>'
    )


def table_xml(mu_left: float, mu_right: float, half: float = 0.5) -> str:
    """The table as two halves, ``x < 0`` with friction ``mu_left`` and ``x > 0`` with ``mu_right``."""
    ct, ca = TABLE_BITS
    return "".join(
        f'<geom name="table_{side}" type="box" size="{half / 2} {half} 0.02" pos="{sign * half / 2} 0 -0.02" '
        f'material="table" friction="{mu} 0.005 0.0001" contype="{ct}" conaffinity="{ca}"/>'
        for side, sign, mu in (("left", -1, mu_left), ("right", 1, mu_right)))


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


def push_axis(yaw: float, direction: np.ndarray) -> tuple[np.ndarray, int]:
    """The T's local axis (``+-x`` or ``+-y``, in world coordinates ``[2]``) closest to ``direction``,
    and which local axis it is (0: x, 1: y)."""
    axes = rot2(yaw) @ np.array([[1, -1, 0, 0], [0, 0, 1, -1]], float)
    k = int(np.argmax(direction @ axes))
    return axes[:, k], k // 2


def yaw_of_quat(q: np.ndarray) -> float:
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


class PushT2Env(MultiArmEnv):
    """Two-arm Push-T with orientation keeping; action = 2-D move of each arm's commanded tip."""

    name = "pusht2"
    default_max_steps = 150
    ACTUATED = (0, 1)
    WINDUP = 0.12
    COMMAND_LOW = np.array([-0.45, -0.45, TIP_HEIGHT, -np.pi / 2])
    COMMAND_HIGH = np.array([0.45, 0.45, TIP_HEIGHT, -np.pi / 2])

    def __init__(self, friction: str = "symmetric", friction_left: float = FRICTION_LEFT, friction_right: float = FRICTION_RIGHT,
                 friction_nominal: float = 0.5, t_mass: float = 1.0, object_view: str = "world",
                 force_sensing: bool = True, goal_yaw_spread_deg: float = 0.0, **kwargs):
        if friction not in ("symmetric", "asymmetric"):
            raise ValueError(f"friction must be 'symmetric' or 'asymmetric', got {friction!r}")
        fl, fr, fn = (check_option(nm, v, low=T_FRICTION, high=5.0) for nm, v in (
            ("friction_left", friction_left), ("friction_right", friction_right), ("friction_nominal", friction_nominal)))
        self.t_mass = check_option("t_mass", t_mass, low=0.0, low_open=True, high=20.0)
        self.goal_yaw_spread = np.deg2rad(check_option("goal_yaw_spread_deg", goal_yaw_spread_deg, low=0.0,
                                                       high=np.rad2deg(MAX_YAW_TOL)))
        if object_view not in OBJECT_VIEWS:
            raise ValueError(f"object_view must be one of {OBJECT_VIEWS}, got {object_view!r}")
        if not isinstance(force_sensing, bool):
            raise ValueError(f"force_sensing must be true or false, got {force_sensing!r}")
        self.object_view, self.force_sensing = object_view, force_sensing
        self.friction = friction
        self.mu = (fl, fr) if friction == "asymmetric" else (fn, fn)
        self.task_options = dict(friction=friction, friction_left=fl, friction_right=fr, friction_nominal=fn,
                                 t_mass=self.t_mass, object_view=object_view, force_sensing=force_sensing,
                                 goal_yaw_spread_deg=float(goal_yaw_spread_deg))
        kwargs.setdefault("n_arms", 2)
        if kwargs["n_arms"] != 2:
            raise ValueError(f"pusht2 has exactly 2 arms, got n_arms={kwargs['n_arms']}")
        super().__init__(**kwargs)
        m = self.scene.model
        self.t_qadr = m.jnt_qposadr[m.joint("tblock").id]
        self.goal_mocap = m.body_mocapid[m.body("tgoal").id]
        self.t_grid = t_points()

    def scene_spec(self) -> SceneSpec:
        return SceneSpec(bases=[(-0.2, -0.4, np.pi / 2), (0.2, -0.4, np.pi / 2)], objects=t_block_xml(self.t_mass),
                         table=table_xml(*self.mu), table_half=(0.5, 0.5), tip_servo=PUSHER, cone="elliptic")

    # -- state ----------------------------------------------------------------------------
    def t_pose(self) -> tuple[np.ndarray, float]:
        q = self.scene.data.qpos[self.t_qadr: self.t_qadr + 7]
        return q[:2].copy(), yaw_of_quat(q[3:7])

    def reset_task(self, rng: np.random.Generator) -> None:
        d = self.scene.data
        pos = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.10, -0.04)])
        # bar towards the arms, away from them, or sideways, turned by up to YAW_SPREAD; the push goes
        # along the T's axis nearest "away from the arms", give or take HEADING_SPREAD.
        yaw0 = float(wrap_angle(rng.integers(4) * np.pi / 2 + rng.uniform(-YAW_SPREAD, YAW_SPREAD)))
        axis, _ = push_axis(yaw0, AWAY_FROM_ARMS)
        heading = np.arctan2(axis[1], axis[0]) + rng.uniform(-HEADING_SPREAD, HEADING_SPREAD)
        dist = rng.uniform(0.1, 0.16)
        self.goal = pos + dist * np.array([np.cos(heading), np.sin(heading)])
        # the goal's yaw (what yaw errors are measured against); drawn only when spread, so that the
        # default's random stream is unchanged
        self.yaw0 = float(wrap_angle(yaw0 + rng.uniform(-self.goal_yaw_spread, self.goal_yaw_spread))
                          if self.goal_yaw_spread > 0 else yaw0)
        d.qpos[self.t_qadr: self.t_qadr + 3] = [pos[0], pos[1], T_HALF_HEIGHT]
        d.qpos[self.t_qadr + 3: self.t_qadr + 7] = [np.cos(yaw0 / 2), 0, 0, np.sin(yaw0 / 2)]
        d.mocap_pos[self.goal_mocap] = [self.goal[0], self.goal[1], 0]
        d.mocap_quat[self.goal_mocap] = [np.cos(self.yaw0 / 2), 0, 0, np.sin(self.yaw0 / 2)]
        for i, x in enumerate((-0.2, 0.2)):
            rest = np.array([x + rng.uniform(-0.03, 0.03), -0.3 + rng.uniform(-0.02, 0.02), TIP_HEIGHT])
            self.scene.set_arm(i, rest, -np.pi / 2)
        self.max_yaw_err = 0.0

    def ego_state(self, arm: int) -> list[Field]:
        """Own tip and, with ``force_sensing``, own commanded tip relative to it (the spring's stretch:
        the push force / ``kp_xy``). The stretch is the last command minus the tip, so a policy can
        read its own previous action off it (the copycat shortcut of behaviour cloning);
        ``force_sensing=False`` leaves it out."""
        tip = self.scene.data.site_xpos[self.scene.tip_ids[arm], :2].copy()
        if not self.force_sensing:
            return [Field("point2", tip)]
        return [Field("point2", tip), Field("vector2", self.targets[arm][:2] - tip)]

    def con_fields(self) -> list[Field]:
        """What a camera over the table sees: the T, the goal, the initial yaw and both tips.

        ``object_view="world"``: the T's position and yaw; ``"goal"``: its offset to the goal
        (``goal - pos``, a vector) and its yaw error (``yaw - yaw0`` as ``(cos, sin)``, the same in
        every frame). Both hold the same information in the same 12 numbers.
        """
        pos, yaw = self.t_pose()
        tips = self.scene.tips()
        if self.object_view == "world":
            t_fields = [Field("point2", pos, "T"), Field("yaw", yaw, "T")]
        else:
            error = wrap_angle(yaw - self.yaw0)
            t_fields = [Field("vector2", self.goal - pos, "T"), Field("scalar", np.array([np.cos(error), np.sin(error)]), "T")]
        return [*t_fields, Field("point2", self.goal), Field("yaw", self.yaw0),
                *(Field("point2", tips[i, :2], f"arm{i}") for i in range(self.n_arms))]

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
    """State-feedback pusher pair for the compliant arms: it chooses the two contact forces.

    The push axis ``d`` is the T's local axis closest to "away from the arms" (the goal lies within
    ``HEADING_SPREAD`` of it); ``n`` is ``d`` turned left. Two contact lines parallel to ``d`` meet the
    T's face normal to ``d`` (:meth:`contact_anchors`); a ray along each finds the contact point
    ``q_k`` (offset ``r_k`` from the centre of mass), and the arm on the left of ``d`` takes the left
    line. Each arm goes ``STAGE`` behind its point and slides in. Once both touch, the expert asks for
    the wrench

        F = mu m g u + C (v_ref - v),      v_ref = V_MAX sat(K_S |e|) u,  u ~ d + sat(K_LAT (e.n) / (e.d)) n
        M = -K_YAW (yaw - yaw_0) - K_RATE omega                              (the orientation feedback)

    (``C``: ``C_V`` along ``d``, ``C_SIDE`` across; the sideways part of ``F`` within ``CONE`` of the
    push) and splits it over the contacts: the tangential parts equal, within the friction cone
    ``CONE``, and the normal parts ``f_a, f_b >= 0`` from ``f_a + f_b = F.d`` and the moment
    ``sum_k r_k x f_k = M``; if a normal force would pass ``F_CAP`` of the servo's limit, the push
    ``F`` shrinks (the moment keeps priority). Each arm then commands ``tip + (f_k + kv v_tip) / kp``,
    the spring stretch that applies ``f_k``.

    ``yaw_feedback=False`` is the same expert without its orientation feedback: it preloads the
    springs with the forces for ``M = 0`` (the split that puts no moment on the T under the
    *nominal* friction), then both commands advance alike at ``v_ref`` (a rigid formation: the
    springs alone hold the T's yaw), which keeps the T straight only while the friction is what the
    expert assumes. The phase (approach / slide in / push / done) is a function of the current state.
    """

    STAGE = 0.05
    V_MAX = 0.1  # m/s
    K_S = 20.0  # 1/m: speed falls within 1/K_S of the goal
    C_V = 60.0  # N per m/s (along d)
    C_SIDE = 60.0  # N per m/s (across d)
    K_YAW = 1.5  # N m per rad
    K_RATE = 0.15  # N m per rad/s
    CONE = 0.5  # tangential / normal force
    K_LAT = 2.5  # the sideways error's weight in the direction the T is pushed (e: goal - T)
    F_CAP = 1.0  # of the servo's force limit
    F_MIN = 0.3  # N: the least normal force, which keeps both tips on the T
    W_MOMENT = 1600.0  # weight of the moment against the push (N^2 per (N m)^2)
    W_SIDE = 8.0  # weight of the sideways force against the push
    ON_LINE = 0.02  # lateral distance (m) of a tip from its contact line that still counts as on it
    TOUCH = 0.015  # gap (m) between a tip and the T that still counts as touching

    def __init__(self, rng: np.random.Generator | None = None, yaw_feedback: bool = True):
        self.rng = rng or np.random.default_rng()
        self.yaw_feedback = yaw_feedback

    def reset(self, env: PushT2Env) -> None:
        self.v_max = self.V_MAX * self.rng.uniform(0.8, 1.2)

    @staticmethod
    def contact_anchors(axis_kind: int) -> np.ndarray:
        """Points ``[2, 2]`` (T frame) on the two contact lines: for a push along the T's y axis at
        ``x = +-7 cm`` (on the bar); along its x axis on the bar's end (near its outer edge, for the
        lever) and on the stem's side."""
        return np.array([[-0.07, 0.0], [0.07, 0.0]]) if axis_kind == 1 else np.array([[0.0, 0.045], [0.0, -0.055]])

    @staticmethod
    def ray(env: PushT2Env, start: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Where a ray from ``start`` along ``d`` (world, ``[2]``) first meets the T."""
        group = np.zeros(6, np.uint8)
        group[T_GROUP] = 1
        p = np.array([*start, T_HALF_HEIGHT])
        dist = mujoco.mj_ray(env.scene.model, env.scene.data, p, np.array([*d, 0.0]), group, 1, -1,
                             np.zeros(1, np.int32))
        return start + max(dist, 0.0) * d

    @staticmethod
    def t_velocity(env: PushT2Env) -> tuple[np.ndarray, float]:
        """The T's planar velocity ``[2]`` (m/s, world) and yaw rate (rad/s)."""
        m = env.scene.model
        qv = env.scene.data.qvel[m.jnt_dofadr[m.joint("tblock").id]:][:6]
        return qv[:2].copy(), float(qv[5])

    @staticmethod
    def command_for_force(env: PushT2Env, arm: int, force: np.ndarray) -> np.ndarray:
        """The tip command ``[2]`` whose spring stretch applies ``force`` (world, N) at arm ``arm``'s tip."""
        servo = env.scene.spec.tip_servo
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(env.scene.model, env.scene.data, mujoco.mjtObj.mjOBJ_SITE,
                                 int(env.scene.tip_ids[arm]), vel, 0)
        return env.scene.tips()[arm, :2] + (force + servo.kv_xy * vel[3:5]) / servo.kp_xy

    def wrench(self, env: PushT2Env, d: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """The planar force ``[2]`` (world, N) and moment (N m) to apply to the T now, and the T's
        reference velocity ``[2]`` (m/s)."""
        centre, yaw = env.t_pose()
        e = env.goal - centre
        # correct the sideways error first, within what the contacts' friction can push sideways
        slope = np.clip(self.K_LAT * (e @ n) / max(e @ d, 1e-3), -0.8 * self.CONE, 0.8 * self.CONE)
        u = (d + slope * n) / np.sqrt(1.0 + slope**2)
        v, omega = self.t_velocity(env)
        v_ref = self.v_max * float(np.clip(self.K_S * np.linalg.norm(e), 0.15, 1.0)) * u
        mu = env.task_options["friction_nominal"]
        basis = np.array([d, n])  # world -> (along d, across d)
        along, side = basis @ (mu * env.t_mass * GRAVITY * u) + np.array([self.C_V, self.C_SIDE]) * (basis @ (v_ref - v))
        force = along * d + float(np.clip(side, -self.CONE * max(along, 0.0), self.CONE * max(along, 0.0))) * n
        moment = 0.0
        if self.yaw_feedback:
            moment = -self.K_YAW * float(wrap_angle(yaw - env.yaw0)) - self.K_RATE * omega
        return force, moment, v_ref

    def allocate(self, force: np.ndarray, moment: float, r: np.ndarray, d: np.ndarray, n: np.ndarray,
                 cap: float) -> np.ndarray:
        """Contact forces ``[2, 2]`` (world) at offsets ``r [2, 2]`` from the centre of mass that apply
        ``(force, moment)`` as well as the limits allow, in the order moment, sideways force, push.

        Minimises ``W_MOMENT (sum_k rd_k t_k - rn_k f_k - moment)^2 + (sum f - force.d)^2
        + W_SIDE (sum t - force.n)^2`` over the normal parts ``f_k in [F_MIN, cap]`` and the sideways
        parts ``|t_k| <= CONE f_k`` (``rd, rn``: the offsets along ``d`` and ``n``): a contact near the
        centre of mass takes more of the sideways force, a pair of opposite ones may help turn the T.
        """
        rd, rn = r @ d, r @ n
        rows = np.array([
            [-rn[0], -rn[1], rd[0], rd[1]],
            [1.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 1.0],
        ]) * np.sqrt([self.W_MOMENT, 1.0, self.W_SIDE])[:, None]
        target = np.array([moment, max(float(force @ d), 0.0), float(force @ n)]) * np.sqrt(
            [self.W_MOMENT, 1.0, self.W_SIDE])
        # |t_k| <= CONE f_k as four linear inequalities  g x >= 0
        cone = np.array([[self.CONE, 0, -1, 0], [self.CONE, 0, 1, 0], [0, self.CONE, 0, -1], [0, self.CONE, 0, 1]])
        start = np.array([cap / 2, cap / 2, 0.0, 0.0])
        x = minimize(lambda x: float(np.sum((rows @ x - target) ** 2)), start,
                     jac=lambda x: 2 * rows.T @ (rows @ x - target), method="SLSQP",
                     bounds=[(self.F_MIN, cap)] * 2 + [(-self.CONE * cap, self.CONE * cap)] * 2,
                     constraints=[{"type": "ineq", "fun": lambda x: cone @ x, "jac": lambda x: cone}]).x
        fd, fn = x[:2], np.clip(x[2:], -self.CONE * x[:2], self.CONE * x[:2])
        return fd[:, None] * d + fn[:, None] * n

    def act(self, env: PushT2Env) -> dict[str, np.ndarray]:
        centre, yaw = env.t_pose()
        d, kind = push_axis(yaw, AWAY_FROM_ARMS)
        n = np.array([-d[1], d[0]])
        anchors = [rot2(yaw) @ p for p in self.contact_anchors(kind)]
        anchors.sort(key=lambda v: -(v @ n))  # arm 0 (left of d) takes the line with the larger n
        tips = env.scene.tips()[:, :2]
        radius = env.scene.geometry.tool_radius
        contacts, goals, touching = [], [], []
        for arm, anchor in enumerate(anchors):
            q = self.ray(env, centre + anchor - 0.4 * d, d)
            e = tips[arm] - q
            behind, lat = e @ d, e @ n
            on_line = abs(lat) < self.ON_LINE and -self.STAGE - 0.01 < behind < 0.0
            touching.append(on_line and behind > -radius - self.TOUCH)
            contacts.append(q - centre)
            goals.append(q - (radius - 0.004) * d if on_line else q - self.STAGE * d)
        force, moment, v_ref = self.wrench(env, d, n)
        done = env.is_done() or (env.goal - centre) @ d < 0.0  # at the goal, or past it (pushers cannot pull)
        pushing = all(touching) and not done
        servo = env.scene.spec.tip_servo
        if pushing:
            forces = self.allocate(force, moment, np.array(contacts), d, n, self.F_CAP * servo.force_xy)
            stretch = env.targets[:, :2] - tips
            formation = not self.yaw_feedback and all(
                stretch[k] @ d >= 0.5 * forces[k] @ d / servo.kp_xy for k in range(2))
        actions = {}
        for arm in range(2):
            cmd = env.targets[arm][:2]
            if done:
                target = tips[arm]  # let go
            elif pushing and formation:  # without yaw feedback: both commands advance alike
                target = cmd + v_ref / env.control_hz
            elif pushing:
                target = self.command_for_force(env, arm, forces[arm])
            else:
                target = goals[arm]
            a = (target - cmd) / env.MAX_STEP[0]
            actions[f"arm{arm}"] = env.action_from_world(arm, a / max(1.0, np.linalg.norm(a)))
        return actions


class OneArmPusher:
    """The best single-arm controller we could write for pusht2 (a property-table baseline).

    Arm 0 does the pair's job alone with the same machinery: its contact point lies on the T's face
    at the lateral offset ``l`` where its force's moment cancels the yaw feedback's (``M = -l f``,
    kept within ``MAX_OFFSET`` of the centre of mass), it pushes with the wrench's force (capped by
    its servo), and arm 1 holds still. One arm's force limit is below the T's friction at the nominal
    coefficient, so no placement of its single contact slides the T; this controller is there to
    measure that, not to assume it.
    """

    MAX_OFFSET = 0.06

    def __init__(self, rng: np.random.Generator | None = None):
        self.pair = PushT2Expert(rng)

    def reset(self, env: PushT2Env) -> None:
        self.pair.reset(env)

    def act(self, env: PushT2Env) -> dict[str, np.ndarray]:
        centre, yaw = env.t_pose()
        d, _ = push_axis(yaw, AWAY_FROM_ARMS)
        n = np.array([-d[1], d[0]])
        force, moment, _ = self.pair.wrench(env, d, n)
        push = max(float(force @ d), 1e-6)
        offset = float(np.clip(-moment / push, -self.MAX_OFFSET, self.MAX_OFFSET))
        q = PushT2Expert.ray(env, centre + offset * n - 0.4 * d, d)
        tip = env.scene.tips()[0, :2]
        e = tip - q
        radius = env.scene.geometry.tool_radius
        on_line = abs(e @ n) < PushT2Expert.ON_LINE and -PushT2Expert.STAGE - 0.01 < e @ d < 0.0
        done = env.is_done() or (env.goal - centre) @ d < 0.0
        if done:
            target = tip
        elif on_line and e @ d > -radius - PushT2Expert.TOUCH:
            cap = env.scene.spec.tip_servo.force_xy
            target = PushT2Expert.command_for_force(env, 0, min(push, cap) * d)
        elif on_line:
            target = q - (radius - 0.004) * d
        else:
            target = q - PushT2Expert.STAGE * d
        a = (target - env.targets[0][:2]) / env.MAX_STEP[0]
        return {"arm0": env.action_from_world(0, a / max(1.0, np.linalg.norm(a))), "arm1": env.hold_action("arm1")}
