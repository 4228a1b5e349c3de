"""calibration.json: the camera-to-robot calibration episodes carry, and how far a camera moved between two of them."""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.board import BoardSpec
from calib.handeye import MOUNTS, angle_deg
from calib.intrinsics import Intrinsics
from deploy.session import camera_look_at, measured_camera_pose
from fame.errors import CalibrationError, ConfigError
from fame.jsondoc import NUMBER, Where, describe, is_kind, load, load_object

KIND = "fame-calibration"
VERSION = 1


def _keys(mount: str | None) -> tuple[str, str]:
    """The JSON keys of the camera's and the board's poses for a mount."""
    return ("camera_to_base", "board_to_tcp") if mount == "eye-to-hand" else ("camera_to_tcp", "board_to_base")


@dataclass
class Calibration:
    """A camera's intrinsics and where it is: camera_to_base (T_base_cam, eye-to-hand) or camera_to_tcp (eye-in-hand)
    (4, 4), with the board's fitted mount (board_to_tcp or board_to_base), the method and its residuals."""

    mount: str
    intrinsics: Intrinsics
    board: BoardSpec
    camera_pose: np.ndarray  # T_base_cam (eye-to-hand) or T_tcp_cam (eye-in-hand)
    board_pose: np.ndarray  # T_tcp_board (eye-to-hand) or T_base_board (eye-in-hand)
    method: str = ""
    residuals: dict[str, Any] = field(default_factory=dict)
    methods: list[dict[str, Any]] = field(default_factory=list)
    poses: list[list[float]] = field(default_factory=list)  # the joints of every view, for `fame-calib check`
    camera: dict[str, Any] = field(default_factory=dict)
    robot: dict[str, Any] = field(default_factory=dict)
    date: str = ""

    def __post_init__(self) -> None:
        if self.mount not in MOUNTS:
            raise CalibrationError(f"a calibration's mount is one of {MOUNTS}, not {self.mount!r}")
        if not self.date:
            self.date = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")

    @property
    def camera_to_base(self) -> np.ndarray:
        """T_base_cam (4, 4); eye-in-hand cameras move, so only eye-to-hand has one."""
        if self.mount != "eye-to-hand":
            raise CalibrationError("an eye-in-hand camera moves with the arm: use camera_to_tcp")
        return self.camera_pose

    def look_at(self) -> np.ndarray:
        """The point (3,) base frame the camera-pose factor turns about (deploy.session.camera_look_at)."""
        return camera_look_at(self.camera_to_base)

    # ------------------------------------------------------------------ file
    def to_dict(self) -> dict[str, Any]:
        """The JSON contents."""
        cam, brd = _keys(self.mount)
        return {
            "kind": KIND,
            "version": VERSION,
            "date": self.date,
            "mount": self.mount,
            cam: np.round(self.camera_pose, 9).tolist(),
            brd: np.round(self.board_pose, 9).tolist(),
            "intrinsics": self.intrinsics.to_dict(),
            "board": self.board.to_dict(),
            "method": self.method,
            "residuals": self.residuals,
            "methods": self.methods,
            "poses": self.poses,
            "camera": self.camera,
            "robot": self.robot,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Calibration:
        """From the JSON contents; CalibrationError names what is missing."""
        if not isinstance(d, dict):
            raise CalibrationError(f"a calibration holds an object, not {describe(d)}; `fame-calib handeye` makes one")
        if d.get("kind") != KIND:
            raise CalibrationError(
                f"not a fame-calib calibration (kind {d.get('kind')!r}); `fame-calib handeye` makes one"
            )
        mount = d.get("mount")
        if mount not in MOUNTS:
            raise CalibrationError(f"a calibration's mount is one of {', '.join(MOUNTS)}, not {describe(mount)}")
        cam, brd = _keys(mount)
        at = Where("", CalibrationError)  # Calibration.load names the file
        poses = at.get(d, "poses", list, "a list of the views' six joint angles (rad)", [])
        for i, q in enumerate(poses):  # `fame-calib check` drives the arm back to them
            if not (isinstance(q, list) and len(q) == 6 and all(is_kind(v, NUMBER) for v in q)):
                (at / "poses" / i).fail(f"is {describe(q)}, not six joint angles (rad)")
        try:
            return cls(
                mount=mount,
                intrinsics=Intrinsics.from_dict(d["intrinsics"]),
                board=BoardSpec.from_dict(d["board"]),
                camera_pose=np.asarray(d[cam], float).reshape(4, 4),
                board_pose=np.asarray(d[brd], float).reshape(4, 4),
                method=at.get(d, "method", str, None, ""),
                residuals=at.get(d, "residuals", dict, None, {}),
                methods=at.get(d, "methods", list, None, []),
                poses=poses,
                camera=at.get(d, "camera", dict, "an object of the camera's info", {}),
                robot=at.get(d, "robot", dict, "an object of the robot's info", {}),
                date=at.get(d, "date", str, None, ""),
            )
        except (KeyError, ValueError, TypeError) as e:
            raise CalibrationError(f"a calibration file lacks or garbles {e}") from None

    def save(self, path: str | Path) -> Path:
        """Write calibration.json atomically (a crash leaves the old file or the new, never half of one)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read calibration.json."""
        doc = load(path, CalibrationError)
        try:
            return cls.from_dict(doc)
        except (CalibrationError, ConfigError) as e:  # ConfigError: its board
            raise CalibrationError(f"{path}: {e}") from None


def load_intrinsics(path: str | Path) -> Intrinsics:
    """camera.json from `fame-calib intrinsics`, or the intrinsics inside a calibration.json."""
    d = load_object(path, CalibrationError, "an object (camera.json or calibration.json)")
    try:
        return Intrinsics.from_dict(d.get("intrinsics", d))
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from None


# ---------------------------------------------------------------------------------------------------- drift
def displacement(reference: np.ndarray, now: np.ndarray) -> dict[str, float]:
    """How far a camera pose `now` (4, 4) is from `reference`: the camera centre's move (mm) and the rotation (deg)."""
    return {
        "displacement_mm": 1000 * float(np.linalg.norm(now[:3, 3] - reference[:3, 3])),
        "rotation_deg": angle_deg(reference[:3, :3].T @ now[:3, :3]),
    }


def relative_to(reference: Calibration, calibration: Calibration) -> dict[str, Any]:
    """The camera_pose factor of a session calibrated as `calibration`, against the `reference` calibration."""
    if reference.mount != "eye-to-hand" or calibration.mount != "eye-to-hand":
        raise CalibrationError("camera-pose factors are measured between two eye-to-hand calibrations")
    return measured_camera_pose(calibration.to_dict(), reference.to_dict())


def camera_in_base(calibration: Calibration, base_tcp: np.ndarray | None = None) -> np.ndarray:
    """T_base_cam: fixed for eye-to-hand; at a TCP pose (4, 4) for eye-in-hand."""
    if calibration.mount == "eye-to-hand":
        return calibration.camera_pose
    if base_tcp is None:
        raise CalibrationError("an eye-in-hand camera's pose needs the TCP pose")
    return base_tcp @ calibration.camera_pose
