"""The robot a command line names (--robot mock|xarm, --ip, --rate), built in one place for every CLI."""

from __future__ import annotations

from deploy.robot import Robot
from fame.errors import ConfigError

ROBOTS = ("mock", "xarm")


def make_robot(kind: str, ip: str | None = None, realtime: bool = True, rate: float | None = None) -> Robot:
    """A Robot: the MuJoCo mock (on the wall clock, or simulated time when not `realtime`) or an xArm6 at `ip`.

    `rate` (Hz) is the servo rate the robot is driven at, and so the control loop's (default: the robot's own).
    """
    if kind == "mock":
        from deploy.robot import MockConfig, MockRobot
        from deploy.scene import load_scene

        cfg = MockConfig(realtime=realtime) if rate is None else MockConfig(realtime=realtime, servo_rate_hz=rate)
        return MockRobot(cfg, model=load_scene())
    if kind == "xarm":
        if not ip:
            raise ConfigError("--robot xarm needs --ip ADDRESS (the controller's address, e.g. 192.168.1.208)")
        from deploy.xarm import XArmConfig, XArmRobot

        return XArmRobot(XArmConfig(ip=ip) if rate is None else XArmConfig(ip=ip, servo_rate_hz=rate))  # checks ip
    raise ConfigError(f"unknown robot {kind!r}: use {' or '.join(ROBOTS)}")
