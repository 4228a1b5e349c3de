"""`fame-deploy doctor`: a pre-flight check of a robot, its kinematics and the servo loop, with a fix per problem."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from deploy.kinematics import Kinematics
from deploy.loop import ControlLoop, LoopConfig, format_timings
from deploy.robot import Robot, RobotState
from fame.errors import FameError
from fame.geometry import rotation_angle


@dataclass(frozen=True)
class DoctorConfig:
    """What the doctor does: how long it holds position in the servo loop, and whether it moves 2 cm up and back."""

    seconds: float = 3.0
    move: bool = False


@dataclass
class Check:
    """One check's verdict, what it saw, and how to fix it when it failed."""

    name: str
    ok: bool
    detail: str
    fix: str = ""


@dataclass
class DoctorReport:
    """Every check with its verdict, the robot's self-description and the loop's timing table."""

    info: dict[str, Any] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)
    timings: dict[str, dict[str, float]] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether every check passed."""
        return all(c.ok for c in self.checks)

    def text(self) -> str:
        """The report as the terminal shows it."""
        lines = ["robot:"] + [f"  {k}: {v}" for k, v in self.info.items()] + ["", "checks:"]
        for c in self.checks:
            lines.append(f"  [{'ok' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
            if not c.ok and c.fix:
                lines.append(f"         fix: {c.fix}")
        if self.timings:
            lines += ["", f"servo loop at {self.stats.get('rate_hz', 0):.0f} Hz:", format_timings(self.timings)]
            lines.append(f"overruns: {self.stats.get('overruns', 0)}; interventions: {self.stats.get('interventions')}")
        lines += ["", "all checks passed" if self.ok else "some checks FAILED: fix them before running a policy"]
        return "\n".join(lines)


def _settle(loop: ControlLoop, longest: float = 2.0, after: float = 0.3) -> None:
    """Wait until the commanded trajectory is at rest, then `after` s for the arm to follow (at most `longest`)."""
    end = loop.clock.now() + longest
    loop.wait(0.1)  # the servo thread takes the new goal at its next cycle: at rest until then
    while not loop.at_rest and loop.clock.now() < end - after:
        loop.wait(0.05)
    loop.wait(max(0.0, min(after, end - loop.clock.now())))


def _fk_check(kin: Kinematics, state: RobotState, pos_tol: float, rot_tol: float) -> Check:
    p, r = kin.fk(state.q)
    dp = float(np.linalg.norm(p - state.tcp_position))
    dr = rotation_angle(r, state.tcp_rotation)
    return Check(
        "FK vs robot TCP",
        dp <= pos_tol and dr <= rot_tol,
        f"{1000 * dp:.4f} mm, {math.degrees(dr):.4f} deg (tolerance {1000 * pos_tol:.3g} mm, "
        f"{math.degrees(rot_tol):.3g} deg)",
        "the controller's TCP offset must equal deploy.model.TCP_OFFSET (`fame-deploy doctor --set-tcp-offset`, or "
        "UFACTORY Studio's TCP setting), and the model must be the xArm6 (not xArm5/7/Lite6)",
    )


def run_doctor(
    robot: Robot,
    seconds: float = DoctorConfig.seconds,
    move: bool = DoctorConfig.move,
    loop_cfg: LoopConfig | None = None,
    fk_tolerance: tuple[float, float] | None = None,
    set_tcp_offset: Callable[[str], bool] | None = None,
) -> DoctorReport:
    """Connects, compares pinocchio's FK with the robot's own TCP pose, holds position in the servo loop for `seconds`
    (and with `move`, goes 2 cm up and back), and reports what it found. Never raises for a failed check.

    `set_tcp_offset`: when the FK check fails and the robot can set its controller's TCP offset to the kit's, the
    question is put to this function and, on True, the offset is set and the check repeated."""
    report = DoctorReport()
    kin = Kinematics()
    # The mock is the model itself; a real arm carries its own factory calibration and TCP offset setting.
    pos_tol, rot_tol = fk_tolerance or ((1e-6, 1e-6) if robot.name == "mock" else (0.003, math.radians(1.0)))
    try:
        robot.connect()
    except FameError as e:
        missing = "not installed" in str(e)
        fix = "install the driver (the message says how)" if missing else "check the IP, the cable and the controller"
        report.checks.append(Check("connect", False, str(e), fix))
        return report
    try:
        report.info = robot.info()
        report.checks.append(Check("connect", True, f"{robot.name} answered"))
        state = robot.read_state()
        finite = bool(np.all(np.isfinite(state.q)) and np.all(np.isfinite(state.tcp_position)))
        report.checks.append(
            Check("state", finite, f"q = {np.round(state.q, 3).tolist()} rad, gripper {1000 * state.gripper:.1f} mm")
        )
        inside = kin.within_limits(state.q)
        report.checks.append(
            Check("joint limits", inside, "inside" if inside else "outside the URDF limits", "move the arm into range")
        )
        fk = _fk_check(kin, state, pos_tol, rot_tol)
        settable = callable(getattr(robot, "set_tcp_offset", None))
        if not fk.ok and settable and set_tcp_offset is not None:
            have, want = report.info.get("tcp_offset_mm_rad"), report.info.get("expected_tcp_offset_mm_rad")
            if set_tcp_offset(f"the controller's TCP offset is {have} (mm, rad); set it to the kit's {want}?"):
                robot.set_tcp_offset()
                report.info = robot.info()
                fk = _fk_check(kin, robot.read_state(), pos_tol, rot_tol)
                fk.detail += " (after setting the controller's TCP offset)"
        report.checks.append(fk)
        robot.recover()  # a stopped or errored robot cannot servo
        with ControlLoop(robot, loop_cfg, kin) as loop:
            start = robot.read_state()
            loop.wait(seconds)
            drift = float(np.linalg.norm(robot.read_state().tcp_position - start.tcp_position))
            report.checks.append(
                Check(
                    "hold",
                    drift < 0.001,
                    f"TCP drifted {1000 * drift:.3f} mm in {seconds:.1f} s",
                    "the arm moves while commanded to hold: check the payload setting and the brakes",
                )
            )
            up = start.tcp_position + np.array([0.0, 0.0, 0.02])
            if move and (np.any(up < loop.safety.lo) or np.any(up > loop.safety.hi)):
                report.checks.append(
                    Check(
                        "move",
                        False,
                        "2 cm up would leave the workspace box, so the arm did not move",
                        "move the arm lower, or widen SafetyConfig's box",
                    )
                )
            elif move:
                loop.move_to(up)
                _settle(loop)
                err_up = float(np.linalg.norm(robot.read_state().tcp_position - up))
                loop.move_to(start.tcp_position)
                _settle(loop)
                err_back = float(np.linalg.norm(robot.read_state().tcp_position - start.tcp_position))
                report.checks.append(
                    Check(
                        "move",
                        max(err_up, err_back) < 0.002,
                        f"2 cm up and back: tracking error {1000 * err_up:.2f} mm, {1000 * err_back:.2f} mm",
                        "the arm does not follow servo commands: check the mode/state and error codes above",
                    )
                )
            report.stats = loop.stats()
            report.timings = report.stats["timings_ms"]
        period = report.timings.get("period", {})
        nominal = 1000.0 / report.stats["rate_hz"]
        late = report.stats["overruns"]
        report.checks.append(
            Check(
                "loop timing",
                late <= max(1, report.stats["cycles"] // 100),
                f"period p50 {period.get('p50', 0):.3f} ms, p99 {period.get('p99', 0):.3f} ms, max "
                f"{period.get('max', 0):.3f} ms (nominal {nominal:.3f}); {late} overruns",
                "run nothing else heavy on this computer, use a wired link, or lower the servo rate (--rate)",
            )
        )
    except FameError as e:
        report.checks.append(Check("servo loop", False, str(e), "read the error above; `fame-deploy doctor` again"))
    finally:
        try:
            robot.stop()
        finally:
            robot.disconnect()
    return report
