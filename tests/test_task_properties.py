"""The task property table (docs/tasks.md) as tests: fewer episodes and looser bounds than the
benchmark (benchmarks/task_properties.py), seeds disjoint from collection and evaluation."""

import numpy as np
import pytest

from sheafpolicy.envs import make
from sheafpolicy.envs import properties as P

SEED = 900000


@pytest.mark.parametrize("friction", ["symmetric", "asymmetric"])
def test_pusht2_one_arm_cannot_do_it(friction):
    assert P.pusht2_one_arm_rate(2, SEED, friction=friction).successes == 0


def test_pusht2_one_arm_is_weaker_than_the_t():
    """The force limit of one arm is below the T's friction at the nominal coefficient."""
    env = make("pusht2")
    assert env.scene.spec.tip_servo.force_xy < env.t_mass * 9.81 * env.task_options["friction_nominal"]


def test_pour2_different_sides_spill():
    rate = P.pour2_sides_rate(1, SEED, (1.0, -1.0), n_beans=8)
    assert rate.successes == 0 and rate.outcomes == {"CF": 1} and rate.means["spilled"] > 0.5


def test_transport_split_strategies_fail():
    assert P.transport_split_rate(4, 2, SEED).successes == 0


def test_wilson_interval():
    lo, hi = P.wilson_interval(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35
    lo, hi = P.wilson_interval(95, 100)
    assert lo < 0.95 < hi and hi < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("sides", [(1.0, 1.0), (-1.0, -1.0)])
def test_pour2_same_side_succeeds(sides):
    assert P.pour2_sides_rate(2, SEED, sides, n_beans=12).successes == 2


@pytest.mark.slow
def test_pusht2_without_yaw_feedback_holds_nominal_but_not_asymmetric_friction():
    nominal = P.pusht2_without_yaw_feedback_rate(8, SEED)
    asymmetric = P.pusht2_without_yaw_feedback_rate(8, SEED, friction="asymmetric")
    assert nominal.successes >= 5 and asymmetric.successes <= 4 and nominal.successes > asymmetric.successes


@pytest.mark.slow
def test_pusht2_asymmetric_friction_turns_an_open_loop_push():
    nominal = np.abs(P.pusht2_open_loop_yaw(12, SEED, "symmetric"))
    asymmetric = np.abs(P.pusht2_open_loop_yaw(12, SEED, "asymmetric"))
    assert len(asymmetric) >= 4 and asymmetric.mean() - nominal.mean() >= 8.0


@pytest.mark.slow
@pytest.mark.parametrize("n_arms", [12, 16])
def test_transport_expert_at_large_n(n_arms):
    assert P.expert_rate("transport_n", 2, SEED, n_arms=n_arms).successes == 2
