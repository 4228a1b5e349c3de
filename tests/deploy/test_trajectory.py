"""ruckig's output stays within the configured limits while re-targeted, and continues from the commanded state."""

import numpy as np

from deploy.trajectory import JointTrajectory, TrajectoryLimits


def test_random_retargeted_run_stays_within_limits():
    limits = TrajectoryLimits(max_velocity=(1.0, 0.8, 0.8, 1.2, 1.2, 1.5), max_acceleration=3.0, max_jerk=30.0)
    dt = 0.004
    lower, upper = -np.full(6, 3.0), np.full(6, 3.0)
    traj = JointTrajectory(np.zeros(6), dt, limits)
    v_max, a_max, j_max = limits.arrays(6)
    rng = np.random.default_rng(0)
    prev_a = traj.acceleration
    for i in range(3000):
        if i % int(rng.integers(5, 60)) == 0:  # a new target every 20-240 ms, often before the last is reached
            traj.set_target(rng.uniform(-2.5, 2.5, 6))
        q = traj.step()
        v, a = traj.velocity, traj.acceleration
        assert np.all(np.abs(v) <= v_max * (1 + 1e-6) + 1e-9)
        assert np.all(np.abs(a) <= a_max * (1 + 1e-6) + 1e-9)
        assert np.all(np.abs(a - prev_a) / dt <= j_max * (1 + 1e-3) + 1e-6)
        assert np.all(q >= lower - 1e-9) and np.all(q <= upper + 1e-9)
        prev_a = a


def test_reaches_target_at_rest_and_decelerates():
    traj = JointTrajectory(np.zeros(6), 0.004)
    traj.set_target(np.full(6, 0.3))
    for _ in range(1000):
        traj.step()
    np.testing.assert_allclose(traj.position, 0.3, atol=1e-9)
    assert traj.at_rest
    traj.set_target(np.full(6, -1.0))
    for _ in range(50):
        traj.step()
    moving = traj.position.copy()
    assert not traj.at_rest
    traj.decelerate()
    for _ in range(500):
        traj.step()
    assert traj.at_rest
    assert np.all(traj.position < moving)  # it kept going a little while braking, never jumped back


def test_each_step_continues_from_the_last_commanded_state():
    traj = JointTrajectory(np.zeros(6), 0.004)
    traj.set_target(np.ones(6))
    qs = [traj.step() for _ in range(100)]
    traj.set_target(np.ones(6))  # re-targeting every cycle (as the loop does) must not restart the motion
    qs += [traj.step() for _ in range(5)]
    steps = np.diff(np.array(qs), axis=0)[:, 0]
    assert np.all(steps > 0)
    assert np.max(np.abs(np.diff(steps))) < 1e-4  # no velocity jump at the re-target
