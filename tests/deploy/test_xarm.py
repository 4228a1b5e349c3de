"""XArmRobot against a recording stand-in of the SDK's XArmAPI on a simulated clock: no network, no hardware."""

from __future__ import annotations

import itertools
import logging
import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deploy.kinematics import Kinematics
from deploy.model import HOME, TCP_OFFSET
from deploy.xarm import XArmConfig, XArmRobot
from fame.errors import ConfigError, RobotError
from fame.geometry import rpy_matrix

RADIAN_CALLS = {"set_servo_angle_j", "get_joint_states", "get_servo_angle", "get_position"}


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


class FakeClock:
    """Simulated monotonic time: it moves only when slept on or when a fake SDK call takes time."""

    realtime = False

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


@dataclass
class Call:
    name: str
    args: tuple
    kwargs: dict
    t: float


@dataclass
class FakeXArmAPI:
    """The XArmAPI methods the driver uses, with the SDK's signatures and return conventions (int code; getters
    (code, value)). Records every call; return codes, controller codes and call durations are settable."""

    port: str
    clock: FakeClock
    init_kwargs: dict = field(default_factory=dict)
    calls: list[Call] = field(default_factory=list)
    codes: dict[str, int] = field(default_factory=dict)  # method name -> return code
    durations: dict[str, float] = field(default_factory=dict)  # method name -> seconds it blocks
    errors_raised: dict[str, int] = field(default_factory=dict)  # method name -> controller error it causes
    error_code: int = 0
    warn_code: int = 0
    sticky_error: bool = False  # clean_error cannot clear it (an emergency stop still pressed)
    connected: bool = True
    version: str = "v2.5.5"
    tcp_offset: list = field(default_factory=lambda: [0.0, 0.0, 1000 * TCP_OFFSET, 0.0, 0.0, 0.0])
    q: list = field(default_factory=lambda: [*HOME, 0.0])
    dq: list = field(default_factory=lambda: [0.01 * i for i in range(7)])
    pose: list = field(default_factory=lambda: [360.0, 0.0, 230.0, math.pi, 0.0, 0.0])
    gripper_pos: float = 850.0

    def _rec(self, name: str, *args: Any, **kwargs: Any) -> int:
        self.calls.append(Call(name, args, kwargs, self.clock.now()))
        self.clock.t += self.durations.get(name, 0.0)
        self.error_code = self.errors_raised.get(name, self.error_code)
        return self.codes.get(name, 0)

    def names(self) -> list[str]:
        return [c.name for c in self.calls]

    def named(self, name: str) -> list[Call]:
        return [c for c in self.calls if c.name == name]

    # state and errors
    def get_err_warn_code(self, show=False, lang="en"):
        return self._rec("get_err_warn_code"), [self.error_code, self.warn_code]

    def clean_error(self):
        code = self._rec("clean_error")
        if not self.sticky_error:
            self.error_code = 0
        return code

    def clean_warn(self):
        code = self._rec("clean_warn")
        self.warn_code = 0
        return code

    def motion_enable(self, enable=True, servo_id=None):
        return self._rec("motion_enable", enable=enable, servo_id=servo_id)

    def set_mode(self, mode=0, detection_param=0):
        return self._rec("set_mode", mode)

    def set_state(self, state=0):
        return self._rec("set_state", state)

    def set_collision_sensitivity(self, value, wait=True):
        return self._rec("set_collision_sensitivity", value)

    def emergency_stop(self):
        self._rec("emergency_stop")

    def disconnect(self):
        self._rec("disconnect")
        self.connected = False

    def get_version(self):
        return self._rec("get_version"), self.version

    # motion and state
    def set_servo_angle_j(self, angles, speed=None, mvacc=None, mvtime=None, is_radian=None, **kwargs):
        code = self._rec("set_servo_angle_j", list(angles), is_radian=is_radian)
        if code in (0, 2):
            self.q = list(angles)
        return code

    def get_joint_states(self, is_radian=None, num=3):
        return self._rec("get_joint_states", is_radian=is_radian), [list(self.q), list(self.dq), [0.0] * 7]

    def get_position(self, is_radian=None):
        return self._rec("get_position", is_radian=is_radian), list(self.pose)

    # gripper
    def set_gripper_enable(self, enable, **kwargs):
        return self._rec("set_gripper_enable", enable)

    def set_gripper_mode(self, mode, **kwargs):
        return self._rec("set_gripper_mode", mode)

    def set_gripper_speed(self, speed, **kwargs):
        return self._rec("set_gripper_speed", speed)

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **kwargs):
        return self._rec("set_gripper_position", pos, wait=wait)

    def get_gripper_position(self, **kwargs):
        return self._rec("get_gripper_position"), self.gripper_pos


class Rig:
    """A robot wired to a fake SDK; `api` is the instance the robot created."""

    def __init__(self, kin, cfg: XArmConfig | None = None, **fake: Any) -> None:
        self.clock = FakeClock()
        self.fake = fake
        self.api: FakeXArmAPI | None = None
        self.robot = XArmRobot(
            cfg or XArmConfig(ip="192.0.2.1"), api_factory=self.factory, clock=self.clock, kinematics=kin
        )

    def factory(self, port: str, **kwargs: Any) -> FakeXArmAPI:
        self.api = FakeXArmAPI(port, self.clock, init_kwargs=kwargs, **self.fake)
        return self.api


def connected(kin, cfg: XArmConfig | None = None, **fake: Any) -> Rig:
    rig = Rig(kin, cfg, **fake)
    rig.robot.connect()
    return rig


def sent(api: FakeXArmAPI) -> list[np.ndarray]:
    return [np.asarray(c.args[0][:6]) for c in api.named("set_servo_angle_j")]


# ---------------------------------------------------------------------- config
def test_config_refuses_unsafe_values():
    with pytest.raises(ConfigError, match="disables the xArm's collision detection"):
        XArmConfig(ip="x", collision_sensitivity=0)
    for bad in (
        dict(collision_sensitivity=6),
        dict(servo_rate_hz=300),
        dict(servo_rate_hz=0),
        dict(max_tcp_step_m=0.02),
        dict(max_joint_step_rad=0.5),
        dict(ip=""),
    ):
        with pytest.raises(ConfigError):
            XArmConfig(**{"ip": "x", **bad})
    cfg = XArmConfig(ip="x")
    assert (cfg.servo_rate_hz, cfg.max_tcp_step_m, cfg.collision_sensitivity) == (200.0, 0.005, 3)
    assert cfg.tcp_offset_m == TCP_OFFSET


def test_missing_sdk_says_how_to_install(kin, monkeypatch):
    monkeypatch.setitem(sys.modules, "xarm", None)  # makes `import xarm.wrapper` raise ImportError
    monkeypatch.setitem(sys.modules, "xarm.wrapper", None)
    robot = XArmRobot(XArmConfig(ip="192.0.2.1"), kinematics=kin)
    with pytest.raises(RobotError, match=r"pip install 'fame-kit\[xarm\]'"):
        robot.connect()


def test_unreachable_arm_is_a_robot_error(kin):
    def refuse(port, **kwargs):
        raise OSError("connection refused")

    with pytest.raises(RobotError, match=r"192\.0\.2\.1.*connection refused"):
        XArmRobot(XArmConfig(ip="192.0.2.1"), api_factory=refuse, clock=FakeClock(), kinematics=kin).connect()
    with pytest.raises(RobotError, match="could not connect"):
        Rig(kin, connected=False).robot.connect()


# ---------------------------------------------------------------------- connect
def test_connect_sequence_and_units(kin):
    rig = connected(kin, XArmConfig(ip="192.0.2.1", collision_sensitivity=4))
    api = rig.api
    assert api.port == "192.0.2.1" and api.init_kwargs.get("is_radian") is True
    names = api.names()
    enable = names.index("motion_enable")
    servo_mode = next(i for i, c in enumerate(api.calls) if c.name == "set_mode" and c.args == (1,))
    go = next(i for i, c in enumerate(api.calls) if c.name == "set_state" and c.args == (0,) and i > servo_mode)
    assert enable < servo_mode < go
    assert api.calls[enable].kwargs["enable"] is True
    assert [c.args for c in api.named("set_collision_sensitivity")] == [(4,)]
    assert ("set_gripper_enable", (True,)) in [(c.name, c.args) for c in api.calls]
    assert ("set_gripper_mode", (0,)) in [(c.name, c.args) for c in api.calls]
    assert names.index("get_joint_states") > go  # the step-cap reference is read once in servo mode
    info = rig.robot.info()
    assert info["firmware"] == "v2.5.5" and info["units"] == "radians, metres" and info["ip"] == "192.0.2.1"
    assert info["tcp_offset_matches"] is True


def test_radians_everywhere(kin):
    rig = connected(kin)
    rig.robot.servo(np.array(HOME) + 0.001)
    rig.robot.read_state()
    used = {c.name for c in rig.api.calls} & RADIAN_CALLS
    assert {"set_servo_angle_j", "get_joint_states", "get_position"} <= used
    for c in rig.api.calls:
        if c.name in RADIAN_CALLS:
            assert c.kwargs.get("is_radian") is True, c


def test_connect_clears_old_errors_but_not_an_emergency_stop(kin):
    rig = connected(kin, error_code=31, warn_code=11)
    names = rig.api.names()
    assert names.index("clean_error") < names.index("motion_enable")
    assert names.index("clean_warn") < names.index("motion_enable")

    rig = Rig(kin, error_code=1, sticky_error=True)
    with pytest.raises(RobotError, match=r"C1 .*emergency stop button"):
        rig.robot.connect()
    assert "motion_enable" not in rig.api.names()
    assert rig.api.names()[-1] == "disconnect"  # a failed connect leaves no link open
    with pytest.raises(RobotError, match="not connected"):
        rig.robot.servo(np.array(HOME))


def test_tcp_offset_mismatch_is_flagged(kin, caplog):
    with caplog.at_level(logging.WARNING, logger="deploy.xarm"):
        rig = connected(kin, tcp_offset=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert rig.robot.info()["tcp_offset_matches"] is False
    assert "TCP offset" in caplog.text


# ---------------------------------------------------------------------- servo
def test_rate_cap_in_a_tight_loop(kin):
    for rate in (200.0, 250.0):
        rig = connected(kin, XArmConfig(ip="192.0.2.1", servo_rate_hz=rate))
        q = np.array(HOME)
        for i in range(100):
            rig.robot.servo(q + 1e-4 * i)  # no sleep between calls
        times = np.array([c.t for c in rig.api.named("set_servo_angle_j")])
        assert len(times) == 100  # waits, never drops
        assert np.min(np.diff(times)) >= 1.0 / rate - 1e-9
        assert rig.robot.interventions["rate_waits"] == 99


def test_no_wait_when_the_caller_keeps_the_rate(kin):
    rig = connected(kin)
    for i in range(20):
        rig.clock.t += 0.006
        t = rig.clock.t
        rig.robot.servo(np.array(HOME) + 1e-4 * i)
        assert rig.api.named("set_servo_angle_j")[-1].t == t
    assert rig.robot.interventions["rate_waits"] == 0


def test_step_cap_clips_along_the_joint_line(kin):
    cfg = XArmConfig(ip="192.0.2.1", max_tcp_step_m=0.005, max_joint_step_rad=0.03)
    rig = connected(kin, cfg)
    q0 = np.array(HOME)
    target = q0 + np.array([0.4, 0.3, -0.3, 0.0, 0.2, 0.0])  # tens of cm away
    for _ in range(200):
        rig.clock.t += 0.005
        rig.robot.servo(target)
    cmds = [q0, *sent(rig.api)]
    for a, b in itertools.pairwise(cmds):
        assert np.max(np.abs(b - a)) <= cfg.max_joint_step_rad + 1e-9
        assert np.linalg.norm(kin.fk(b)[0] - kin.fk(a)[0]) <= cfg.max_tcp_step_m + 1e-9
        u = (b - q0) / np.linalg.norm(b - q0)
        assert np.allclose(u, (target - q0) / np.linalg.norm(target - q0))  # on the line to the target
    assert np.allclose(cmds[-1], target)  # it gets there, at the cap
    clips = rig.robot.interventions["step_clips"]
    assert 10 < clips < 200
    rig.robot.servo(target + 0.001)  # a small step passes untouched
    assert np.allclose(sent(rig.api)[-1], target + 0.001)
    assert rig.robot.interventions["step_clips"] == clips


def test_joint_step_cap_holds_where_the_tcp_does_not_move(kin):
    rig = connected(kin, XArmConfig(ip="192.0.2.1", max_joint_step_rad=0.03))
    target = np.array(HOME) + np.array([0, 0, 0, 0, 0, 1.0])  # wrist roll: the TCP stays on the axis
    rig.robot.servo(target)
    (cmd,) = sent(rig.api)
    assert np.isclose(cmd[5] - HOME[5], 0.03)
    assert rig.robot.interventions["step_clips"] == 1


def test_bad_targets_rejected_before_any_sdk_call(kin):
    rig = connected(kin)
    n = len(rig.api.calls)
    q = np.array(HOME)
    for bad in (
        np.where(np.arange(6) == 2, np.nan, q),
        np.where(np.arange(6) == 0, np.inf, q),
        np.where(np.arange(6) == 1, 3.0, q),  # joint 2 tops out at 2.0944 rad
        q[:5],
    ):
        with pytest.raises(RobotError):
            rig.robot.servo(bad)
    assert len(rig.api.calls) == n


def test_error_codes_raise_with_their_meaning(kin):
    rig = connected(kin)
    rig.api.codes["set_servo_angle_j"] = 1  # "uncleared error": the controller raised C24 as the command arrived
    rig.api.errors_raised["set_servo_angle_j"] = 24
    with pytest.raises(RobotError, match=r"set_servo_angle_j failed: return code 1 .*C24 \(speed exceeds limit\)"):
        rig.robot.servo(np.array(HOME))

    rig = connected(kin)
    rig.api.error_code = 31  # already reported: refused before sending
    n = len(rig.api.named("set_servo_angle_j"))
    with pytest.raises(RobotError, match=r"C31 \(collision caused abnormal current\).*recover\(\)"):
        rig.robot.servo(np.array(HOME))
    assert len(rig.api.named("set_servo_angle_j")) == n
    rig.api.error_code = 77
    with pytest.raises(RobotError, match=r"C77 .*see the xArm user manual"):
        rig.robot.servo(np.array(HOME))


def test_a_warning_is_counted_not_fatal(kin):
    rig = connected(kin)
    rig.api.codes["set_servo_angle_j"] = 2
    rig.api.warn_code = 11
    rig.robot.servo(np.array(HOME))
    assert rig.robot.interventions["warnings"] == 1


def test_recover_sequence(kin):
    rig = connected(kin)
    rig.api.error_code = 22
    with pytest.raises(RobotError, match="self-collision"):
        rig.robot.servo(np.array(HOME))
    rig.api.q = [*(np.array(HOME) + 0.2), 0.0]  # it stopped elsewhere
    start = len(rig.api.calls)
    rig.robot.recover()
    seq = [(c.name, c.args) for c in rig.api.calls[start:] if c.name not in ("get_err_warn_code", "get_joint_states")]
    assert seq == [
        ("clean_error", ()),
        ("clean_warn", ()),
        ("motion_enable", ()),
        ("set_mode", (1,)),
        ("set_state", (0,)),
    ]
    rig.robot.servo(np.array(HOME) + 0.2)  # the reference is where it stopped: no clip
    assert rig.robot.interventions["step_clips"] == 0

    rig.api.error_code, rig.api.sticky_error = 1, True
    with pytest.raises(RobotError, match="still reports C1"):
        rig.robot.recover()


def test_slow_calls_are_counted_and_logged(kin, caplog):
    rig = connected(kin)
    rig.api.durations["set_servo_angle_j"] = 0.19
    with caplog.at_level(logging.WARNING, logger="deploy.xarm"):
        for i in range(3):
            rig.robot.servo(np.array(HOME) + 1e-4 * i)
    assert rig.robot.interventions["slow_calls"] == 3
    assert caplog.text.count("blocked 190 ms") == 1  # rate-limited, not every cycle


# ---------------------------------------------------------------------- stop and shutdown
def test_stop_latches_until_recover(kin):
    rig = connected(kin)
    rig.robot.stop()
    assert rig.api.calls[-1].name == "set_state" and rig.api.calls[-1].args == (4,)
    with pytest.raises(RobotError, match="recover"):
        rig.robot.servo(np.array(HOME))
    assert not rig.api.named("set_servo_angle_j")
    rig.robot.recover()
    rig.robot.servo(np.array(HOME))
    assert len(rig.api.named("set_servo_angle_j")) == 1


def test_emergency_stop_latches(kin):
    rig = connected(kin)
    rig.robot.emergency_stop()
    assert rig.api.names()[-1] == "emergency_stop"
    with pytest.raises(RobotError, match="recover"):
        rig.robot.servo(np.array(HOME))


def _shutdown_tail(api: FakeXArmAPI) -> list[tuple[str, tuple]]:
    return [(c.name, c.args) for c in api.calls[-3:]]


def test_clean_shutdown_on_exit(kin):
    rig = Rig(kin)
    with rig.robot as robot:
        robot.servo(np.array(HOME))
    assert _shutdown_tail(rig.api) == [("set_state", (4,)), ("set_mode", (0,)), ("disconnect", ())]


def test_clean_shutdown_when_the_body_raises(kin):
    rig = Rig(kin)
    with pytest.raises(ValueError), rig.robot:
        raise ValueError("policy crashed")
    assert _shutdown_tail(rig.api) == [("set_state", (4,)), ("set_mode", (0,)), ("disconnect", ())]
    assert rig.api.names().count("set_state") == 2  # set_state(0) at connect, set_state(4) once at exit


def test_disconnect_alone_still_stops_first(kin):
    rig = connected(kin)
    rig.robot.disconnect()
    assert _shutdown_tail(rig.api) == [("set_state", (4,)), ("set_mode", (0,)), ("disconnect", ())]


# ---------------------------------------------------------------------- gripper and state
def test_gripper_metres_to_sdk_units(kin):
    rig = connected(kin)
    for opening in (0.04, 0.085, 0.2, -0.01, 0.0123):
        rig.robot.set_gripper(opening)
    calls = rig.api.named("set_gripper_position")
    assert [c.args[0] for c in calls] == [400, 850, 0, 123]  # 0.2 clips to 850, unchanged, so not sent again
    assert all(c.kwargs["wait"] is False for c in calls)
    with pytest.raises(RobotError, match="not finite"):
        rig.robot.set_gripper(math.nan)


def test_read_state_units(kin):
    rig = connected(kin, gripper_pos=425.0, pose=[300.0, -50.0, 200.0, 0.1, 0.2, 0.3])
    s = rig.robot.read_state()
    assert np.allclose(s.q, HOME) and np.allclose(s.dq, [0.0, 0.01, 0.02, 0.03, 0.04, 0.05])
    assert math.isclose(s.gripper, 0.0425)
    assert np.allclose(s.tcp_position, [0.3, -0.05, 0.2])
    assert np.allclose(s.tcp_rotation, Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_matrix())  # extrinsic x-y-z
    assert s.stamp == rig.clock.t


def test_rpy_matches_the_kit_fk_convention(kin):
    # The kit's home pose points the TCP straight down: roll pi about the base x axis.
    assert np.allclose(rpy_matrix(math.pi, 0.0, 0.0), np.diag([1.0, -1.0, -1.0]))
    assert np.allclose(rpy_matrix(0.0, 0.0, math.pi / 2) @ [1, 0, 0], [0, 1, 0])


def test_the_control_loop_runs_at_the_robots_servo_rate(kin):
    from deploy.loop import ControlLoop

    rig = connected(kin, XArmConfig(ip="192.0.2.1", servo_rate_hz=150.0))
    loop = ControlLoop(rig.robot, kin=kin)
    assert loop.rate == 150.0 and loop.dt == pytest.approx(1 / 150)


def test_the_factory_checks_the_address_before_the_sdk_sees_it():
    from deploy.factory import make_robot

    for bad in ("/dev/ttyUSB0", "192.168.1", "arm.local", ""):
        with pytest.raises(ConfigError, match=r"IPv4|needs --ip"):
            make_robot("xarm", bad)
    assert make_robot("xarm", "192.168.1.208").cfg.ip == "192.168.1.208"  # built, not connected
    assert make_robot("mock", rate=100.0).servo_rate_hz == 100.0
    with pytest.raises(ConfigError, match="unknown robot"):
        make_robot("ur5")
