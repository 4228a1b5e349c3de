"""The control loop on the MuJoCo mock: tracking, workspace clamp, NaN guard, watchdog, clean shutdown."""

import sys

import numpy as np
import pytest

from deploy.loop import ControlLoop, LoopConfig, format_timings
from deploy.robot import MockConfig, MockRobot
from deploy.safety import SafetyConfig
from fame.errors import ConfigError, RobotError, SafetyError

DOWN_SPEED = np.array([0.0, 0.0, -0.01, -1.0])


@pytest.fixture
def robot():
    r = MockRobot(MockConfig(realtime=False))
    with r:
        yield r


def test_moves_the_tcp_to_a_commanded_position(robot):
    with ControlLoop(robot) as loop:
        start = robot.read_state().tcp_position
        for _ in range(10):
            assert loop.command(np.array([0.005, 0.01, -0.004, -1.0]))
            loop.wait(0.1)
        loop.wait(1.0)
        goal = start + 10 * np.array([0.005, 0.01, -0.004])
        np.testing.assert_allclose(loop.target_position, goal, atol=2e-4)  # after the watchdog: where it rests
        assert np.linalg.norm(robot.read_state().tcp_position - goal) < 0.002
        loop.move_to(np.array([0.42, -0.05, 0.12]))
        loop.wait(2.0)
        assert np.linalg.norm(robot.read_state().tcp_position - [0.42, -0.05, 0.12]) < 0.002
        assert loop.stats()["cycles"] == pytest.approx((1.0 + 1.0 + 2.0) * loop.rate, abs=2)


def test_a_target_outside_the_box_is_clamped(robot):
    cfg = LoopConfig(safety=SafetyConfig(workspace_min=(0.15, -0.45, 0.10)))
    with ControlLoop(robot, cfg) as loop:
        for _ in range(30):  # 30 x 1 cm down from z = 0.23 would end at -0.07: below the box and the table
            loop.command(np.array([0.0, 0.0, -0.01, -1.0]))
            loop.wait(0.1)
        loop.wait(1.0)
        assert loop.target_position[2] == pytest.approx(0.10, abs=2e-4)
        assert robot.read_state().tcp_position[2] == pytest.approx(0.10, abs=0.002)
        assert loop.interventions["workspace_clamp"] > 0


def test_a_nan_command_is_rejected_and_the_arm_stays(robot):
    with ControlLoop(robot) as loop:
        loop.wait(0.2)
        before = robot.read_state().q
        assert not loop.command(np.array([np.nan, 0.0, 0.0, 0.0]))
        assert not loop.command(np.array([0.0, np.inf, 0.0, 0.0]))
        loop.wait(0.5)
        np.testing.assert_allclose(robot.read_state().q, before, atol=1e-4)
        assert loop.interventions["non_finite_rejected"] == 2
        with pytest.raises(ConfigError, match="4 entries"):
            loop.command(np.zeros(3))


def test_the_watchdog_brings_the_arm_to_rest_when_commands_stop(robot):
    cfg = LoopConfig(safety=SafetyConfig(watchdog_timeout=0.3))
    with ControlLoop(robot, cfg) as loop:
        for _ in range(5):
            loop.command(np.array([0.03, 0.0, 0.0, -1.0]))  # runs ahead: the arm is still moving when they stop
            loop.wait(0.1)
        assert not loop.at_rest
        loop.wait(0.3 + 1.0)
        assert loop.interventions["watchdog"] == 1
        assert loop.at_rest
        rest = robot.read_state()
        loop.wait(0.5)
        assert np.linalg.norm(robot.read_state().tcp_position - rest.tcp_position) < 1e-4
        assert np.max(np.abs(robot.read_state().dq)) < 1e-2


def test_an_exception_in_the_body_stops_the_robot(robot):
    with pytest.raises(KeyboardInterrupt), ControlLoop(robot) as loop:
        loop.command(DOWN_SPEED)
        loop.wait(0.1)
        raise KeyboardInterrupt
    assert robot.stopped
    with pytest.raises(RobotError, match="stopped"):
        robot.servo(robot.read_state().q)


class FailingMock(MockRobot):
    """The mock with a servo call that fails after a while, as a network drop would."""

    fail_after = 50

    def servo(self, q):
        self.fail_after -= 1
        if self.fail_after < 0:
            raise RobotError("connection lost")
        super().servo(q)


def test_a_servo_failure_stops_the_robot_and_reaches_the_caller():
    r = FailingMock(MockConfig(realtime=False))
    with r:
        loop = ControlLoop(r).start()
        loop.command(DOWN_SPEED)
        with pytest.raises(RobotError, match="connection lost"):
            loop.wait(1.0)
        assert r.stopped
        with pytest.raises(SafetyError, match="connection lost"):
            loop.command(DOWN_SPEED)
        loop.close()


def test_estop_latches_until_reset(robot):
    with ControlLoop(robot) as loop:
        loop.command(DOWN_SPEED)
        loop.wait(0.1)
        loop.estop()
        assert robot.stopped
        with pytest.raises(SafetyError, match="emergency stop"):
            loop.command(DOWN_SPEED)
        loop.reset_estop()
        assert loop.command(DOWN_SPEED)
        loop.wait(0.2)


def test_real_time_thread_runs_and_reports_timings():
    r = MockRobot(MockConfig(realtime=True))
    with r, ControlLoop(r) as loop:
        z0 = r.read_state().tcp_position[2]
        for _ in range(4):
            loop.command(np.array([0.0, 0.0, -0.01, -1.0]))
            loop.wait(0.1)
        loop.wait(0.4)
        stats = loop.stats()
        assert stats["cycles"] > 10
        assert r.read_state().tcp_position[2] < z0 - 0.01
        table = format_timings(stats["timings_ms"])
        for section in ("ik", "ruckig", "servo", "cycle", "period"):
            assert section in table
    assert r.stopped


def test_the_wall_clock_loop_lowers_the_switch_interval_while_it_runs_and_restores_it(robot):
    """The servo thread waits for another thread's Python at most the switch interval: lowered below a servo period
    while a wall-clock loop runs, Python's own again after it (and untouched with switch_interval None)."""
    before = sys.getswitchinterval()
    r = MockRobot(MockConfig(realtime=True))
    with r, ControlLoop(r) as loop:
        assert sys.getswitchinterval() == pytest.approx(LoopConfig().switch_interval)
        assert LoopConfig().switch_interval < loop.dt
        loop.estop()
        loop.reset_estop()  # a restart keeps what to restore
        loop.wait(0.05)
    assert sys.getswitchinterval() == before
    r = MockRobot(MockConfig(realtime=True))
    with r, ControlLoop(r, LoopConfig(switch_interval=None)):
        assert sys.getswitchinterval() == before
    # Two loops at once (two arms in one process): the first to close leaves it lowered for the other.
    r1, r2 = MockRobot(MockConfig(realtime=True)), MockRobot(MockConfig(realtime=True))
    with r1, r2:
        a, b = ControlLoop(r1).start(), ControlLoop(r2).start()
        a.close()
        assert sys.getswitchinterval() == pytest.approx(LoopConfig().switch_interval)
        b.close()
    assert sys.getswitchinterval() == before
    with pytest.raises(ConfigError, match="switch_interval"):
        ControlLoop(robot, LoopConfig(switch_interval=0.0))


def test_rate_above_the_robots_limit_is_refused(robot):
    with pytest.raises(ConfigError, match="servo rate"):
        ControlLoop(robot, LoopConfig(rate_hz=1000.0))


def test_a_start_outside_the_workspace_box_is_refused(robot):
    with pytest.raises(SafetyError, match="outside the workspace box"):
        ControlLoop(robot, LoopConfig(safety=SafetyConfig(workspace_max=(0.70, 0.45, 0.20)))).start()


def test_the_lead_cap_applies_after_the_clamp(robot):
    with ControlLoop(robot) as loop:
        p0 = loop.target_position
        loop.command(np.array([0.05, 0.0, 0.0, -1.0]))
        loop.command(np.array([0.05, 0.0, 0.0, -1.0]))  # no time to move: the target may lead by 5 cm, not 10
        assert np.linalg.norm(loop.target_position - p0) <= 0.05 + 1e-9
        assert loop.interventions["lead_cap"] == 1


def test_estop_and_reset_on_the_real_time_thread():
    r = MockRobot(MockConfig(realtime=True))
    with r, ControlLoop(r) as loop:
        loop.command(DOWN_SPEED)
        loop.wait(0.1)
        loop.estop()
        assert r.stopped and loop._thread is None
        loop.reset_estop()
        assert loop.command(DOWN_SPEED)
        loop.wait(0.1)
        assert loop.stats()["cycles"] > 0 and loop._error is None


class NoGripperReading(MockRobot):
    """A driver whose gripper reading failed (the xArm driver reports NaN then)."""

    def read_state(self):
        s = super().read_state()
        s.gripper = float("nan")
        return s


def test_gripper_commands_are_sent_even_when_its_reading_is_unknown():
    r = NoGripperReading(MockConfig(realtime=False))
    with r, ControlLoop(r) as loop:
        loop.command(np.array([0.0, 0.0, 0.0, 1.0]))  # close
        loop.wait(1.0)
        tendon = r.model.tendon("gripper_opening").id
        assert r.data.ten_length[tendon] < 0.01
