"""What makes each scene cooperative, measured: the rows of the task property table (docs/tasks.md).

Every function runs a scripted controller (the task's expert, an ablation of it, or a baseline)
on ``episodes`` consecutive seeds from ``seed`` and returns a :class:`Rate` (or, for the open-loop
push, the yaw changes). ``benchmarks/task_properties.py`` runs them at 100 episodes and writes the
table; the tests run them on a few seeds.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sheafpolicy.envs.base import MultiArmEnv, wrap_angle
from sheafpolicy.envs.registry import make, make_expert, run_controller_episode

__all__ = ["Rate", "wilson_interval", "controller_rate", "expert_rate", "pusht2_one_arm_rate",
           "pusht2_without_yaw_feedback_rate", "pusht2_open_loop_yaw", "pour2_sides_rate", "transport_split_rate",
           "relay_independent_rate", "relay_one_arm_rate", "lift2_one_arm_rate", "lift2_without_tilt_feedback_rate",
           "lift2_independent_rate", "handover2_one_arm_rate", "handover2_independent_rate"]


def wilson_interval(successes: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (``(0, 1)`` for no episodes)."""
    if episodes == 0:
        return 0.0, 1.0
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(episodes)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


@dataclass
class Rate:
    """``successes`` of ``episodes`` (with the outcome classes and mean metrics seen)."""

    successes: int
    episodes: int
    outcomes: dict[str, int] = field(default_factory=dict)
    means: dict[str, float] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return self.successes / max(self.episodes, 1)

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)

    def __str__(self) -> str:
        lo, hi = self.interval
        return f"{self.successes}/{self.episodes} = {100 * self.rate:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def controller_rate(env: MultiArmEnv, make_controller, episodes: int, seed: int) -> Rate:
    """Success of the scripted controller ``make_controller(s)`` on the episodes of seeds
    ``s = seed .. seed + episodes - 1`` (the controller draws its own variety from ``s`` too)."""
    outcomes: collections.Counter = collections.Counter()
    sums: collections.defaultdict = collections.defaultdict(float)
    successes = 0
    for s in range(seed, seed + episodes):
        info = run_controller_episode(env, make_controller(s), s)
        successes += bool(info["success"])
        outcomes[str(info.get("outcome", "success" if info["success"] else "fail"))] += 1
        for k, v in info.items():
            if isinstance(v, (float, np.floating)):
                sums[k] += float(v)
    return Rate(successes, episodes, dict(outcomes), {k: v / episodes for k, v in sums.items()})


def expert_rate(task: str, episodes: int, seed: int, **options) -> Rate:
    """The task's own expert."""
    env = make(task, **options)
    return controller_rate(env, lambda s: make_expert(env, s), episodes, seed)


def pusht2_one_arm_rate(episodes: int, seed: int, **options) -> Rate:
    """The best single-arm controller (:class:`~sheafpolicy.envs.pusht2.OneArmPusher`)."""
    from sheafpolicy.envs.pusht2 import OneArmPusher

    return controller_rate(make("pusht2", **options), lambda s: OneArmPusher(np.random.default_rng(s)), episodes, seed)


def pusht2_without_yaw_feedback_rate(episodes: int, seed: int, **options) -> Rate:
    """The pusht2 expert with its orientation feedback off (``yaw_feedback=False``)."""
    from sheafpolicy.envs.pusht2 import PushT2Expert

    return controller_rate(make("pusht2", **options),
                           lambda s: PushT2Expert(np.random.default_rng(s), yaw_feedback=False), episodes, seed)


def pusht2_open_loop_yaw(episodes: int, seed: int, friction: str, speed: float = 0.5, distance: float = 0.10,
                         half_spacing: float = 0.05, **options) -> np.ndarray:
    """Yaw change (degrees) of the T under an open-loop straight push at equal speeds.

    For each start (the pusht2 starts whose push runs along the T's axis of symmetry: bar towards
    or away from the arms), both tips are placed touching the T's face at ``+-half_spacing`` from
    its axis; then both commands advance alike at ``speed`` (of the action scale) along the axis
    until the T has moved ``distance`` metres (or the episode ends). Returns one yaw change per
    such start among ``episodes`` consecutive seeds. ``options``: other pusht2 options
    (``friction_left=0.2``, ...).
    """
    from sheafpolicy.envs.pusht2 import AWAY_FROM_ARMS, TIP_HEIGHT, PushT2Expert, push_axis

    env = make("pusht2", friction=friction, max_steps=400, **options)
    radius = env.scene.geometry.tool_radius
    changes = []
    for s in range(seed, seed + episodes):
        env.reset(seed=s)
        centre, yaw = env.t_pose()
        d, kind = push_axis(yaw, AWAY_FROM_ARMS)
        if kind != 1:
            continue
        n = np.array([-d[1], d[0]])
        for arm, off in enumerate((half_spacing, -half_spacing)):  # arm 0 on the left of the push
            q = PushT2Expert.ray(env, centre + off * n - 0.4 * d, d)
            env.scene.set_arm(arm, np.array([*(q - (radius + 0.002) * d), TIP_HEIGHT]), -np.pi / 2)
        mujoco.mj_forward(env.scene.model, env.scene.data)
        env.targets[:, :3] = env.scene.tips()
        start, yaw0 = env.t_pose()
        while env.agents and (env.t_pose()[0] - start) @ d < distance:
            env.step({f"arm{i}": env.action_from_world(i, speed * d) for i in range(2)})
        changes.append(float(np.degrees(wrap_angle(env.t_pose()[1] - yaw0))))
    return np.array(changes)


def pour2_sides_rate(episodes: int, seed: int, sides: tuple[float, float], **options) -> Rate:
    """The pour2 expert with the cup arm committed to ``sides[0]`` and the pot arm to ``sides[1]``
    (``+1`` north, ``-1`` south)."""
    from sheafpolicy.envs.pour2 import Pour2Expert

    return controller_rate(make("pour2", **options), lambda s: Pour2Expert(np.random.default_rng(s), sides=sides),
                           episodes, seed)


def transport_split_rate(n_arms: int, episodes: int, seed: int, **options) -> Rate:
    """The transport expert with the first half of the arms going north and the rest south."""
    from sheafpolicy.envs.transport import TransportExpert

    sides = [1.0 if i < n_arms // 2 else -1.0 for i in range(n_arms)]
    env = make("transport_n", n_arms=n_arms, **options)
    return controller_rate(env, lambda s: TransportExpert(np.random.default_rng(s), sides=sides), episodes, seed)


def relay_independent_rate(n_arms: int, episodes: int, seed: int, **options) -> Rate:
    """The relay expert with each arm drawing its own hand-off points (giver and receiver agree by chance)."""
    from sheafpolicy.envs.relay import RelayExpert

    env = make("relay_n", n_arms=n_arms, **options)
    return controller_rate(env, lambda s: RelayExpert(np.random.default_rng(s), independent=True), episodes, seed)


def relay_one_arm_rate(n_arms: int, episodes: int, seed: int, **options) -> Rate:
    """The best one-arm controller (:class:`~sheafpolicy.envs.relay.OneArmCarrier`): arm 0 carries alone."""
    from sheafpolicy.envs.relay import OneArmCarrier

    return controller_rate(make("relay_n", n_arms=n_arms, **options), lambda s: OneArmCarrier(), episodes, seed)


def lift2_one_arm_rate(episodes: int, seed: int, **options) -> Rate:
    """The lift2 expert with arm 1 idle and arm 0 lifting its handle regardless (its tilt feedback,
    which would hold it back to the idle side's height, off)."""
    from sheafpolicy.envs.robosuite_lift2 import Lift2Expert

    return controller_rate(make("lift2", **options),
                           lambda s: Lift2Expert(np.random.default_rng(s), idle=(1,), tilt_gain=0.0), episodes, seed)


def lift2_without_tilt_feedback_rate(episodes: int, seed: int, **options) -> Rate:
    """The lift2 expert with its tilt feedback off (``tilt_gain=0``): both arms lift at the agreed speed."""
    from sheafpolicy.envs.robosuite_lift2 import Lift2Expert

    return controller_rate(make("lift2", **options), lambda s: Lift2Expert(np.random.default_rng(s), tilt_gain=0.0),
                           episodes, seed)


def lift2_independent_rate(episodes: int, seed: int, tilt_feedback: bool = True, **options) -> Rate:
    """The lift2 expert with each arm drawing its own lift speed, with or without its tilt feedback."""
    from sheafpolicy.envs.robosuite_lift2 import Lift2Expert

    gain = Lift2Expert.TILT_GAIN if tilt_feedback else 0.0
    return controller_rate(make("lift2", **options),
                           lambda s: Lift2Expert(np.random.default_rng(s), tilt_gain=gain, independent=True),
                           episodes, seed)


def handover2_one_arm_rate(idle: int, episodes: int, seed: int, **options) -> Rate:
    """The handover2 expert with arm ``idle`` still: with the receiver (1) idle the giver presents
    the hammer and lets go; with the giver (0) idle the receiver reaches for the hammer on the table."""
    from sheafpolicy.envs.robosuite_handover2 import Handover2Expert

    return controller_rate(make("handover2", **options),
                           lambda s: Handover2Expert(np.random.default_rng(s), idle=(idle,)), episodes, seed)


def handover2_independent_rate(episodes: int, seed: int, **options) -> Rate:
    """The handover2 expert with the receiver drawing the hand-off point (its height band: the mode) on its own."""
    from sheafpolicy.envs.robosuite_handover2 import Handover2Expert

    return controller_rate(make("handover2", **options),
                           lambda s: Handover2Expert(np.random.default_rng(s), independent=True), episodes, seed)
