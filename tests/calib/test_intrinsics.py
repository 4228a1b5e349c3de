"""Intrinsics from rendered views of the board: MuJoCo's pinhole recovered, and refusals that write nothing."""

import json

import cv2
import numpy as np
import pytest

from calib.board import BoardSpec
from calib.cli import main
from calib.mock import BoardWaver, calibration_robot
from deploy.camera import MockCamera
from fame.errors import CalibrationError


def test_live_capture_on_the_mock_recovers_the_renderers_pinhole(tmp_path):
    out = tmp_path / "camera.json"
    assert main(["intrinsics", "--camera", "mock", "--out", str(out), "--preview", str(tmp_path / "p.png")]) == 0
    doc = json.loads(out.read_text())
    got, truth = doc["intrinsics"], doc["intrinsics"]["factory"]  # the mock camera's own: MuJoCo's fovy
    assert truth["fx"] == pytest.approx(625.22, abs=0.01)  # 0.5 * 480 / tan(21 deg)
    assert got["fx"] == pytest.approx(truth["fx"], rel=0.01)
    assert got["fy"] == pytest.approx(truth["fy"], rel=0.01)
    assert abs(got["cx"] - truth["cx"]) < 2 and abs(got["cy"] - truth["cy"]) < 2
    assert got["rms_px"] < 0.5 and got["views"] == 20
    assert abs(got["factory_difference"]["fx_percent"]) < 1
    assert cv2.imread(str(tmp_path / "p.png")) is not None


def _render_views(folder, n, seed=3):
    """n rendered views of the free board, as a person would save them."""
    robot = calibration_robot(BoardSpec(), "free")
    robot.connect()
    waver = BoardWaver(robot, "realsense", seed)
    folder.mkdir()
    with MockCamera(robot, "realsense", 640, 480) as cam:
        for i in range(n):
            waver()
            cv2.imwrite(str(folder / f"view_{i:02d}.png"), cv2.cvtColor(cam.read().image, cv2.COLOR_RGB2BGR))
    robot.disconnect()


def test_a_folder_of_images_calibrates_and_too_few_views_are_refused(tmp_path):
    _render_views(tmp_path / "views", 10)
    assert main(["intrinsics", "--from", str(tmp_path / "views"), "--out", str(tmp_path / "ok.json")]) == 0
    intr = json.loads((tmp_path / "ok.json").read_text())["intrinsics"]
    assert intr["fx"] == pytest.approx(625.22, rel=0.01) and intr["views"] == 10
    # Asking for more views than there are: refused, saying how many, and no file.
    assert main(["intrinsics", "--from", str(tmp_path / "views"), "--min-views", "12", "--views", "20",
                 "--out", str(tmp_path / "few.json")]) == 2  # fmt: skip
    assert not (tmp_path / "few.json").exists()
    from calib.board import BoardDetector
    from calib.intrinsics import IntrinsicsConfig, calibrate, views_from_folder

    views, size, _ = views_from_folder(tmp_path / "views", BoardDetector(BoardSpec()))
    with pytest.raises(CalibrationError, match="10 views with >= 8 board corners; calibration needs 12"):
        calibrate(views, size, IntrinsicsConfig(min_views=12))
    with pytest.raises(CalibrationError, match="reprojection error"):
        calibrate(views, size, IntrinsicsConfig(max_rms=0.001))


def test_a_folder_without_the_board_is_refused(tmp_path):
    (tmp_path / "blank").mkdir()
    cv2.imwrite(str(tmp_path / "blank" / "a.png"), np.full((480, 640, 3), 200, np.uint8))
    assert main(["intrinsics", "--from", str(tmp_path / "blank"), "--out", str(tmp_path / "c.json")]) == 2
    assert not (tmp_path / "c.json").exists()
