"""The calibrations as procedures on a connected robot and an open camera: hand-eye, and the drift check."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calib.board import BoardDetector, BoardSpec, draw_detection
from calib.calibration import Calibration, camera_in_base
from calib.collect import SettleConfig, visit, visit_by_hand
from calib.handeye import (
    Sample,
    chain_reprojection,
    check_mount,
    difference,
    inv,
    predicted_cam_board,
    solve_all,
    transform,
)
from calib.intrinsics import Intrinsics
from calib.poses import Pose, PoseSetConfig, generate_poses
from deploy.camera import Camera
from deploy.kinematics import Kinematics
from deploy.loop import LoopConfig
from deploy.robot import MockRobot, Robot
from fame.errors import CalibrationError

log = logging.getLogger(__name__)
OnView = Callable[[int, np.ndarray, Sample | None, str], None]


@dataclass(frozen=True)
class HandEyeConfig:
    """A hand-eye calibration: the mount, the poses, when the arm is still, the loop, the worst acceptable result."""

    mount: str = "eye-to-hand"
    poses: PoseSetConfig = field(default_factory=PoseSetConfig)
    settle: SettleConfig = field(default_factory=SettleConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    max_reprojection_px: float = 2.0  # the best method's chain reprojection above this: refuse


def camera_intrinsics(camera: Camera, given: Intrinsics | None) -> Intrinsics:
    """The intrinsics to find the board with: the given calibration (scaled to the camera's size), else the camera's
    own (a RealSense's factory values, the mock's renderer); CalibrationError for a camera without any."""
    if given is not None:
        return given.scaled(camera.width, camera.height)
    own = camera.info().get("intrinsics")
    if not own:
        raise CalibrationError(
            f"camera {camera.name} reports no intrinsics: run `fame-calib intrinsics` first and pass --intrinsics"
        )
    return Intrinsics.from_dict({**own, "source": f"{camera.name} (its own)"})


def mock_start(robot: MockRobot, camera: str, mount: str) -> tuple[np.ndarray, np.ndarray]:
    """A start pose on the mock from which the camera sees the board: eye-to-hand, the gripper's board turned towards
    the fixed camera; eye-in-hand, the wrist camera looking down at the table's board."""
    from calib.mock import EYE_IN_HAND_START, EYE_TO_HAND_START
    from calib.mock import true_camera_to_base as truth

    if mount == "eye-in-hand":
        return EYE_IN_HAND_START.copy(), np.diag([1.0, -1.0, -1.0])  # tool straight down
    to_camera = truth(robot, camera)[:3, 3] - EYE_TO_HAND_START
    x = to_camera / np.linalg.norm(to_camera)  # the board's face looks along the tool's x: at the camera
    down = np.array([0.0, 0.0, -1.0])
    z = down - (down @ x) * x  # the tool as near straight down as that allows
    z /= np.linalg.norm(z)
    rot = np.column_stack([x, np.cross(z, x), z])
    return EYE_TO_HAND_START.copy(), rot


def handeye(
    robot: Robot,
    camera: Camera,
    intr: Intrinsics,
    board: BoardSpec,
    cfg: HandEyeConfig,
    start: tuple[np.ndarray, np.ndarray] | None = None,
    on_view: OnView | None = None,
    ask: Callable[[str], str] | None = None,
) -> Calibration:
    """Visit generated poses around `start` (default: where the arm is), solve with every method, keep the best;
    with `ask` (--manual) a person moves the arm in its manual mode instead and answers `ask` at each pose.

    The robot must be connected and the camera open. Raises CalibrationError (nothing is returned) with too few
    reachable poses, too few views of the board, or a best result above cfg.max_reprojection_px."""
    check_mount(cfg.mount)
    detector = BoardDetector(board)
    refused: dict[str, int] = {}
    if ask is not None:
        samples, missed = visit_by_hand(robot, camera, cfg.poses.views, detector, intr, ask, cfg.settle, on_view)
        tried = len(samples) + missed
    else:
        kin = Kinematics()
        state = robot.read_state()
        p0, r0 = start if start is not None else (state.tcp_position, state.tcp_rotation)
        first = kin.ik(p0, r0, state.q)
        if not first.success:
            raise CalibrationError(f"the start pose {np.round(p0, 3).tolist()} m is out of reach: {first.message}")
        poses, refused = generate_poses(p0, r0, first.q, cfg.poses, cfg.loop.safety, kin)
        poses = [Pose(np.asarray(p0, float), np.asarray(r0, float), first.q), *poses]
        log.info("%d poses (refused: %s)", len(poses), refused)
        samples, missed = visit(robot, camera, poses, detector, intr, cfg.loop, cfg.settle, on_view)
        tried = len(poses)
    if not samples:
        raise CalibrationError(
            f"the board was not found in any of the {tried} views: check that the camera sees the board at the "
            "start pose, that --board is the board printed, and the lighting (no glare on the board)"
        )
    if len(samples) < cfg.poses.min_views:
        raise CalibrationError(
            f"the board was found in {len(samples)} of {tried} views; {cfg.poses.min_views} are needed: start "
            "where the board is nearer the middle of the image, or narrow --rotation"
        )
    solutions = solve_all(cfg.mount, samples, intr)
    best = solutions[0]
    if best.reprojection_px > cfg.max_reprojection_px:
        raise CalibrationError(
            f"the best hand-eye solution ({best.method}) reprojects the board with {best.reprojection_px:.2f} px RMS, "
            f"above {cfg.max_reprojection_px:g} px: the board may slip on its mount, or the intrinsics are wrong"
        )
    return Calibration(
        mount=cfg.mount,
        intrinsics=intr,
        board=board,
        camera_pose=best.x,
        board_pose=best.y,
        method=best.method,
        residuals={
            **{k: v for k, v in best.row().items() if k != "camera_pose"},
            "views": len(samples),
            "missed": missed,
            "refused": refused,
        },
        methods=[s.row() for s in solutions],
        poses=[[float(v) for v in s.q] for s in samples],
        camera={k: v for k, v in camera.info().items() if k != "intrinsics"},
        robot=robot.info(),
    )


def format_methods(cal: Calibration) -> str:
    """The methods side by side, best first."""
    rows = [f"{'method':<24} {'reprojection px':>16} {'spread mm':>10} {'spread deg':>11}"]
    for m in cal.methods:
        mark = "  <- kept" if m["method"] == cal.method else ""
        rows.append(
            f"{m['method']:<24} {m['reprojection_px']:>16.3f} {m['spread_mm']:>10.2f} {m['spread_deg']:>11.3f}{mark}"
        )
    return "\n".join(rows)


# ---------------------------------------------------------------------------------------------------- check
@dataclass(frozen=True)
class CheckConfig:
    """How many of the calibration's poses the check revisits and when a camera counts as moved."""

    poses: int = 5
    warn_mm: float = 5.0
    warn_deg: float = 0.5
    settle: SettleConfig = field(default_factory=SettleConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)


@dataclass
class CheckResult:
    """What the check found: the camera's move since calibration, the board against its prediction, the overlay."""

    displacement_mm: float
    rotation_deg: float
    board_error_mm: float
    board_error_deg: float
    reprojection_px: float
    views: int
    moved: bool
    camera_now: np.ndarray
    overlay: Path | None = None

    def message(self) -> str:
        """The verdict in one sentence."""
        what = "camera moved" if self.moved else "camera is where it was"
        return (
            f"the {what}: {self.displacement_mm:.1f} mm / {self.rotation_deg:.2f} deg since calibration "
            f"(board against its prediction: {self.board_error_mm:.1f} mm / {self.board_error_deg:.2f} deg, "
            f"{self.reprojection_px:.1f} px RMS; {self.views} views)"
            + ("; recalibrate (`fame-calib handeye`) or put the camera back" if self.moved else "")
        )

    def to_dict(self) -> dict[str, Any]:
        """The JSON form."""
        return {
            "displacement_mm": self.displacement_mm,
            "rotation_deg": self.rotation_deg,
            "board_error_mm": self.board_error_mm,
            "board_error_deg": self.board_error_deg,
            "reprojection_px": self.reprojection_px,
            "views": self.views,
            "moved": self.moved,
            "camera_now": np.round(self.camera_now, 9).tolist(),
            "overlay": str(self.overlay) if self.overlay else None,
        }


def check(
    robot: Robot,
    camera: Camera,
    cal: Calibration,
    cfg: CheckConfig | None = None,
    overlay: str | Path | None = None,
    on_view: OnView | None = None,
) -> CheckResult:
    """Revisit a few of the calibration's poses, compare the board seen with the board predicted, and measure where
    the camera is now (its displacement since calibration). Writes the overlay picture when `overlay` is a path."""
    cfg = cfg or CheckConfig()
    if not cal.poses:
        raise CalibrationError("the calibration lists no poses to revisit: make it again with `fame-calib handeye`")
    kin = Kinematics()
    picks = np.linspace(0, len(cal.poses) - 1, min(cfg.poses, len(cal.poses))).round().astype(int)
    poses = []
    for i in picks:
        q = np.asarray(cal.poses[i], float)
        p, r = kin.fk(q)
        poses.append(Pose(p, r, q))
    intr = cal.intrinsics.scaled(camera.width, camera.height)
    last: list[np.ndarray] = []

    def keep_last(i: int, image: np.ndarray, s: Sample | None, msg: str) -> None:
        last[:] = [image]
        if on_view:
            on_view(i, image, s, msg)

    samples, _ = visit(robot, camera, poses, BoardDetector(cal.board), intr, cfg.loop, cfg.settle, keep_last)
    if not samples:
        raise CalibrationError(
            "the board was not found at any of the calibration's poses: is it still on its mount, and the camera "
            "pointed at the workspace? (a camera moved far gives this too: recalibrate)"
        )
    now = camera_from_views(cal, samples, intr)
    moved_mm, moved_deg = difference(cal.camera_pose, now)
    errs = [difference(predicted_cam_board(cal.mount, cal.camera_pose, cal.board_pose, s.base_tcp), s.cam_board)
            for s in samples]  # fmt: skip
    rms, _ = chain_reprojection(cal.mount, cal.camera_pose, cal.board_pose, samples, intr)
    moved = moved_mm > cfg.warn_mm or moved_deg > cfg.warn_deg
    result = CheckResult(moved_mm, moved_deg, float(np.mean([e[0] for e in errs])),
                         float(np.mean([e[1] for e in errs])), rms, len(samples), moved, now)  # fmt: skip
    if overlay is not None and last:
        result.overlay = write_overlay(overlay, last[0], cal, intr, samples[-1])
    return result


def camera_from_views(cal: Calibration, samples: list[Sample], intr: Intrinsics) -> np.ndarray:
    """Where the camera is now (T_base_cam, or T_tcp_cam eye-in-hand): one PnP over the corners of every view, each
    placed through the robot's pose and the calibrated board mount into the frame the camera is fixed in. Points
    spread through the workspace pin the camera down far better than one view of a small board (whose pose is
    uncertain by ~0.1 deg, i.e. millimetres at the camera's distance)."""
    points, pixels = [], []
    for s in samples:
        # The board's corners in the frame the camera is fixed in: the base (eye-to-hand) or the TCP (eye-in-hand).
        frame_board = s.base_tcp @ cal.board_pose if cal.mount == "eye-to-hand" else inv(s.base_tcp) @ cal.board_pose
        obj = s.detection.object_points
        points.append(obj @ frame_board[:3, :3].T + frame_board[:3, 3])
        pixels.append(s.detection.image_points)
    guess = inv(cal.camera_pose)
    rvec, tvec = cv2.Rodrigues(guess[:3, :3])[0], guess[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec = cv2.solvePnP(np.concatenate(points), np.concatenate(pixels), intr.camera_matrix, intr.dist,
                                  rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)  # fmt: skip
    if not ok:
        raise CalibrationError("no camera pose fits the board's corners in these views")
    return inv(transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3)))


def draw_axes(image: np.ndarray, intr: Intrinsics, cam_frame: np.ndarray, length: float, label: str) -> None:
    """Draw a frame's axes (x red, y green, z blue) given its pose in the camera (4, 4), with a label, in place;
    nothing for a frame behind the camera."""
    ends = np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]], float)
    in_cam = ends @ cam_frame[:3, :3].T + cam_frame[:3, 3]
    if np.any(in_cam[:, 2] <= 0.01):
        return
    rvec = cv2.Rodrigues(cam_frame[:3, :3])[0]
    px, _ = cv2.projectPoints(ends, rvec, cam_frame[:3, 3], intr.camera_matrix, intr.dist)
    o, *axes = [tuple(round(v) for v in p) for p in px.reshape(-1, 2).tolist()]
    for end, colour in zip(axes, ((255, 0, 0), (0, 200, 0), (40, 90, 255)), strict=True):
        cv2.line(image, o, end, colour, 2, cv2.LINE_AA)
    cv2.putText(image, label, (o[0] + 6, o[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def write_overlay(path: str | Path, image: np.ndarray, cal: Calibration, intr: Intrinsics, sample: Sample) -> Path:
    """The camera image with the robot base's and the TCP's axes drawn through the calibration, and the board's
    corners where the calibration predicts them (red) beside where they were found (green)."""
    out = draw_detection(image, sample.detection)
    cam_base = inv(camera_in_base(cal, sample.base_tcp))
    draw_axes(out, intr, cam_base, 0.10, "base")
    draw_axes(out, intr, cam_base @ sample.base_tcp, 0.05, "TCP")
    pred = predicted_cam_board(cal.mount, cal.camera_pose, cal.board_pose, sample.base_tcp)
    proj, _ = cv2.projectPoints(sample.detection.object_points, cv2.Rodrigues(pred[:3, :3])[0], pred[:3, 3],
                                intr.camera_matrix, intr.dist)  # fmt: skip
    for x, y in proj.reshape(-1, 2):
        if np.isfinite(x) and np.isfinite(y):
            cv2.drawMarker(out, (round(x), round(y)), (255, 40, 40), cv2.MARKER_CROSS, 8, 1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(out, cv2.COLOR_RGB2BGR)):
        raise CalibrationError(f"cannot write the overlay picture {path}")
    return path
