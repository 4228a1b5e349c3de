"""`fame-deploy`: commands that touch a robot (argument parsing only)."""

from __future__ import annotations

import argparse
import logging
import sys

from deploy.doctor import DoctorConfig
from deploy.factory import ROBOTS
from fame.cliutil import guarded


def main(argv: list[str] | None = None) -> int:
    """`fame-deploy`'s entry point; returns the exit status."""
    ap = argparse.ArgumentParser(prog="fame-deploy", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("doctor", help="pre-flight check: connection, FK vs the robot's TCP, the servo loop's timing")
    d.add_argument("--robot", choices=ROBOTS, default="mock")
    d.add_argument("--ip", help="the xArm controller's address")
    d.add_argument("--seconds", type=float, default=DoctorConfig.seconds, help="how long to hold position in the loop")
    d.add_argument("--move", action="store_true", help="also move 2 cm up and back (keep the space above clear)")
    d.add_argument("--rate", type=float, help="servo rate in Hz (default: the robot's, 250 mock, 200 xarm)")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    return guarded("fame-deploy", lambda: _run(a), "interrupted (the robot was stopped)")


def _run(a: argparse.Namespace) -> int:
    if a.command == "doctor":
        from deploy.doctor import run_doctor
        from deploy.factory import make_robot

        report = run_doctor(make_robot(a.robot, a.ip, rate=a.rate), a.seconds, a.move)
        print(report.text())
        return 0 if report.ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
