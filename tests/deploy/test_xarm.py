"""XArmRobot through the real, unmodified xarm-python-sdk against the kit's controller simulator (deploy/xarm/sim.py).

Each test gets its own simulator on a fresh loopback address (the `xarm_sim` fixture); no network, no hardware.
"""

from __future__ import annotations

import itertools
import logging
import math
import sys
import time

import numpy as np
import pytest

from deploy.kinematics import Kinematics
from deploy.model import HOME, TCP_OFFSET
from deploy.xarm import CONTROLLER_ERRORS, CONTROLLER_WARNINGS, XArmConfig, XArmRobot, describe_return
from deploy.xarm import protocol as P
from deploy.xarm.codes import GRIPPER_ERRORS
from deploy.xarm.sim import STATE_RUN, STATE_STOP
from fame.errors import ConfigError, RobotError

# Wall clock (the controller simulator's threads report and servo at its rates): these run alone, after
# the parallel part (conftest).
pytestmark = pytest.mark.serial


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


class FakeClock:
    """The driver's clock, moving only when slept on: pacing becomes exact while the link stays real."""

    realtime = False

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


def arm(sim, kin, clock=None, **cfg) -> XArmRobot:
    """A connected XArmRobot on the simulator."""
    robot = XArmRobot(XArmConfig(ip=sim.address, **cfg), clock=clock, kinematics=kin)
    robot.connect()
    return robot


def sent(sim) -> np.ndarray:
    """(n, 6) the servo targets the controller took."""
    return np.array([q for _, q in sim.servo_log])


def wait_for(condition, seconds: float = 3.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


# ---------------------------------------------------------------------- config and addresses
def test_config_refuses_unsafe_values_and_addresses_the_sdk_would_take_for_a_serial_port():
    with pytest.raises(ConfigError, match="disables the xArm's collision detection"):
        XArmConfig(ip="192.0.2.1", collision_sensitivity=0)
    for bad in (
        dict(collision_sensitivity=6),
        dict(servo_rate_hz=300),
        dict(servo_rate_hz=0),
        dict(max_tcp_step_m=0.02),
        dict(max_joint_step_rad=0.5),
        dict(report_timeout_s=0),
        dict(ip=""),
    ):
        with pytest.raises(ConfigError):
            XArmConfig(**{"ip": "192.0.2.1", **bad})
    for ip in ("/dev/ttyUSB0", "COM3", "192.168.1", "arm.local", "localhost"):
        with pytest.raises(ConfigError, match="IPv4"):
            XArmConfig(ip=ip)
    cfg = XArmConfig(ip="192.0.2.1")
    assert (cfg.servo_rate_hz, cfg.max_tcp_step_m, cfg.collision_sensitivity) == (200.0, 0.005, 3)
    assert cfg.tcp_offset_m == TCP_OFFSET


def test_the_factory_builds_what_the_command_line_names():
    from deploy.factory import make_robot

    for bad in ("/dev/ttyUSB0", "192.168.1", "arm.local", ""):
        with pytest.raises(ConfigError, match=r"IPv4|needs --ip"):
            make_robot("xarm", bad)
    assert make_robot("xarm", "192.168.1.208").cfg.ip == "192.168.1.208"  # built, not connected
    assert make_robot("mock", rate=100.0).servo_rate_hz == 100.0
    with pytest.raises(ConfigError, match="unknown robot"):
        make_robot("ur5")


def test_missing_sdk_says_how_to_install(kin, monkeypatch):
    monkeypatch.setitem(sys.modules, "xarm", None)  # makes `import xarm.wrapper` raise ImportError
    monkeypatch.setitem(sys.modules, "xarm.wrapper", None)
    with pytest.raises(RobotError, match=r"pip install 'fame-kit\[xarm\]'"):
        XArmRobot(XArmConfig(ip="192.0.2.1"), kinematics=kin).connect()


def test_nothing_listening_is_a_robot_error(kin, xarm_sim):
    sim = xarm_sim()
    sim.stop()
    with pytest.raises(RobotError, match=rf"could not connect to the xArm at {sim.address}"):
        XArmRobot(XArmConfig(ip=sim.address), kinematics=kin).connect()


def test_the_code_tables_cover_every_code_the_sdk_defines():
    from xarm.core.config.x_code import ControllerErrorCodeMap, ControllerWarnCodeMap, GripperErrorCodeMap

    for table, ours in ((ControllerErrorCodeMap, CONTROLLER_ERRORS), (ControllerWarnCodeMap, CONTROLLER_WARNINGS),
                        (GripperErrorCodeMap, GRIPPER_ERRORS)):  # fmt: skip
        missing = {k for k in table if isinstance(k, int)} - set(ours)
        assert not missing, missing
    assert "trajectory" in CONTROLLER_ERRORS[40][0] and "IK" not in CONTROLLER_ERRORS[40][0]
    for code in (-9, -8, 9, 102):
        assert "recover" in describe_return(code) or "limits" in describe_return(code)


def test_the_kits_joint_limit_tables_are_the_sdks():
    from xarm.core.config.x_config import XCONF

    tables = XCONF.Robot.JOINT_LIMITS[6]
    assert np.allclose(P.joint_limits("XI1304000001"), tables[XCONF.Robot.Type.XARM6_X4])
    assert np.allclose(P.joint_limits("XI1305000001"), tables[XCONF.Robot.Type.XARM6_X4_1305])
    assert np.allclose(P.joint_limits("XI8500000001"), tables[XCONF.Robot.Type.XARM6_X4])


# ---------------------------------------------------------------------- connect
def test_connect_sequence_units_and_identity(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin, collision_sensitivity=4)
    assert (sim.mode, sim.state, sim.enabled, sim.sensitivity, sim.gripper_enabled) == (1, STATE_RUN, True, 4, True)
    calls = list(sim.calls)
    enable, mode = calls.index(P.MOTION_EN), calls.index(P.SET_MODE)
    assert enable < mode < len(calls) - 1 - calls[::-1].index(P.SET_STATE)
    info = robot.info()
    assert info["serial"] == "XI1304000001" and "v1.12.0" in info["firmware"]
    assert info["tcp_offset_matches"] is True and info["units"] == "radians, metres"
    s = robot.read_state()
    assert np.allclose(s.q, HOME, atol=1e-5)
    p, r = kin.fk(s.q)
    assert np.allclose(s.tcp_position, p, atol=1e-4) and np.allclose(s.tcp_rotation, r, atol=1e-4)
    assert math.isclose(s.gripper, 0.085, abs_tol=2e-4)
    robot.disconnect()
    assert (sim.state, sim._mode_pending) == (STATE_STOP, 0)  # stopped; position mode at the next set_state(0)


def test_connect_with_an_error_and_a_warning_pending(kin, xarm_sim):
    # The SDK's clean_error returns 2 while a warning is pending, and clean_warn 1 while an error is: the driver
    # used to take either for a failure, so connect() and recover() failed whenever both were pending.
    sim = xarm_sim()
    sim.raise_error(31)
    sim.raise_warning(11)
    robot = arm(sim, kin)
    assert (sim.error, sim.warning, sim.state) == (0, 0, STATE_RUN)
    robot.servo(np.array(HOME))
    sim.raise_error(24)
    sim.raise_warning(12)
    with pytest.raises(RobotError, match=r"C24 \(speed exceeds limit\)"):
        robot.servo(np.array(HOME))
    robot.recover()
    assert (sim.error, sim.warning, sim.state) == (0, 0, STATE_RUN)
    robot.servo(np.array(HOME))
    robot.disconnect()


def test_a_warning_that_stays_does_not_fail_connect(kin, xarm_sim, caplog):
    # set_collision_sensitivity, like clean_error, returns 2 while a warning is pending.
    sim = xarm_sim()
    sim.raise_warning(11)
    sim.faults.sticky_warning = True  # clean_warn cannot clear it (the controller re-raises it at once)
    with caplog.at_level(logging.WARNING, logger="deploy.xarm"):
        robot = arm(sim, kin, collision_sensitivity=2)
    assert sim.sensitivity == 2 and sim.warning == 11
    assert "still warns W11" in caplog.text
    robot.disconnect()


def test_an_emergency_stop_at_connect_is_refused_with_its_meaning(kin, xarm_sim):
    sim = xarm_sim()
    sim.press_estop()
    robot = XArmRobot(XArmConfig(ip=sim.address), kinematics=kin)
    with pytest.raises(RobotError, match=r"C1 \(the emergency stop button"):
        robot.connect()
    assert not sim.enabled and P.MOTION_EN not in sim.calls
    with pytest.raises(RobotError, match="not connected"):
        robot.servo(np.array(HOME))


def test_a_controller_tcp_offset_that_differs_is_flagged_and_can_be_set(kin, xarm_sim, caplog):
    sim = xarm_sim(tcp_offset=(0.0,) * 6)
    with caplog.at_level(logging.WARNING, logger="deploy.xarm"):
        robot = arm(sim, kin)
    assert robot.info()["tcp_offset_matches"] is False and "--set-tcp-offset" in caplog.text
    robot.set_tcp_offset()
    assert np.allclose(sim.tcp_offset, [0, 0, 1000 * TCP_OFFSET, 0, 0, 0])
    assert robot.info()["tcp_offset_matches"] is True and sim.state == STATE_RUN
    s = robot.read_state()
    assert np.allclose(s.tcp_position, kin.fk(s.q)[0], atol=1e-4)
    robot.disconnect()


# ---------------------------------------------------------------------- servo
def test_the_rate_cap_waits_never_drops(kin, xarm_sim):
    sim = xarm_sim()
    for rate in (200.0, 250.0):
        clock = FakeClock()
        robot = arm(sim, kin, clock=clock, servo_rate_hz=rate)
        t0 = clock.t
        for i in range(50):
            robot.servo(np.array(HOME) + 1e-4 * i)  # no sleep between calls
        assert robot.interventions["rate_waits"] == 49
        assert clock.t - t0 == pytest.approx(49 * max(0.8 / rate, 1 / 250))
        assert len(sim.servo_log) >= 50  # every command reached the controller
        robot.disconnect()
        sim.servo_log.clear()


def test_no_wait_when_the_caller_keeps_the_rate(kin, xarm_sim):
    clock = FakeClock()
    robot = arm(xarm_sim(), kin, clock=clock)
    for i in range(20):
        clock.t += 0.0045  # a loop at 200 Hz that jitters 0.5 ms early is not made to wait
        robot.servo(np.array(HOME) + 1e-4 * i)
    assert robot.interventions["rate_waits"] == 0
    robot.disconnect()


def test_the_step_cap_clips_along_the_joint_line(kin, xarm_sim):
    sim = xarm_sim()
    clock = FakeClock()
    cfg = dict(max_tcp_step_m=0.005, max_joint_step_rad=0.03)
    robot = arm(sim, kin, clock=clock, **cfg)
    q0 = np.array(HOME)
    target = q0 + np.array([0.4, 0.3, -0.3, 0.0, 0.2, 0.0])  # tens of cm away
    for _ in range(200):
        clock.t += 0.005
        robot.servo(target)
    cmds = [q0, *sent(sim)]
    for a, b in itertools.pairwise(cmds):
        assert np.max(np.abs(b - a)) <= cfg["max_joint_step_rad"] + 1e-6  # fp32 on the wire
        assert np.linalg.norm(kin.fk(b)[0] - kin.fk(a)[0]) <= cfg["max_tcp_step_m"] + 1e-6
        u = (b - q0) / np.linalg.norm(b - q0)
        assert np.allclose(u, (target - q0) / np.linalg.norm(target - q0), atol=1e-5)  # on the line to the target
    assert np.allclose(cmds[-1], target, atol=1e-6)  # it gets there, at the cap, and the controller took each step
    clips = robot.interventions["step_clips"]
    assert 10 < clips < 200 and sim.error == 0
    robot.servo(target + 0.001)  # a small step passes untouched
    assert np.allclose(sent(sim)[-1], target + 0.001, atol=1e-6)
    assert robot.interventions["step_clips"] == clips
    assert wait_for(lambda: np.allclose(robot.read_state().q, target + 0.001, atol=2e-3))  # the physics followed
    robot.disconnect()


def test_bad_targets_are_refused_before_the_controller_sees_them(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    n = len(sim.calls)
    q = np.array(HOME)
    for bad in (
        np.where(np.arange(6) == 2, np.nan, q),
        np.where(np.arange(6) == 0, np.inf, q),
        np.where(np.arange(6) == 1, 3.0, q),  # joint 2 tops out at 2.0944 rad
        q[:5],
    ):
        with pytest.raises(RobotError):
            robot.servo(bad)
    assert len(sim.calls) == n
    robot.disconnect()


def test_an_arm_with_a_later_serial_gets_the_sdks_narrower_limits(kin, xarm_sim):
    # Serials 1305..8499 narrow joints 2 and 3 in the SDK, which refuses beyond them with -8 (out of range).
    sim = xarm_sim(serial="XI1310000001")
    robot = arm(sim, kin)
    lo, hi = np.array(robot.info()["joint_limits_rad"]).T
    assert hi[2] == pytest.approx(0.174532) and lo[1] == pytest.approx(-2.042035)
    q = np.array(HOME)
    q[2] = 0.18  # inside the URDF (0.19198), outside this arm's 0.174532
    n = len(sim.servo_log)
    with pytest.raises(RobotError, match="outside the joint limits"):
        robot.servo(q)
    assert len(sim.servo_log) == n
    robot.disconnect()


def test_a_pending_error_stops_the_arm_and_names_the_code(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    robot.servo(np.array(HOME))
    sim.raise_error(22)
    with pytest.raises(RobotError, match=r"C22 \(self-collision error\)"):
        for _ in range(50):  # the reply's status byte or the report, whichever says it first
            robot.servo(np.array(HOME))
    assert robot.stopped
    with pytest.raises(RobotError, match="recover"):
        robot.servo(np.array(HOME))
    robot.recover()
    robot.servo(np.array(HOME) + 0.01)
    robot.disconnect()


def test_a_stop_from_outside_is_return_code_9_and_recover_sets_the_state_again(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    robot.servo(np.array(HOME))
    with sim._lock:
        sim._set_state(STATE_STOP)  # someone pressed stop in UFACTORY Studio
    with pytest.raises(RobotError, match=r"return code 9 .*stopped .*recover"):
        robot.servo(np.array(HOME))
    assert robot.stopped
    robot.recover()
    robot.servo(np.array(HOME) + 0.01)
    assert sim.state == STATE_RUN
    robot.disconnect()


def test_warnings_are_counted_from_the_warning_code(kin, xarm_sim):
    # set_servo_angle_j never returns 2: a warning only shows in the reports' warning code.
    sim = xarm_sim()
    robot = arm(sim, kin)
    sim.raise_warning(11)
    assert wait_for(lambda: robot._report_codes[1] == 11)
    for i in range(5):
        robot.servo(np.array(HOME) + 1e-4 * i)
    assert robot.interventions["warnings"] == 1  # one new code, counted once
    sim.raise_warning(15)
    assert wait_for(lambda: robot._report_codes[1] == 15)
    robot.servo(np.array(HOME))
    assert robot.interventions["warnings"] == 2
    robot.disconnect()


def test_slow_replies_are_counted_and_logged_once(kin, xarm_sim, caplog):
    sim = xarm_sim()
    robot = arm(sim, kin)
    sim.delay_replies(0.08)
    with caplog.at_level(logging.WARNING, logger="deploy.xarm"):
        for i in range(3):
            robot.servo(np.array(HOME) + 1e-4 * i)
    sim.delay_replies(0)
    assert robot.interventions["slow_calls"] == 3
    assert caplog.text.count("set_servo_angle_j blocked") == 1  # rate-limited, not every cycle
    robot.disconnect()


# ---------------------------------------------------------------------- faults
def test_stalled_reports_stop_the_arm(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin, report_timeout_s=0.3)
    robot.servo(np.array(HOME))
    sim.stall_reports()
    time.sleep(0.4)
    with pytest.raises(RobotError, match=r"no report from the xArm for [\d.]+ s .*stopped"):
        robot.servo(np.array(HOME))
    assert sim.state == STATE_STOP and robot.stopped
    sim.stall_reports(False)
    assert wait_for(lambda: time.monotonic() - robot._report_t < 0.2)
    robot.recover()
    robot.servo(np.array(HOME) + 0.01)
    robot.disconnect()


def test_a_dropped_connection_ends_in_an_error_and_a_fresh_connect_works(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    robot.servo(np.array(HOME))
    sim.drop_connections()
    with pytest.raises(RobotError, match=r"the link to the xArm at .* is down: .*return code (-1|3|8)"):
        for i in range(100):
            robot.servo(np.array(HOME) + 1e-4 * i)
            time.sleep(0.01)
    robot.disconnect()  # must not hang or raise on a dead link
    again = arm(sim, kin)
    again.servo(np.array(HOME))
    again.disconnect()


def test_a_link_that_drops_between_the_joint_and_pose_reads_is_said_to_be_down(kin, xarm_sim, monkeypatch):
    # The race the recorder's link-fault test met once in a suite: the joints came back, then the pose read failed.
    # The simulator drops the connection just before the SDK's own get_position runs; only that timing is forced.
    sim = xarm_sim()
    robot = arm(sim, kin)
    try:
        assert robot.read_state().q.shape == (6,)
        real = robot._api.get_position

        def dropped(*a, **k):
            sim.drop_connections()
            return real(*a, **k)

        monkeypatch.setattr(robot._api, "get_position", dropped)
        with pytest.raises(RobotError, match=r"the link to the xArm at .* is down: get_position gave return code"):
            robot.read_state()
    finally:
        robot.disconnect()


def test_a_collision_from_mujoco_contacts_raises_c31_and_stops(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    q = np.array(HOME)
    with pytest.raises(RobotError, match=r"C31 \(collision caused abnormal current\)"):
        for _ in range(600):  # press the gripper down into the table, 4 mrad per 10 ms
            q = q + np.array([0.0, 0.004, -0.001, 0.0, 0.0, 0.0])
            robot.servo(q)
            time.sleep(0.01)
    assert sim.state == STATE_STOP and sim.last_contact_n > 0
    robot.recover()
    assert sim.error == 0 and sim.state == STATE_RUN
    robot.disconnect()


def test_the_emergency_stop_latches_until_released(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    sim.press_estop()
    with pytest.raises(RobotError, match=r"C1 \(the emergency stop button"):
        for _ in range(50):
            robot.servo(np.array(HOME))
    with pytest.raises(RobotError, match="still reports C1"):
        robot.recover()
    sim.press_estop(False)
    robot.recover()
    robot.servo(np.array(HOME))
    robot.disconnect()


def test_a_faulted_gripper_is_an_error_with_its_code_not_a_crash(kin, xarm_sim):
    # The SDK's get_gripper_position returns a bare int (102) for a faulted gripper; read_state used to unpack it.
    sim = xarm_sim()
    robot = arm(sim, kin)
    robot.set_gripper(0.04)
    assert wait_for(lambda: abs(robot.read_state().gripper - 0.04) < 0.002)
    sim.fault_gripper(23)
    with pytest.raises(RobotError, match=r"return code 102 .*gripper error 23 \(large motor position deviation"):
        robot.read_state()
    with pytest.raises(RobotError, match=r"102"):
        robot.set_gripper(0.02)
    robot.recover()  # cleans the gripper's error and enables it again
    assert sim.faults.gripper_error == 0 and sim.gripper_enabled
    robot.set_gripper(0.02)
    assert wait_for(lambda: abs(robot.read_state().gripper - 0.02) < 0.002)
    robot.disconnect()


# ---------------------------------------------------------------------- stop and shutdown
def test_stop_latches_until_recover(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    robot.stop()
    assert sim.state == STATE_STOP
    n = len(sim.servo_log)
    with pytest.raises(RobotError, match="recover"):
        robot.servo(np.array(HOME))
    assert len(sim.servo_log) == n
    robot.recover()
    robot.servo(np.array(HOME))
    assert len(sim.servo_log) == n + 1
    robot.emergency_stop()
    assert sim.state == STATE_STOP
    with pytest.raises(RobotError, match="recover"):
        robot.servo(np.array(HOME))
    robot.disconnect()


def test_clean_shutdown_when_the_body_raises(kin, xarm_sim):
    sim = xarm_sim()
    robot = XArmRobot(XArmConfig(ip=sim.address), kinematics=kin)
    with pytest.raises(ValueError), robot:
        robot.servo(np.array(HOME))
        raise ValueError("policy crashed")
    assert (sim.state, sim._mode_pending) == (STATE_STOP, 0)
    assert P.SET_MODE in list(sim.calls)[-3:] and list(sim.calls).count(P.SET_STATE) >= 2


def test_gripper_metres_to_sdk_units(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    seen = []
    for opening in (0.04, 0.085, 0.2, -0.01, 0.0123):
        robot.set_gripper(opening)
        seen.append(sim._gripper_target)
    assert seen == [400, 850, 850, 0, 123]  # 0.2 clips to 850; unchanged targets are not sent again
    with pytest.raises(RobotError, match="not finite"):
        robot.set_gripper(math.nan)
    robot.disconnect()


def test_the_control_loop_runs_at_the_robots_servo_rate(kin):
    from deploy.loop import ControlLoop

    robot = XArmRobot(XArmConfig(ip="192.0.2.1", servo_rate_hz=150.0), kinematics=kin)
    loop = ControlLoop(robot, kin=kin)
    assert loop.rate == 150.0 and loop.dt == pytest.approx(1 / 150)


def test_only_127_0_0_1_may_reach_the_sdks_unix_socket(kin, xarm_sim):
    # The SDK tries /tmp/xarmcontroller_uds_<port> first whatever the ip: with a simulator listening there (uds), an
    # arm at any other address must still be reached over the network, reports included.
    from deploy.xarm.sim import XArmSim, XArmSimConfig

    tcp = xarm_sim(serial="XI1310000001")
    with XArmSim(XArmSimConfig(lifetime_s=60.0)) as uds:
        robot = arm(tcp, kin)
        assert robot.info()["serial"] == "XI1310000001"
        robot.servo(np.array(HOME))
        assert wait_for(lambda: tcp.counts["reports"] > 2)
        robot.disconnect()
        assert uds.counts["connections"] == 0 and tcp.counts["connections"] == 2


def test_only_the_xarm6_the_kit_models_is_driven(kin, xarm_sim):
    sim = xarm_sim(robot_type=9)  # a 6-axis arm of another type: other joint ranges
    with pytest.raises(RobotError, match=r"axis 6, type 9 .*only the xArm6"):
        arm(sim, kin)
    assert P.MOTION_EN not in sim.calls


def test_recover_then_servo_works_with_a_controller_that_reports_only_at_its_rate(kin, xarm_sim):
    # A real controller reports at a fixed rate: the codes read back by recover() must win over the last report.
    sim = xarm_sim(report_on_change=False, report_hz=2.0)
    robot = arm(sim, kin)
    sim.raise_error(31)
    with pytest.raises(RobotError, match="C31"):
        for _ in range(100):
            robot.servo(np.array(HOME))
            time.sleep(0.01)
    robot.recover()
    robot.servo(np.array(HOME) + 0.01)  # before the next report
    assert sim.state == STATE_RUN and sim.error == 0
    robot.disconnect()


def test_a_second_connect_of_the_same_robot_starts_afresh(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin, report_timeout_s=0.3)
    robot.disconnect()
    sim.stall_reports()
    with pytest.raises(RobotError, match="sends no reports"):
        robot.connect()  # the earlier connection's reports do not count
    sim.stall_reports(False)


def test_a_refused_set_state_is_not_taken_for_a_recovery(kin, xarm_sim):
    sim = xarm_sim()
    robot = arm(sim, kin)
    robot.stop()
    with sim._lock:
        sim.enabled = False  # motion disabled behind the driver's back: set_state(0) is refused
        sim.faults.estop_pressed = True  # and motion_enable cannot turn it on
    with pytest.raises(RobotError, match=r"stayed stopped \(state 4\)"):
        robot.recover()
    sim.faults.estop_pressed = False
    robot.recover()
    robot.servo(np.array(HOME))
    robot.disconnect()


def test_manual_mode_refuses_servo_until_servo_mode_is_back(kin, xarm_sim):
    """--manual calibration: the arm in mode 2 for a person's hands, servo refused meanwhile, mode 1 after."""
    from calib.collect import visit_by_hand

    sim = xarm_sim()
    robot = arm(sim, kin)
    q = robot.read_state().q
    robot.manual_mode(True)
    assert wait_for(lambda: sim.mode == 2)
    with pytest.raises(RobotError, match="recover"):
        robot.servo(q)
    robot.manual_mode(False)
    assert sim.mode == 1
    robot.servo(q)
    # The hand-guided loop leaves servo mode on again whatever the person answers (here: done at once).
    samples, missed = visit_by_hand(robot, None, 5, None, None, ask=lambda prompt: "d")
    assert (samples, missed) == ([], 0) and sim.mode == 1
    robot.disconnect()
