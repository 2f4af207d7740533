"""Programmatic MuJoCo scenes: N simple arms around a table, cameras, contact bookkeeping.

:func:`build_scene_xml` writes the MJCF string (so the number of arms is a parameter);
:class:`Scene` compiles it and exposes what tasks need: arm bases, tool tips, closed-form
IK to joint targets, arm-arm contact detection and offscreen rendering.
"""

from __future__ import annotations

import atexit
import weakref
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sheafpolicy.envs.arm import (JOINT_DAMPING, TABLE_BITS, WORLD_REFERENCE_SITE, WRIST_CAMERA_DOWN, ArmGeometry, TipServo,
                                  arm_actuators_xml, arm_xml, elevation_tendon_xml, tip_servo_actuators_xml)

ARM_COLOURS = (
    "0.85 0.35 0.25 1", "0.25 0.45 0.85 1", "0.3 0.7 0.35 1", "0.85 0.7 0.2 1",
    "0.6 0.35 0.75 1", "0.2 0.7 0.75 1", "0.8 0.45 0.6 1", "0.5 0.5 0.5 1",
)


#: objects with open renderers (scenes, lift2 envs), closed at exit before the EGL display they
#: use is terminated (a renderer freed afterwards by the garbage collector prints an EGLError traceback).
_OPEN_RENDERERS: weakref.WeakSet = weakref.WeakSet()


def _close_renderers_at_exit() -> None:
    for owner in list(_OPEN_RENDERERS):
        owner.close()


def close_renderers_at_exit(owner) -> None:
    """Close ``owner`` (anything with ``close()``) at exit, before every EGL exit hook registered so
    far: mujoco's and robosuite's each terminate the display, and atexit runs last-in first-out,
    so ours is moved to the end on every call."""
    atexit.unregister(_close_renderers_at_exit)
    atexit.register(_close_renderers_at_exit)
    _OPEN_RENDERERS.add(owner)


def ring_bases(n_arms: int, radius: float, start_angle: float = -np.pi / 2) -> list[tuple[float, float, float]]:
    """``n_arms`` bases ``(x, y, yaw)`` evenly on a circle, each facing the table centre."""
    if n_arms < 1:
        raise ValueError(f"n_arms must be >= 1, got {n_arms}")
    angles = start_angle + 2 * np.pi * np.arange(n_arms) / n_arms
    return [(radius * np.cos(a), radius * np.sin(a), a + np.pi) for a in angles]


@dataclass
class SceneSpec:
    """Everything :func:`build_scene_xml` needs; tasks fill ``objects`` / ``equality`` / ``contact``
    (MJCF ``<contact>`` children, e.g. excludes) / ``attachments``. ``tip_servo`` replaces the stiff
    joint servos by compliant, force-limited Cartesian tip servos (:class:`~sheafpolicy.envs.arm.TipServo`);
    ``table`` replaces the default table geom (e.g. two halves with different friction)."""

    bases: list[tuple[float, float, float]]
    geometry: ArmGeometry = field(default_factory=ArmGeometry)
    objects: str = ""
    equality: str = ""
    contact: str = ""
    attachments: list[str] | None = None
    wrist_camera: tuple[str, str] = WRIST_CAMERA_DOWN
    table_half: tuple[float, float] = (0.6, 0.6)
    table_friction: float = 0.05
    timestep: float = 0.004
    solver: str = "Newton"
    iterations: int = 50
    cone: str = "pyramidal"
    image_size: int = 96
    tip_servo: TipServo | None = None
    table: str | None = None
    view_scale: float = 1.0  # the shared top camera's distance from the table centre, as a multiple
    #: joint servo gains, damping and armature as a multiple (a scene with k times longer links has
    #: about k^3 times their inertia: ``k**3`` keeps the arms' dynamics the same)
    joint_gain_scale: float = 1.0


def build_scene_xml(spec: SceneSpec) -> str:
    """MJCF of the whole scene: table, arms ``arm0..``, third-person cameras, task objects."""
    n = len(spec.bases)
    attachments = spec.attachments or [""] * n
    if len(attachments) != n:
        raise ValueError(f"{len(attachments)} attachments for {n} arms")
    arms = "\n".join(
        arm_xml(i, b, spec.geometry, ARM_COLOURS[i % len(ARM_COLOURS)], attachments[i], spec.wrist_camera,
                tuple(spec.joint_gain_scale * c for c in JOINT_DAMPING) if spec.tip_servo is None
                else spec.tip_servo.joint_damping, 0.02 * spec.joint_gain_scale)
        for i, b in enumerate(spec.bases)
    )
    if spec.tip_servo is None:
        actuators = "\n".join(arm_actuators_xml(i, spec.joint_gain_scale) for i in range(n))
        tendons = ""
    else:
        actuators = "\n".join(tip_servo_actuators_xml(i, spec.tip_servo) for i in range(n))
        tendons = "".join(elevation_tendon_xml(i) for i in range(n))
    # One third-person camera per arm, behind and above its base looking at the centre
    # (the "local" consensus view), plus the shared one above the table.
    side_cams = []
    for i, (x, y, _) in enumerate(spec.bases):
        px, py = 1.5 * x, 1.5 * y
        side_cams.append(
            f'<camera name="arm{i}/side" pos="{px:.3f} {py:.3f} 0.75" mode="targetbody" target="table_centre" fovy="55"/>'
        )
    tx, ty = spec.table_half
    ct, ca = TABLE_BITS
    table = spec.table or (
        f'<geom name="table" type="box" size="{tx} {ty} 0.02" pos="0 0 -0.02" material="table" '
        f'friction="{spec.table_friction} 0.005 0.0001" contype="{ct}" conaffinity="{ca}"/>')
    return f"""
<mujoco model="sheafpolicy_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{spec.timestep}" integrator="implicitfast" solver="{spec.solver}"
          iterations="{spec.iterations}" cone="{spec.cone}"/>
  <visual><global offwidth="{max(640, spec.image_size)}" offheight="{max(480, spec.image_size)}"/>
          <quality shadowsize="0"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.8 0.76" rgb2="0.76 0.74 0.7" width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0 0 2.0" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    {table}
    <body name="table_centre" pos="0 0 0"/>
    <site name="{WORLD_REFERENCE_SITE}" pos="0 0 0" size="0.001"/>
    <camera name="top" pos="0 {-0.62 * spec.view_scale:.3f} {0.75 * spec.view_scale:.3f}" xyaxes="1 0 0 0 0.77 0.64" fovy="60"/>
    {"".join(side_cams)}
    {arms}
    {spec.objects}
  </worldbody>
  <contact>{spec.contact}</contact>
  <equality>{spec.equality}</equality>
  <tendon>{tendons}</tendon>
  <actuator>{actuators}</actuator>
</mujoco>"""


class Scene:
    """A compiled scene: MuJoCo model + data and per-arm index bookkeeping."""

    def __init__(self, spec: SceneSpec):
        self.spec = spec
        self.n_arms = len(spec.bases)
        self.geometry = spec.geometry
        self.model = mujoco.MjModel.from_xml_string(build_scene_xml(spec))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.qpos_adr = np.array(
            [[m.jnt_qposadr[m.joint(f"arm{i}/j{j}").id] for j in range(4)] for i in range(self.n_arms)]
        )
        self.qvel_adr = np.array(
            [[m.jnt_dofadr[m.joint(f"arm{i}/j{j}").id] for j in range(4)] for i in range(self.n_arms)]
        )
        self.actuator_ids = np.array([[m.actuator(f"arm{i}/a{j}").id for j in range(4)] for i in range(self.n_arms)])
        self.tip_ids = np.array([m.site(f"arm{i}/tip").id for i in range(self.n_arms)])
        self.base_pose = np.array(spec.bases, dtype=float)
        # geom -> arm index for every colliding geom of the arm (links and held objects).
        self.geom_arm = np.full(m.ngeom, -1)
        for i in range(self.n_arms):
            in_arm = m.body_rootid[m.geom_bodyid] == m.body(f"arm{i}/base").id
            self.geom_arm[in_arm & (m.geom_contype > 0)] = i
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    # -- frames ----------------------------------------------------------------------
    def to_base(self, arm: int, p_world: np.ndarray) -> np.ndarray:
        """World point(s) ``[..., 3]`` in arm ``arm``'s base frame."""
        x, y, yaw = self.base_pose[arm]
        c, s = np.cos(yaw), np.sin(yaw)
        d = np.asarray(p_world, dtype=float) - np.array([x, y, 0.0])
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)

    def tips(self) -> np.ndarray:
        """Tool-tip positions ``[n_arms, 3]`` (world)."""
        return self.data.site_xpos[self.tip_ids].copy()

    def joint_targets(self, arm: int, tip_world: np.ndarray, tool_elevation: float) -> np.ndarray:
        return self.geometry.inverse_kinematics(self.to_base(arm, tip_world), tool_elevation)

    def set_arm(self, arm: int, tip_world: np.ndarray, tool_elevation: float) -> None:
        """Teleport arm ``arm`` (qpos and servo targets) so its tip is at ``tip_world``."""
        self.data.qpos[self.qpos_adr[arm]] = self.joint_targets(arm, tip_world, tool_elevation)
        self.data.qvel[self.qvel_adr[arm]] = 0.0
        self.command_arm(arm, tip_world, tool_elevation)

    def command_arm(self, arm: int, tip_world: np.ndarray, tool_elevation: float) -> None:
        """Set the servo targets of arm ``arm`` for a tip at ``tip_world``: joint angles (joint
        servos) or the tip position and elevation themselves (tip servos)."""
        if self.spec.tip_servo is None:
            self.data.ctrl[self.actuator_ids[arm]] = self.joint_targets(arm, tip_world, tool_elevation)
        else:
            self.data.ctrl[self.actuator_ids[arm]] = [*np.asarray(tip_world, dtype=float)[:3], tool_elevation]

    def tool_elevation(self, arm: int) -> float:
        q = self.data.qpos[self.qpos_adr[arm]]
        return float(-(q[1] + q[2] + q[3]))

    # -- contacts --------------------------------------------------------------------
    def arm_contacts(self) -> list[tuple[int, int]]:
        """Pairs ``(i, j)``, ``i < j``, of arms whose links touch right now."""
        pairs = set()
        for c in self.data.contact[: self.data.ncon]:
            a, b = self.geom_arm[c.geom1], self.geom_arm[c.geom2]
            if a >= 0 and b >= 0 and a != b:
                pairs.add((min(a, b), max(a, b)))
        return sorted(pairs)

    def any_arm_contact(self) -> bool:
        """Vectorised ``bool(arm_contacts())`` for the per-substep check."""
        n = self.data.ncon
        if n == 0:
            return False
        a = self.geom_arm[self.data.contact.geom1[:n]]
        b = self.geom_arm[self.data.contact.geom2[:n]]
        return bool(np.any((a >= 0) & (b >= 0) & (a != b)))

    # -- rendering -------------------------------------------------------------------
    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """``uint8 [height, width, 3]`` image from camera ``camera``."""
        key = (height, width)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height, width)
            close_renderers_at_exit(self)
        r = self._renderers[key]
        r.update_scene(self.data, camera=camera)
        return r.render().copy()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
