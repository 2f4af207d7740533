"""A simple-shape 4-joint arm: base yaw, then three pitch joints in the arm's vertical plane.

Kinematics (base frame, x towards the table centre): joint 0 turns about z at the shoulder
(height ``shoulder_height``); joints 1-3 turn about the local y axis, so a link's elevation
is ``e = -(q1 + ... + qk)``.  With upper arm ``L1``, forearm ``L2`` and tool ``L3``

    tip_r = L1 cos e1 + L2 cos(e1+e2) + L3 cos(phi),   tip_z = h + L1 sin e1 + ... + L3 sin(phi)

where ``phi = e1 + e2 + e3`` is the tool elevation (``-pi/2``: pointing down, ``0``: level).
:func:`ArmGeometry.inverse_kinematics` solves this in closed form (elbow up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: contact bits: the table collides with objects only, arms with arms and objects.
TABLE_BITS = (1, 4)
ARM_BITS = (2, 6)
OBJECT_BITS = (4, 7)


@dataclass(frozen=True)
class ArmGeometry:
    """Link lengths and radii (metres) shared by all arms of a scene."""

    shoulder_height: float = 0.12
    upper: float = 0.30
    forearm: float = 0.30
    tool: float = 0.10
    radius: float = 0.018
    tool_radius: float = 0.012

    @property
    def reach(self) -> float:
        return self.upper + self.forearm

    def inverse_kinematics(self, target_local: np.ndarray, tool_elevation: float) -> np.ndarray:
        """Joint angles ``[4]`` that put the tool tip at ``target_local`` (base frame, ``[3]``).

        Unreachable targets are pulled onto the workspace boundary (the arm stretches
        towards them) instead of raising, so a policy's action can never crash a rollout.
        """
        x, y, z = (float(v) for v in target_local)
        yaw = np.arctan2(y, x)
        r = np.hypot(x, y)
        wr = r - self.tool * np.cos(tool_elevation)
        wz = z - self.shoulder_height - self.tool * np.sin(tool_elevation)
        dist = np.clip(np.hypot(wr, wz), abs(self.upper - self.forearm) + 1e-3, self.reach - 1e-4)
        cos_e2 = (dist**2 - self.upper**2 - self.forearm**2) / (2 * self.upper * self.forearm)
        e2 = -np.arccos(np.clip(cos_e2, -1.0, 1.0))
        e1 = np.arctan2(wz, wr) - np.arctan2(self.forearm * np.sin(e2), self.upper + self.forearm * np.cos(e2))
        e3 = tool_elevation - e1 - e2
        return np.array([yaw, -e1, -e2, -e3])

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """Tool-tip position ``[3]`` in the base frame for joint angles ``q`` ``[4]``."""
        e1 = -q[1]
        e12 = e1 - q[2]
        phi = e12 - q[3]
        r = self.upper * np.cos(e1) + self.forearm * np.cos(e12) + self.tool * np.cos(phi)
        z = self.shoulder_height + self.upper * np.sin(e1) + self.forearm * np.sin(e12) + self.tool * np.sin(phi)
        return np.array([r * np.cos(q[0]), r * np.sin(q[0]), z])


#: joint damping (N m s / rad) under the stiff joint servos
JOINT_DAMPING = (2.0, 2.0, 1.5, 1.0)

#: wrist-camera placements (pos, xyaxes in the wrist frame) for a tool that points down / is level.
WRIST_CAMERA_DOWN = ("0 0 -0.06", "0 -1 0 -0.7 0 0.7")
WRIST_CAMERA_LEVEL = ("-0.02 0 0.05", "0 -1 0 0.7 0 0.7")


def arm_xml(
    index: int,
    base: tuple[float, float, float],
    geom: ArmGeometry,
    rgba: str,
    attachment: str = "",
    wrist_camera: tuple[str, str] = WRIST_CAMERA_DOWN,
    damping: tuple[float, float, float, float] = JOINT_DAMPING,
    armature: float = 0.02,
) -> str:
    """MJCF for arm ``index`` with its base at ``(x, y, yaw)``; ``attachment`` goes at the tool tip.

    Bodies are ``arm{i}/base``, ``arm{i}/l1`` .. ``arm{i}/l4``; the tip site is
    ``arm{i}/tip``; the wrist camera ``arm{i}/wrist`` looks 45 degrees off the tool axis.
    """
    x, y, yaw = base
    p = f"arm{index}"
    h, r, tr = geom.shoulder_height, geom.radius, geom.tool_radius
    ct, ca = ARM_BITS
    g = f'contype="{ct}" conaffinity="{ca}" rgba="{rgba}"'
    return f"""
    <body name="{p}/base" pos="{x:.4f} {y:.4f} 0" euler="0 0 {yaw:.5f}">
      <geom type="cylinder" size="0.05 {h / 2:.4f}" pos="0 0 {h / 2:.4f}" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
      <body name="{p}/l1" pos="0 0 {h:.4f}" gravcomp="1">
        <joint name="{p}/j0" type="hinge" axis="0 0 1" damping="{damping[0]}" armature="{armature}"/>
        <geom type="sphere" size="{r * 1.6:.4f}" {g}/>
        <body name="{p}/l2" gravcomp="1">
          <joint name="{p}/j1" type="hinge" axis="0 1 0" damping="{damping[1]}" armature="{armature}"/>
          <geom type="capsule" fromto="0 0 0 {geom.upper:.4f} 0 0" size="{r:.4f}" {g}/>
          <body name="{p}/l3" pos="{geom.upper:.4f} 0 0" gravcomp="1">
            <joint name="{p}/j2" type="hinge" axis="0 1 0" damping="{damping[2]}" armature="{armature}"/>
            <geom type="capsule" fromto="0 0 0 {geom.forearm:.4f} 0 0" size="{r * 0.85:.4f}" {g}/>
            <body name="{p}/l4" pos="{geom.forearm:.4f} 0 0" gravcomp="1">
              <joint name="{p}/j3" type="hinge" axis="0 1 0" damping="{damping[3]}" armature="{armature}"/>
              <geom type="capsule" fromto="0 0 0 {geom.tool:.4f} 0 0" size="{tr:.4f}" {g} friction="0.9 0.005 0.0001" priority="1"/>
              <site name="{p}/tip" pos="{geom.tool:.4f} 0 0" size="0.006"/>
              <camera name="{p}/wrist" pos="{wrist_camera[0]}" xyaxes="{wrist_camera[1]}" fovy="75"/>
              {attachment}
            </body>
          </body>
        </body>
      </body>
    </body>"""


@dataclass(frozen=True)
class TipServo:
    """Compliant Cartesian actuation of the tool tip, instead of stiff joint servos.

    Per arm, three position actuators on the tip site against the world frame (MuJoCo's site
    transmission with a ``refsite``) and one on the tool elevation (a fixed tendon
    ``-(q1 + q2 + q3)``). In the horizontal plane the tip is a spring-damper towards its
    command with a force limit::

        f_xy = clip(kp_xy (x_cmd - x_tip) - kv_xy v_tip, -force_xy, force_xy)     (per axis, N)

    while height and elevation are held stiffly. Contact forces and friction then decide how a
    pushed object moves, and one arm's force is bounded.
    """

    kp_xy: float = 60.0
    kv_xy: float = 8.0
    force_xy: float = 4.0
    kp_z: float = 3000.0
    kv_z: float = 60.0
    kp_elevation: float = 300.0
    kv_elevation: float = 6.0
    #: joint damping under the tip servos (small: ``kv_xy`` damps the tip)
    joint_damping: tuple[float, float, float, float] = (0.05, 0.05, 0.05, 0.05)


#: the world-frame reference site of the tip servos (in the scene's worldbody)
WORLD_REFERENCE_SITE = "world_reference"


def elevation_tendon_xml(index: int) -> str:
    """Fixed tendon ``arm{i}/elevation`` whose length is the tool elevation ``-(q1 + q2 + q3)``."""
    p = f"arm{index}"
    joints = "".join(f'<joint joint="{p}/j{j}" coef="-1"/>' for j in (1, 2, 3))
    return f'<fixed name="{p}/elevation">{joints}</fixed>'


def tip_servo_actuators_xml(index: int, servo: TipServo) -> str:
    """Actuators ``arm{i}/a0..a3``: tip x, y, z (world frame) and tool elevation (see :class:`TipServo`)."""
    p = f"arm{index}"
    out = []
    for j, gear in enumerate(("1 0 0 0 0 0", "0 1 0 0 0 0")):
        out.append(f'<position name="{p}/a{j}" site="{p}/tip" refsite="{WORLD_REFERENCE_SITE}" gear="{gear}" '
                   f'kp="{servo.kp_xy}" kv="{servo.kv_xy}" forcerange="{-servo.force_xy} {servo.force_xy}" '
                   f'ctrlrange="-5 5"/>')
    out.append(f'<position name="{p}/a2" site="{p}/tip" refsite="{WORLD_REFERENCE_SITE}" gear="0 0 1 0 0 0" '
               f'kp="{servo.kp_z}" kv="{servo.kv_z}" ctrlrange="-5 5"/>')
    out.append(f'<position name="{p}/a3" tendon="{p}/elevation" kp="{servo.kp_elevation}" '
               f'kv="{servo.kv_elevation}" ctrlrange="-6.3 6.3"/>')
    return "\n".join(out)


def arm_actuators_xml(index: int, gain_scale: float = 1.0) -> str:
    """Position servos on the four joints of arm ``index`` (gains times ``gain_scale``)."""
    p = f"arm{index}"
    gains = (1000, 1000, 600, 200)
    return "\n".join(
        f'<position name="{p}/a{j}" joint="{p}/j{j}" kp="{kp * gain_scale:.1f}" kv="{kp * gain_scale / 50:.2f}" '
        f'ctrlrange="-6.3 6.3"/>'
        for j, kp in enumerate(gains)
    )
