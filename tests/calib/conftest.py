"""Shared calibrations for the calib tests: one eye-to-hand calibration of the mock, made once per session."""

import pytest

from calib.board import BoardSpec
from calib.commands import CameraSetup, handeye_command


@pytest.fixture(scope="session")
def eye_to_hand(tmp_path_factory):
    """calibration.json of the mock's fixed camera (the camera's own intrinsics, the default poses)."""
    out = tmp_path_factory.mktemp("calib") / "calibration.json"
    handeye_command("mock", None, CameraSetup("mock"), BoardSpec(), out, stream=None)
    return out
