"""The drift check: a camera moved by the mock's camera-pose factor is measured; an unmoved one is not flagged."""

import json

import cv2
import pytest

from calib.board import BoardSpec
from calib.cli import main
from calib.handeye import difference
from calib.mock import calibration_robot, true_camera_to_base
from deploy.scene import scene_factors

MOVE = {"azimuth_deg": 3.0, "elevation_deg": -1.5, "radius_frac": 0.02}


def _true_move(values):
    robot = calibration_robot(BoardSpec(), "gripper")
    before = true_camera_to_base(robot, "realsense")
    scene_factors(["camera_pose"]).bind(robot.model, robot.data).apply(robot.model, robot.data, {"camera_pose": values})
    return difference(before, true_camera_to_base(robot, "realsense"))


def test_no_drift_is_reported_as_none(eye_to_hand, tmp_path):
    out = tmp_path / "check.json"
    assert main(["check", "--calibration", str(eye_to_hand), "--json", str(out),
                 "--overlay", str(tmp_path / "o.png")]) == 0  # fmt: skip
    r = json.loads(out.read_text())
    assert r["displacement_mm"] < 2.0 and r["rotation_deg"] < 0.3 and not r["moved"]
    assert r["views"] == 5 and r["reprojection_px"] < 0.5
    overlay = cv2.imread(str(tmp_path / "o.png"))
    assert overlay is not None and overlay.shape == (480, 640, 3)


def test_the_camera_pose_factor_is_measured_within_2_mm_and_0_3_deg(eye_to_hand, tmp_path, capsys):
    true_mm, true_deg = _true_move(MOVE)
    assert true_mm > 30  # the factor moves the camera well beyond the thresholds
    out = tmp_path / "check.json"
    rc = main(["check", "--calibration", str(eye_to_hand), "--factor", f"camera_pose={json.dumps(MOVE)}",
               "--json", str(out)])  # fmt: skip
    assert rc == 1  # moved: a non-zero exit for scripts
    r = json.loads(out.read_text())
    assert r["displacement_mm"] == pytest.approx(true_mm, abs=2.0)
    assert r["rotation_deg"] == pytest.approx(true_deg, abs=0.3)
    assert "the camera moved" in capsys.readouterr().err


def test_the_doctor_runs_the_check_when_given_a_calibration(eye_to_hand, capsys):
    from deploy.cli import main as deploy_main

    code = deploy_main(["doctor", "--robot", "mock", "--seconds", "0.5", "--calibration", str(eye_to_hand)])
    out = capsys.readouterr().out
    assert "the camera is where it was" in out
    failed = [line for line in out.splitlines() if "[FAIL]" in line]
    # Only the servo loop's timing may fail (a loaded machine); the calibration check itself passes.
    assert all("loop timing" in line for line in failed)
    assert code == (1 if failed else 0) and ("all checks passed" in out) == (not failed)
