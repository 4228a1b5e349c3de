"""`fame-deploy`: commands that touch a robot (argument parsing only)."""

from __future__ import annotations

import argparse
import logging
import sys

from fame.cliutil import guarded
from fame.errors import FameError


def make_robot(kind: str, ip: str | None = None, realtime: bool = True, rate: float | None = None):
    """A Robot from the command line's --robot/--ip (and --rate, which the xArm driver paces itself to)."""
    if kind == "mock":
        from deploy.robot import MockConfig, MockRobot
        from deploy.scene import load_scene

        return MockRobot(MockConfig(realtime=realtime), model=load_scene())
    if kind == "xarm":
        if not ip:
            raise FameError("--robot xarm needs --ip ADDRESS (the controller's address, e.g. 192.168.1.208)")
        from deploy.xarm import XArmConfig, XArmRobot

        return XArmRobot(XArmConfig(ip=ip) if rate is None else XArmConfig(ip=ip, servo_rate_hz=rate))
    raise FameError(f"unknown robot {kind!r}: use mock or xarm")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fame-deploy", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("doctor", help="pre-flight check: connection, FK vs the robot's TCP, the servo loop's timing")
    d.add_argument("--robot", choices=["mock", "xarm"], default="mock")
    d.add_argument("--ip", help="the xArm controller's address")
    d.add_argument("--seconds", type=float, default=3.0, help="how long to hold position in the servo loop")
    d.add_argument("--move", action="store_true", help="also move 2 cm up and back (keep the space above clear)")
    d.add_argument("--rate", type=float, help="servo rate in Hz (default 250 mock, 200 xarm)")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    return guarded("fame-deploy", lambda: _run(a), "interrupted (the robot was stopped)")


def _run(a: argparse.Namespace) -> int:
    if a.command == "doctor":
        from deploy.doctor import run_doctor
        from deploy.loop import LoopConfig

        robot = make_robot(a.robot, a.ip, rate=a.rate)
        report = run_doctor(robot, a.seconds, a.move, LoopConfig(rate_hz=a.rate))
        print(report.text())
        return 0 if report.ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
