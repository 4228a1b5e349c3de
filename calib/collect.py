"""Visiting calibration poses through the kit's control loop: move, wait until still, capture, find the board."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calib.board import BoardDetector, board_pose
from calib.handeye import Sample, transform
from calib.intrinsics import Intrinsics
from calib.poses import Pose
from deploy.camera import Camera
from deploy.kinematics import Kinematics
from deploy.loop import ControlLoop, LoopConfig
from deploy.robot import Robot
from fame.errors import CalibrationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SettleConfig:
    """When the arm counts as still before a capture."""

    move_timeout_s: float = 20.0  # a move that has not come to rest by then is an error
    still_speed: float = 0.005  # rad/s: every joint slower than this ...
    still_for_s: float = 0.3  # ... for this long (a real arm rings briefly after a stop)
    min_corners: int = 8


def wait_still(robot: Robot, loop: ControlLoop | None, cfg: SettleConfig) -> float:
    """Wait until the measured joints are still (and, with a loop, its commanded motion has ended; without one, a
    person has let go of the arm); returns the clock's time then."""
    clock = robot.clock
    deadline = clock.now() + cfg.move_timeout_s
    still_since = None
    while clock.now() < deadline:
        if loop is not None:
            loop.wait(0.02)
        else:
            clock.sleep_until(clock.now() + 0.02)
        if (loop is None or loop.at_rest) and np.max(np.abs(robot.read_state().dq)) < cfg.still_speed:
            still_since = clock.now() if still_since is None else still_since
            if clock.now() - still_since >= cfg.still_for_s:
                return clock.now()
        else:
            still_since = None
    if loop is None:
        raise CalibrationError(
            f"the arm did not keep still for {cfg.still_for_s:g} s within {cfg.move_timeout_s:g} s: let go of it"
        )
    raise CalibrationError(f"the arm did not come to rest within {cfg.move_timeout_s:g} s of a calibration move")


def capture_after(camera: Camera, since: float) -> np.ndarray:
    """A frame captured after time `since` (older frames, taken while the arm still moved, are dropped)."""
    for _ in range(10):
        frame = camera.read()
        if frame.stamp >= since:
            return frame.image
    raise CalibrationError("the camera's frames are stamped before the arm stopped: its clock is not the robot's")


def capture_sample(
    robot: Robot, camera: Camera, since: float, detector: BoardDetector, intr: Intrinsics, settle: SettleConfig
) -> tuple[np.ndarray, Sample | None, str]:
    """A frame taken after `since`, the TCP pose then and the board's pose in the frame: (image, sample or None when
    the board was not found, what to tell the person)."""
    image = capture_after(camera, since)
    state = robot.read_state()
    det = detector.detect(image)
    if det is None or len(det) < settle.min_corners:
        return image, None, f"board not found ({0 if det is None else len(det)} corners)"
    cam_board, rms = board_pose(det, intr.camera_matrix, intr.dist)
    sample = Sample(transform(state.tcp_rotation, state.tcp_position), cam_board, det, state.q.copy(), rms)
    return image, sample, f"{len(det)} corners, board pose rms {rms:.2f} px"


def waypoints(q_from: np.ndarray, pose: Pose, max_step: float, kin: Kinematics) -> list[tuple[np.ndarray, np.ndarray]]:
    """TCP poses (position, rotation) from joints q_from to `pose`, the joints interpolated so that no two consecutive
    IK targets are more than `max_step` rad apart (the loop's safety refuses larger jumps), ending at the pose."""
    n = int(np.ceil(np.max(np.abs(pose.q - q_from)) / max_step))
    out = [kin.fk(q_from + (pose.q - q_from) * k / n) for k in range(1, n)]
    return [*out, (pose.position, pose.rotation)]


def _new_interventions(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    return {k: n - before.get(k, 0) for k, n in after.items() if n > before.get(k, 0)}


def visit(
    robot: Robot,
    camera: Camera,
    poses: list[Pose],
    detector: BoardDetector,
    intr: Intrinsics,
    loop_cfg: LoopConfig | None = None,
    settle: SettleConfig | None = None,
    on_view: Callable[[int, np.ndarray, Sample | None, str], None] | None = None,
) -> tuple[list[Sample], int]:
    """Visit the poses in order through a ControlLoop (the robot must be connected); returns the views where the
    board was found and how many poses it was not. The first safety intervention stops the arm and raises."""
    settle = settle or SettleConfig()
    samples: list[Sample] = []
    missed = 0
    kin = Kinematics()
    robot.recover()  # a loop that ended before stopped the arm
    with ControlLoop(robot, loop_cfg, kin) as loop:
        for i, pose in enumerate(poses):
            before = loop.interventions
            for position, rotation in waypoints(loop.commanded_q, pose, 0.5 * loop.cfg.safety.max_joint_jump, kin):
                loop.move_to(position, rotation)
                since = wait_still(robot, loop, settle)
            new = _new_interventions(before, loop.interventions)
            if new:
                kinds = ", ".join(f"{k} x{n}" for k, n in new.items())
                raise CalibrationError(
                    f"the safety layer intervened ({kinds}) on the way to pose {i + 1}: the arm was stopped and "
                    "nothing was written; move the start pose away from the box's walls and the joint limits"
                )
            image, sample, message = capture_sample(robot, camera, since, detector, intr, settle)
            if sample is None:
                missed += 1
            else:
                samples.append(sample)
            if on_view:
                on_view(i, image, sample, message)
    return samples, missed


def visit_by_hand(
    robot: Robot,
    camera: Camera,
    views: int,
    detector: BoardDetector,
    intr: Intrinsics,
    ask: Callable[[str], str],
    settle: SettleConfig | None = None,
    on_view: Callable[[int, np.ndarray, Sample | None, str], None] | None = None,
) -> tuple[list[Sample], int]:
    """`--manual`: the arm in its manual (teach) mode, a person moves it and answers `ask` at each pose (Enter:
    capture, d: done); up to `views` views. The arm goes back to servo mode whatever happens."""
    settle = settle or SettleConfig()
    manual = getattr(robot, "manual_mode", None)
    if manual is None:
        raise CalibrationError(f"--manual needs an arm a person can move by hand (an xArm); {robot.name} cannot")
    samples: list[Sample] = []
    missed = 0
    manual(True)
    try:
        for i in range(views):
            answer = ask(f"view {i + 1}/{views}: move the arm so the camera sees the board, let go, press Enter "
                         "(d + Enter: done) ").strip().lower()  # fmt: skip
            if answer in ("d", "done", "q"):
                break
            since = wait_still(robot, None, settle)
            image, sample, message = capture_sample(robot, camera, since, detector, intr, settle)
            if sample is None:
                missed += 1
                message += ": try again"
            else:
                samples.append(sample)
            if on_view:
                on_view(i, image, sample, message)
    finally:
        manual(False)
    return samples, missed
