"""CameraPose: a spherical perturbation of a camera about its look-at point."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import mujoco
import numpy as np

from fame.errors import ConfigError
from fame.factors.base import Factor, _lookup, _unit
from fame.factors.spaces import RangeLike, SeedLike, Split
from fame.geometry import axis_angle_matrix


class CameraPose(Factor):
    """A spherical perturbation of a camera about a look-at point, after which the camera looks exactly at it.

    The point is `target` (world frame) or, by default, the point `distance` along the camera's -z axis (a number
    in metres, or a body name: the distance to that body). Azimuth turns about the world z axis through the point,
    elevation tilts towards it (kept within +-89 deg), and the radius changes by `radius_frac`. The camera's roll is
    carried along (its up axis rotates with the perturbation), so an upside-down camera stays upside down. The
    nominal pose is read at `bind` and the new world pose is converted to the parent body's frame at `apply` from
    `data.xpos`/`xquat`, with `cam_mode` set to fixed: for cameras whose parent does not move during an episode.
    """

    name = "camera_pose"

    def __init__(
        self,
        camera: str,
        *,
        target: Sequence[float] | None = None,
        distance: float | str = 1.0,
        split: Split = "train",
        seed: SeedLike = None,
        train_azimuth_deg: RangeLike = (-10.0, 10.0),
        eval_azimuth_deg: RangeLike = ((-20.0, -10.0), (10.0, 20.0)),
        train_elevation_deg: RangeLike = (-10.0, 10.0),
        eval_elevation_deg: RangeLike = ((-20.0, -10.0), (10.0, 20.0)),
        train_radius_frac: RangeLike = (-0.05, 0.05),
        eval_radius_frac: RangeLike = ((-0.1, -0.05), (0.05, 0.1)),
    ) -> None:
        super().__init__(
            split=split,
            seed=seed,
            train={
                "azimuth_deg": train_azimuth_deg,
                "elevation_deg": train_elevation_deg,
                "radius_frac": train_radius_frac,
            },
            eval={
                "azimuth_deg": eval_azimuth_deg,
                "elevation_deg": eval_elevation_deg,
                "radius_frac": eval_radius_frac,
            },
        )
        self.camera = camera
        self.target = None if target is None else np.asarray(target, float).reshape(3)
        self.distance = distance

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        self._cam = _lookup(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera, self.name)
        d = data if data is not None else mujoco.MjData(model)
        mujoco.mj_forward(model, d)
        self._p0 = d.cam_xpos[self._cam].copy()
        self._r0 = d.cam_xmat[self._cam].reshape(3, 3).copy()
        if self.target is not None:
            self._target = self.target.copy()
        else:
            if isinstance(self.distance, str):
                body = _lookup(model, mujoco.mjtObj.mjOBJ_BODY, self.distance, self.name)
                dist = float(np.linalg.norm(d.xpos[body] - self._p0))
            else:
                dist = float(self.distance)
            if dist <= 0:
                raise ConfigError(f"{self.name}: look-at distance must be positive, got {dist}")
            self._target = self._p0 - dist * self._r0[:, 2]
        if np.linalg.norm(self._p0 - self._target) < 1e-9:
            raise ConfigError(f"{self.name}: camera {self.camera!r} sits on its look-at target; give another target")
        self._nominal = (model.cam_pos[self._cam].copy(), model.cam_quat[self._cam].copy(), model.cam_mode[self._cam])

    def world_pose(self, v: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """The camera's world position (3,) and rotation (3, 3) (columns: x right, y up, z back) for value `v`."""
        v0 = self._p0 - self._target
        horizontal = math.hypot(v0[0], v0[1])
        elevation = math.radians(v["elevation_deg"])
        if horizontal > 1e-9 * np.linalg.norm(v0):
            el0 = math.atan2(v0[2], horizontal)
            lim = math.radians(89.0)
            elevation = min(max(el0 + elevation, -lim), lim) - el0
            tilt_axis = _unit(np.cross(v0, [0.0, 0.0, 1.0]))  # rotating v0 about it raises it
        else:  # looking straight up or down: tilt about the camera's own x axis
            tilt_axis = self._r0[:, 0]
        turn = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), math.radians(v["azimuth_deg"]))
        rot = turn @ axis_angle_matrix(tilt_axis, elevation)
        offset = (1.0 + v["radius_frac"]) * (rot @ v0)
        z = _unit(offset)
        x = np.cross(rot @ self._r0[:, 1], z)
        x = _unit(x if np.linalg.norm(x) > 1e-9 else rot @ self._r0[:, 0])
        return self._target + offset, np.column_stack([x, np.cross(z, x), z])

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        pos, rot = self.world_pose(v)
        mujoco.mj_kinematics(model, data)  # the parent's current pose
        body = model.cam_bodyid[self._cam]
        parent = np.zeros(9)
        mujoco.mju_quat2Mat(parent, data.xquat[body])
        parent = parent.reshape(3, 3)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (parent.T @ rot).ravel())
        model.cam_pos[self._cam] = parent.T @ (pos - data.xpos[body])
        model.cam_quat[self._cam] = quat
        model.cam_mode[self._cam] = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
        return {"target": [float(c) for c in self._target]}

    def _restore(self, model: mujoco.MjModel) -> None:
        pos, quat, mode = self._nominal
        model.cam_pos[self._cam], model.cam_quat[self._cam], model.cam_mode[self._cam] = pos, quat, mode


def camera_pose_values(reference: Sequence[float], position: Sequence[float], target: Sequence[float]) -> dict:
    """The inverse of CameraPose.world_pose for a measured camera: the azimuth and elevation (deg) by which the camera
    centre moved about `target`, and the change of its distance to it as a fraction, from the reference position
    (all (3,) in one frame with z up). A camera that also turned on the spot shows in its rotation, not here."""
    v0 = np.asarray(reference, float) - np.asarray(target, float)
    v1 = np.asarray(position, float) - np.asarray(target, float)

    def az_el(v: np.ndarray) -> tuple[float, float]:
        return math.atan2(v[1], v[0]), math.atan2(v[2], math.hypot(v[0], v[1]))

    (a0, e0), (a1, e1) = az_el(v0), az_el(v1)
    return {
        "azimuth_deg": math.degrees((a1 - a0 + math.pi) % (2 * math.pi) - math.pi),
        "elevation_deg": math.degrees(e1 - e0),
        "radius_frac": float(np.linalg.norm(v1) / np.linalg.norm(v0) - 1),
        "target": [float(c) for c in target],
    }
