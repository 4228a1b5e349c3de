"""Hand-eye calibration on the mock: the scene's true camera pose recovered, both mounts; refusals write nothing."""

import numpy as np
import pytest

from calib.board import BoardSpec
from calib.calibration import Calibration
from calib.cli import main
from calib.handeye import difference, inv, transform
from calib.mock import WRIST_CAMERA, calibration_robot, true_board_pose, true_camera_to_base
from calib.procedures import HandEyeConfig, camera_intrinsics, handeye
from deploy.camera import MockCamera
from deploy.loop import LoopConfig
from deploy.safety import SafetyConfig
from fame.errors import CalibrationError


def test_eye_to_hand_finds_the_fixed_camera_within_2_mm_and_0_3_deg(eye_to_hand):
    cal = Calibration.load(eye_to_hand)
    truth = true_camera_to_base(calibration_robot(BoardSpec(), "gripper"), "realsense")
    mm, deg = difference(truth, cal.camera_to_base)
    assert mm < 2.0 and deg < 0.3, (mm, deg)
    # Every OpenCV method is there with its residuals, the kept one first (lowest reprojection through the chain).
    names = {m["method"] for m in cal.methods}
    assert {"tsai", "park", "horaud", "andreff", "daniilidis", "robot-world shah", "robot-world li"} <= names
    assert cal.methods[0]["method"] == cal.method and cal.residuals["reprojection_px"] < 0.5
    assert cal.residuals["views"] >= 12 and len(cal.poses) == cal.residuals["views"]
    assert cal.intrinsics.fx == pytest.approx(625.22, abs=0.01)  # the mock camera's own


def test_eye_in_hand_finds_the_wrist_camera_on_the_hand(tmp_path):
    out = tmp_path / "wrist.json"
    assert main(["handeye", "--robot", "mock", "--mount", "eye-in-hand", "--views", "12", "--out", str(out)]) == 0
    cal = Calibration.load(out)
    robot = calibration_robot(BoardSpec(), "table")
    robot.connect()
    state = robot.read_state()
    truth = inv(transform(state.tcp_rotation, state.tcp_position)) @ true_camera_to_base(robot, WRIST_CAMERA)
    mm, deg = difference(truth, cal.camera_pose)
    assert mm < 2.0 and deg < 0.3, (mm, deg)
    mm, deg = difference(true_board_pose(robot), cal.board_pose)  # the board on the table, found on the way
    assert mm < 2.0 and deg < 0.3, (mm, deg)
    with pytest.raises(CalibrationError, match="moves with the arm"):
        cal.camera_to_base  # noqa: B018


def _mock(mount="gripper", camera="realsense"):
    robot = calibration_robot(BoardSpec(), mount)
    robot.connect()
    cam = MockCamera(robot, camera, 640, 480)
    cam.open()
    return robot, cam


def test_a_board_never_seen_and_unreachable_poses_end_with_a_clear_message(tmp_path):
    # The board is on the gripper, but the camera looking for it is the wrist camera: never in view.
    out = tmp_path / "never.json"
    assert main(["handeye", "--robot", "mock", "--camera", "mock:wrist", "--views", "8", "--out", str(out)]) == 2
    assert not out.exists()
    robot, cam = _mock()
    # A safety box hardly larger than its margins around the start: every pose around it leaves the box.
    start = (np.array([0.45, -0.12, 0.30]), np.diag([1.0, -1.0, -1.0]))
    box = SafetyConfig(workspace_min=tuple(start[0] - 0.035), workspace_max=tuple(start[0] + 0.035))
    cfg = HandEyeConfig(loop=LoopConfig(safety=box))
    with pytest.raises(CalibrationError, match=r"only 0 of the 15 poses wanted .* \(300 outside the box\)"):
        handeye(robot, cam, camera_intrinsics(cam, None), BoardSpec(), cfg, start=start)
    with pytest.raises(CalibrationError, match="out of reach"):
        handeye(robot, cam, camera_intrinsics(cam, None), BoardSpec(), HandEyeConfig(),
                start=(np.array([1.5, 0.0, 0.3]), np.eye(3)))  # fmt: skip
    robot.disconnect()


def test_manual_mode_is_refused_on_the_mock(tmp_path):
    out = tmp_path / "m.json"
    assert main(["handeye", "--robot", "mock", "--manual", "--out", str(out)]) == 2
    assert not out.exists()


def test_a_real_arm_moves_only_when_confirmed(xarm_sim, tmp_path):
    from calib.commands import CameraSetup, handeye_command

    sim = xarm_sim()
    questions = []
    with pytest.raises(CalibrationError, match="not confirmed"):
        handeye_command("xarm", sim.address, CameraSetup("mock"), BoardSpec(), tmp_path / "c.json",
                        confirm=lambda q: questions.append(q) or False)  # fmt: skip
    assert "16 poses within +-8/8/6 cm and 25 deg" in questions[0]
    assert not sim.servo_log and not (tmp_path / "c.json").exists()
