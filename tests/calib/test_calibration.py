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
