"""calib/calibration.py: calibration.json and camera.json of another shape are refused, naming the file and the key."""

import json

import pytest

from calib.calibration import Calibration, load_intrinsics
from fame.errors import CalibrationError


@pytest.mark.parametrize(
    "doc, match",
    [
        ([1], "holds an object, not a list of 1 items"),
        ({"kind": "fame-calibration", "mount": "sideways"}, 'mount is one of eye-to-hand, eye-in-hand, not "sideways"'),
        ({"kind": "fame-calibration", "mount": "eye-to-hand"}, "lacks or garbles 'intrinsics'"),
    ],
)
def test_a_calibration_of_another_shape_is_refused_naming_the_file(tmp_path, doc, match):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=f"{path}: .*{match}"):
        Calibration.load(path)


@pytest.mark.parametrize(
    "doc, match",
    [(7, "holds 7 \\(a number\\), not an object"), ({"fx": "a"}, "intrinsics need width, height, fx")],
)
def test_intrinsics_of_another_shape_are_refused_naming_the_file(tmp_path, doc, match):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=f"{path}.*{match}"):
        load_intrinsics(path)


def _valid() -> dict:
    """A whole calibration.json as `fame-calib handeye` writes it (identity poses, a made-up camera)."""
    import numpy as np

    from calib.board import BoardSpec
    from calib.intrinsics import Intrinsics

    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    intrinsics = Intrinsics(640, 480, k, np.zeros(5), 0.3, 12, 0.6, "test")
    return Calibration("eye-to-hand", intrinsics, BoardSpec(), np.eye(4), np.eye(4), poses=[[0.1] * 6]).to_dict()


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: d.update(poses=7), r"poses is 7 \(a number\), not a list of the views' six joint angles"),
        (lambda d: d["poses"].append([0.1] * 3), r"poses\[1\] is a list of 3 items, not six joint angles"),
        (lambda d: d.update(camera="realsense"), r'camera is "realsense" \(a string\), not an object'),
        (lambda d: d["intrinsics"].update(coeffs=7), r"coeffs is 7 \(a number\), not a list of distortion"),
        (lambda d: d["intrinsics"].update(rms_px="0.3"), r'rms_px is "0.3" \(a string\), not the reprojection'),
    ],
)
def test_a_calibrations_inner_keys_of_another_shape_are_refused_naming_them(tmp_path, change, match):
    doc = _valid()
    assert Calibration.from_dict(json.loads(json.dumps(doc))).poses == [[0.1] * 6]  # the unchanged file loads
    change(doc)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=f"{path}: {match}"):
        Calibration.load(path)
