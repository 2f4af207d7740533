"""``pour2``: one arm pours beans from a cup into a pot held by the other; both return to rest.

Arm 0 (west) holds an open cup with ``n_beans`` spheres (the grasp is rigid: the cup is part
of the wrist), arm 1 (east) holds a wider pot.  Tools are level; tilting the cup is the
tool-elevation action.  The pour happens north or south of the table centre (``MEETING_Y``):
both arms must go to the same side, and a cup emptied where the pot is not spills its beans on
the table.  Each episode is classified as in the paper's table 2, checked in this order:

    AC  arms (or the cup and pot) touched at any time                  (arm collision)
    CF  spilled share > CF_SPILL                                       (clear failure: misaligned pour)
    SO  spilled share > SO_SPILL                                       (minor spill)
    NR  share in the pot < FS_IN_POT, or an arm ends more than REST_TOL from the episode's own
        rest pose, or the cup is not level                            (incomplete, or no return)
    FS  fully successful

A bean is "in the pot" inside the pot's inner box, "in the cup" inside the cup's, and
"spilled" once it lies outside both below ``SPILL_Z`` (on or just above the table); a bean in
flight, or still stacked above the cup's rim right after the reset, is neither.  The episode
terminates once the cup is (nearly) empty and both arms are back at rest.
"""

from __future__ import annotations

import numpy as np

from sheafpolicy.envs.arm import ARM_BITS, OBJECT_BITS, WRIST_CAMERA_LEVEL
from sheafpolicy.envs.base import Field, MultiArmEnv, check_option
from sheafpolicy.envs.scene import SceneSpec

CF_SPILL, SO_SPILL = 0.25, 0.05
FS_IN_POT = 0.9
SPILL_Z = 0.05  # m: a bean outside both containers and below this height has been spilled
REST_TOL = 0.04
LEVEL_TOL = 0.2  # rad of cup tilt still counted as level
EMPTY = 0.1  # share of beans left in the cup at which pouring counts as done
BEAN_RADIUS = 0.006
CUP_HALF, CUP_HEIGHT = 0.03, 0.075
POT_HALF, POT_HEIGHT = 0.065, 0.07
WALL = 0.008
REST = (np.array([-0.27, 0.0, 0.22]), np.array([0.27, 0.0, 0.14]))
#: the two ways to meet: north or south of the table centre (a random choice per episode)
MEETING_Y = 0.14


def open_box_xml(name: str, half: float, height: float, pos: str, rgba: str) -> str:
    """A body ``name`` at ``pos``: square floor of inner half-size ``half`` and four walls."""
    ct, ca = ARM_BITS
    g = f'contype="{ct}" conaffinity="{ca}" rgba="{rgba}" friction="0.4 0.005 0.0001"'
    o = half + WALL / 2
    return f"""
      <body name="{name}" pos="{pos}" gravcomp="1">
        <geom type="box" size="{half + WALL} {half + WALL} {WALL / 2}" pos="0 0 {-WALL / 2}" {g}/>
        <geom type="box" size="{WALL / 2} {half + WALL} {height / 2}" pos="{o} 0 {height / 2}" {g}/>
        <geom type="box" size="{WALL / 2} {half + WALL} {height / 2}" pos="{-o} 0 {height / 2}" {g}/>
        <geom type="box" size="{half} {WALL / 2} {height / 2}" pos="0 {o} {height / 2}" {g}/>
        <geom type="box" size="{half} {WALL / 2} {height / 2}" pos="0 {-o} {height / 2}" {g}/>
      </body>"""


class Pour2Env(MultiArmEnv):
    """Two-arm bean pouring; action per arm = move of its tool's command (x, y, z, tilt)."""

    name = "pour2"
    default_max_steps = 200
    ACTUATED = (0, 1, 2, 3)

    def __init__(self, n_beans: int = 24, **kwargs):
        self.n_beans = check_option("n_beans", n_beans, integer=True, low=1, high=100)
        self.task_options = dict(n_beans=self.n_beans)
        kwargs.setdefault("n_arms", 2)
        if kwargs["n_arms"] != 2:
            raise ValueError(f"pour2 has exactly 2 arms, got n_arms={kwargs['n_arms']}")
        super().__init__(**kwargs)
        m = self.scene.model
        self.cup_body, self.pot_body = m.body("cup").id, m.body("pot").id
        self.bean_qadr = np.array([m.jnt_qposadr[m.joint(f"bean{k}").id] for k in range(self.n_beans)])
        self.bean_body = np.array([m.body(f"bean{k}").id for k in range(self.n_beans)])

    def scene_spec(self) -> SceneSpec:
        tool = 0.10
        cup = open_box_xml("cup", CUP_HALF, CUP_HEIGHT, f"{tool + CUP_HALF + 0.01} 0 -0.02", "0.9 0.9 0.95 1")
        pot = open_box_xml("pot", POT_HALF, POT_HEIGHT, f"{tool + POT_HALF + 0.01} 0 -0.02", "0.35 0.3 0.25 1")
        ct, ca = OBJECT_BITS
        beans = "".join(
            f'<body name="bean{k}" pos="0 0 {0.5 + 0.02 * k}"><freejoint name="bean{k}"/>'
            f'<geom type="sphere" size="{BEAN_RADIUS}" mass="0.001" contype="{ct}" conaffinity="{ca}" '
            f'friction="0.8 0.005 0.0001" solref="0.005 1" rgba="0.4 0.22 0.1 1"/></body>'
            for k in range(self.n_beans))
        return SceneSpec(bases=[(-0.5, 0.0, 0.0), (0.5, 0.0, np.pi)], objects=beans, attachments=[cup, pot],
                         wrist_camera=WRIST_CAMERA_LEVEL, timestep=0.002, solver="CG", iterations=20,
                         cone="pyramidal", table_friction=0.5)

    # -- state ----------------------------------------------------------------------------
    def cup_pos(self) -> np.ndarray:
        return self.scene.data.xpos[self.cup_body].copy()

    def pot_pos(self) -> np.ndarray:
        return self.scene.data.xpos[self.pot_body].copy()

    def bean_shares(self) -> tuple[float, float, float]:
        """Shares of beans (in cup, in pot, spilled)."""
        d = self.scene.data
        beans = d.xpos[self.bean_body]

        def inside(body, half, height):
            local = (beans - d.xpos[body]) @ d.xmat[body].reshape(3, 3)
            return (np.abs(local[:, 0]) < half) & (np.abs(local[:, 1]) < half) & (local[:, 2] > -0.005) & (
                local[:, 2] < height + 0.01)

        cup, pot = inside(self.cup_body, CUP_HALF, CUP_HEIGHT), inside(self.pot_body, POT_HALF, POT_HEIGHT)
        fallen = beans[:, 2] < SPILL_Z
        n = float(self.n_beans)
        return cup.sum() / n, (pot & ~cup).sum() / n, (~cup & ~pot & fallen).sum() / n

    def reset_task(self, rng: np.random.Generator) -> None:
        from mujoco import mj_forward

        d = self.scene.data
        self.rest = [REST[0] + rng.uniform(-0.015, 0.015, 3), REST[1] + rng.uniform(-0.015, 0.015, 3)]
        for i in range(2):
            self.scene.set_arm(i, self.rest[i], 0.0)
        mj_forward(self.scene.model, d)
        # beans in a grid inside the cup, a little above its floor
        per_row = max(1, int((2 * CUP_HALF) // (2.2 * BEAN_RADIUS)))
        cup = self.cup_pos()
        for k in range(self.n_beans):
            layer, cell = divmod(k, per_row * per_row)
            gx, gy = divmod(cell, per_row)
            off = (np.array([gx, gy]) - (per_row - 1) / 2) * 2.2 * BEAN_RADIUS
            jitter = rng.uniform(-0.001, 0.001, 2)
            qa = self.bean_qadr[k]
            d.qpos[qa: qa + 3] = cup + np.array([*(off + jitter), BEAN_RADIUS + 0.002 + layer * 2.3 * BEAN_RADIUS])
            d.qpos[qa + 3: qa + 7] = [1, 0, 0, 0]

    def ego_state(self, arm: int) -> list[Field]:
        tip = self.scene.data.site_xpos[self.scene.tip_ids[arm]].copy()
        return [Field("point3", tip), Field("scalar", self.scene.tool_elevation(arm))]

    def con_fields(self) -> list[Field]:
        """What a camera over the table sees: cup, its tilt, pot, where the beans are, and both tips."""
        in_cup, in_pot, _ = self.bean_shares()
        tips = self.scene.tips()
        return [Field("point3", self.cup_pos(), "cup"), Field("scalar", self.scene.tool_elevation(0), "cup"),
                Field("point3", self.pot_pos(), "pot"), Field("scalar", np.array([in_cup, in_pot])),
                *(Field("point3", tips[i], f"arm{i}") for i in range(self.n_arms))]

    # -- metrics ----------------------------------------------------------------------------
    def update_metrics(self) -> None:
        self.in_cup, self.in_pot, self.spilled = self.bean_shares()
        tips = self.scene.tips()
        self.rest_err = [float(np.linalg.norm(tips[i] - self.rest[i])) for i in range(2)]
        self.level = abs(self.scene.tool_elevation(0)) <= LEVEL_TOL

    def at_rest(self) -> bool:
        return max(self.rest_err) <= REST_TOL and self.level

    def is_done(self) -> bool:
        return self.in_cup <= EMPTY and self.at_rest()

    def outcome(self) -> str:
        return classify_pour(self.arm_collision, self.in_pot, self.spilled, self.at_rest())

    def metrics(self) -> dict:
        return dict(in_cup=self.in_cup, in_pot=self.in_pot, spilled=self.spilled, rest_err=max(self.rest_err),
                    arm_collision=bool(self.arm_collision), outcome=self.outcome(), success=self.outcome() == "FS")

    def reward(self) -> float:
        return self.in_pot - self.spilled


def classify_pour(arm_collision: bool, in_pot: float, spilled: float, at_rest: bool) -> str:
    """FS / NR / SO / AC / CF from an episode's end state (thresholds in the module docstring)."""
    if arm_collision:
        return "AC"
    if spilled > CF_SPILL:
        return "CF"
    if spilled > SO_SPILL:
        return "SO"
    if in_pot < FS_IN_POT or not at_rest:
        return "NR"
    return "FS"


class Pour2Expert:
    """State-feedback pouring pair that commits to a side (the mode that needs agreement).

    Per episode the pair draws ``side`` in {north, south} and one meeting point on it,
    ``(x_m, side * MEETING_Y, z_pot)``. The pot arm carries the pot there and holds it. The pourer
    goes to pour above that point: its cup's centre over where the pot should be, its lowest corner
    ``CLEARANCE`` above the rim. It aims at the pot itself once the pot is within ``ALIGN`` of the
    meeting point, and tilts when the lip is within ``AIM_TOL`` of its aim and either the pot is
    settled under it or ``COMMIT_STEP`` control steps have passed: it does not wait for a pot that
    went elsewhere, it pours where it committed to (and spills). It tilts back when the cup holds at
    most ``EMPTY`` of the beans, then returns to its rest pose; the pot arm returns once the cup is
    level again. ``sides=(cup_side, pot_side)`` overrides the draw per arm (e.g. two different
    sides: the miscoordination that independent sampling can produce).
    """

    CLEARANCE = 0.025
    AIM_BACK = 0.035
    TILT_RATE = 0.8  # of the tilt step
    AIM_TOL = 0.02
    ALIGN = 0.06
    COMMIT_STEP = 45
    POUR_TILT = -2.2

    def __init__(self, rng: np.random.Generator | None = None, sides: tuple[float, float] | None = None):
        self.rng = rng or np.random.default_rng()
        self.sides = sides

    def reset(self, env: Pour2Env) -> None:
        side = float(self.rng.choice([-1.0, 1.0]))
        offset = np.array([self.rng.uniform(0.0, 0.05), self.rng.uniform(-0.02, 0.02), self.rng.uniform(0.1, 0.13)])
        self.side = side
        sides = self.sides or (side, side)
        self.meet = [np.array([offset[0], s * MEETING_Y + offset[1], offset[2]]) for s in sides]
        self.speed = self.rng.uniform(0.6, 0.9)

    @staticmethod
    def _cup_offset(tilt: float) -> np.ndarray:
        """Cup centre minus tool tip as (radial, z) of arm 0 at tool elevation ``tilt``."""
        lx, lz = CUP_HALF + 0.01, CUP_HEIGHT / 2 - 0.02
        c, s = np.cos(tilt), np.sin(tilt)
        return np.array([c * lx - s * lz, s * lx + c * lz])

    def _move(self, env, arm, target_tip, target_tilt, speed) -> np.ndarray:
        tip = env.scene.tips()[arm]
        delta = (target_tip - tip) / env.MAX_STEP[:3]
        delta = delta * min(1.0, speed / max(np.linalg.norm(delta), 1e-9))
        dtilt = np.clip((target_tilt - env.scene.tool_elevation(arm)) / env.MAX_STEP[3], -self.TILT_RATE, self.TILT_RATE)
        return np.array([*delta, dtilt])

    def act(self, env: Pour2Env) -> dict[str, np.ndarray]:
        pot = env.pot_pos()
        tilt = env.scene.tool_elevation(0)
        planned = self.meet[0]  # where the pourer expects the pot
        pot_here = np.linalg.norm(pot - planned) < self.ALIGN
        aim = pot if pot_here else planned
        pot_settled = pot_here and np.linalg.norm(pot - self.meet[1]) < 0.01
        emptied = env.in_cup <= EMPTY
        # pourer: arm 0's heading towards its aim is the cup's radial direction
        yaw0 = np.arctan2(aim[1] - env.scene.base_pose[0, 1], aim[0] - env.scene.base_pose[0, 0])
        # cup centre over the aim, its lowest corner CLEARANCE above the rim
        c, s_ = abs(np.cos(tilt)), abs(np.sin(tilt))
        centre_z = POT_HEIGHT + self.CLEARANCE + CUP_HEIGHT / 2 * c + (CUP_HALF + WALL) * s_
        off = self._cup_offset(tilt)
        back = off[0] + self.AIM_BACK * s_  # tilted, the cup's centre sits behind the pot's
        tip_for_cup = aim + np.array([-np.cos(yaw0) * back, -np.sin(yaw0) * back, centre_z - off[1]])
        tip0 = env.scene.tips()[0]
        if emptied:  # level the cup first, then go home
            a0 = self._move(env, 0, env.rest[0] if abs(tilt) < 0.3 else tip0, 0.0, self.speed)
        else:
            aimed = np.linalg.norm(tip0 - tip_for_cup) < self.AIM_TOL
            pour = aimed and (pot_settled or env.t >= self.COMMIT_STEP)
            target_tilt = self.POUR_TILT if pour or tilt < -0.3 else 0.0
            a0 = self._move(env, 0, tip_for_cup, target_tilt, self.speed)
        # pot arm: to its meeting point, hold, return when the cup is empty and level again
        cup_back = emptied and abs(tilt) < 0.3
        tip1 = env.scene.tips()[1]
        a1 = self._move(env, 1, (env.rest[1] if cup_back else self.meet[1] - (pot - tip1)), 0.0, self.speed)
        return {"arm0": env.action_from_world(0, a0), "arm1": env.action_from_world(1, a1)}
