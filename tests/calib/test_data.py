"""Calibrations into the data: stored in each episode, and the camera_pose factor measured against a reference."""

import json

import numpy as np
import pytest

from calib.board import BoardSpec
from calib.calibration import Calibration, relative_to
from calib.commands import CameraSetup, handeye_command
from deploy.session import measured_camera_pose
from fame.data.episode import read_episode
from fame.errors import ConfigError
from teleop.cli import main as teleop_main


def test_record_stores_the_calibration_and_the_measured_camera_pose(eye_to_hand, tmp_path):
    moved = tmp_path / "moved.json"
    values = {"azimuth_deg": 4.0, "elevation_deg": -2.0, "radius_frac": 0.03}
    handeye_command("mock", None, CameraSetup("mock"), BoardSpec(), moved, factors={"camera_pose": values},
                    stream=None)  # fmt: skip
    out = tmp_path / "demos"
    assert teleop_main(["record", "--robot", "mock", "--expert", "scripted", "--episodes", "1", "--size", "64x48",
                        "--out", str(out), "--calibration", str(moved), "--reference-calibration",
                        str(eye_to_hand)]) == 0  # fmt: skip
    (path,) = sorted(out.glob("*.mcap"))
    meta = read_episode(path).meta
    assert meta.calibration["camera_to_base"] == json.loads(moved.read_text())["camera_to_base"]
    factor = meta.factors["camera_pose"]
    expected = relative_to(Calibration.load(eye_to_hand), Calibration.load(moved))
    assert factor["source"] == "calibration"
    for key in ("azimuth_deg", "elevation_deg", "radius_frac", "displacement_mm", "rotation_deg"):
        assert factor[key] == pytest.approx(expected[key])
    assert factor["displacement_mm"] > 50 and factor["rotation_deg"] > 3  # the move the factor made, measured


def test_a_reference_needs_two_eye_to_hand_calibrations():
    eye = {"kind": "fame-calibration", "camera_to_tcp": np.eye(4).tolist()}
    with pytest.raises(ConfigError, match="eye-to-hand"):
        measured_camera_pose(eye, eye)


def test_a_policy_run_hands_the_calibrations_to_its_session(eye_to_hand, tmp_path):
    from deploy.run import RunConfig
    from deploy.session import load_calibration

    cal = load_calibration(str(eye_to_hand))
    cfg = RunConfig(out=str(tmp_path / "run"), calibration=cal, reference_calibration=cal)
    assert cfg.record.calibration is cal and cfg.record.reference_calibration is cal
    assert measured_camera_pose(cal, cal)["displacement_mm"] == 0.0
    (tmp_path / "not.json").write_text('{"kind": "something else"}')
    with pytest.raises(ConfigError, match=r"not a calibration\.json"):
        load_calibration(str(tmp_path / "not.json"), "--reference-calibration")
