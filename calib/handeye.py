"""Hand-eye calibration: OpenCV's methods side by side on (robot pose, board pose) pairs, each with its residuals.

Frames: T_a_b is the pose of frame b in frame a (4, 4). A sample is T_base_tcp (the robot's TCP pose) and
T_cam_board (the board seen by the camera).
- eye-to-hand (fixed camera, board on the gripper): unknown X = T_base_cam, and Y = T_tcp_board, with
  T_base_tcp Y = X T_cam_board for every sample.
- eye-in-hand (camera on the gripper, board on the table): unknown X = T_tcp_cam, and Y = T_base_board, with
  T_base_tcp X T_cam_board = Y.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from calib.board import Detection
from calib.intrinsics import Intrinsics
from fame.errors import CalibrationError, ConfigError

MOUNTS = ("eye-to-hand", "eye-in-hand")
HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
MIN_SAMPLES = 3  # OpenCV's minimum; a useful calibration needs many more (HandEyeConfig.min_views)


def check_mount(mount: str) -> str:
    """The mount name, or ConfigError."""
    if mount not in MOUNTS:
        raise ConfigError(f"--mount {mount!r}: use eye-to-hand (fixed camera, board on the gripper) or eye-in-hand")
    return mount


@dataclass
class Sample:
    """One view: the robot's TCP pose (4, 4), the board's pose in the camera (4, 4), its corners and the joints."""

    base_tcp: np.ndarray
    cam_board: np.ndarray
    detection: Detection
    q: np.ndarray
    pnp_rms: float = 0.0


@dataclass
class Solution:
    """One method's answer: X and Y (see the module), and its residuals."""

    method: str
    x: np.ndarray
    y: np.ndarray
    reprojection_px: float  # RMS of the board corners projected through the whole chain, over every view
    spread_mm: float  # RMS deviation of the per-view Y from their mean: how consistent the views are
    spread_deg: float
    extra: dict[str, Any] = field(default_factory=dict)

    def row(self) -> dict[str, Any]:
        """The residuals and X (the camera's pose) as a JSON row."""
        return {
            "method": self.method,
            "reprojection_px": self.reprojection_px,
            "spread_mm": self.spread_mm,
            "spread_deg": self.spread_deg,
            "camera_pose": np.round(self.x, 9).tolist(),
        }


def inv(t: np.ndarray) -> np.ndarray:
    """The inverse of a rigid transform (4, 4)."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def transform(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A rigid transform (4, 4) from a rotation (3, 3) and a translation (3,)."""
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = np.asarray(t).reshape(3)
    return out


def angle_deg(r: np.ndarray) -> float:
    """The rotation angle (deg) of a rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def mean_transform(ts: list[np.ndarray]) -> np.ndarray:
    """The mean of rigid transforms: the mean translation and the rotation nearest the mean rotation matrix."""
    r = np.mean([t[:3, :3] for t in ts], axis=0)
    u, _, vt = np.linalg.svd(r)
    rot = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return transform(rot, np.mean([t[:3, 3] for t in ts], axis=0))


def difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """How far transform b is from a: translation (mm) and rotation (deg)."""
    return 1000 * float(np.linalg.norm(a[:3, 3] - b[:3, 3])), angle_deg(a[:3, :3].T @ b[:3, :3])


def _per_view_y(mount: str, x: np.ndarray, s: Sample) -> np.ndarray:
    if mount == "eye-to-hand":
        return inv(s.base_tcp) @ x @ s.cam_board
    return s.base_tcp @ x @ s.cam_board


def predicted_cam_board(mount: str, x: np.ndarray, y: np.ndarray, base_tcp: np.ndarray) -> np.ndarray:
    """Where the chain puts the board in the camera (4, 4) at a TCP pose."""
    if mount == "eye-to-hand":
        return inv(x) @ base_tcp @ y
    return inv(base_tcp @ x) @ y


def chain_reprojection(
    mount: str, x: np.ndarray, y: np.ndarray, samples: list[Sample], intr: Intrinsics
) -> tuple[float, np.ndarray]:
    """RMS (px) of the detected corners against their projection through the chain, and each view's RMS."""
    per_view, total, count = [], 0.0, 0
    for s in samples:
        t = predicted_cam_board(mount, x, y, s.base_tcp)
        rvec = cv2.Rodrigues(t[:3, :3])[0]
        proj, _ = cv2.projectPoints(s.detection.object_points, rvec, t[:3, 3], intr.camera_matrix, intr.dist)
        e = np.sum((proj.reshape(-1, 2) - s.detection.image_points) ** 2, axis=1)
        per_view.append(float(np.sqrt(e.mean())))
        total += float(e.sum())
        count += len(e)
    return float(np.sqrt(total / count)), np.asarray(per_view)


def _residuals(mount: str, name: str, x: np.ndarray, samples: list[Sample], intr: Intrinsics) -> Solution:
    ys = [_per_view_y(mount, x, s) for s in samples]
    y = mean_transform(ys)
    dev = [difference(y, yi) for yi in ys]
    spread_mm = float(np.sqrt(np.mean([d[0] ** 2 for d in dev])))
    spread_deg = float(np.sqrt(np.mean([d[1] ** 2 for d in dev])))
    rms, per_view = chain_reprojection(mount, x, y, samples, intr)
    return Solution(name, x, y, rms, spread_mm, spread_deg, {"per_view_px": per_view.tolist()})


def solve_all(mount: str, samples: list[Sample], intr: Intrinsics) -> list[Solution]:
    """Every OpenCV method's solution with its residuals, best (lowest chain reprojection) first, then the best
    refined by least squares on the reprojection through the chain."""
    check_mount(mount)
    if len(samples) < MIN_SAMPLES:
        raise CalibrationError(f"{len(samples)} views; hand-eye calibration needs at least {MIN_SAMPLES}")
    if mount == "eye-to-hand":  # OpenCV's eye-in-hand solver on the inverted robot poses returns camera-to-base
        robot = [inv(s.base_tcp) for s in samples]
    else:
        robot = [s.base_tcp for s in samples]
    r_g, t_g = [t[:3, :3] for t in robot], [t[:3, 3] for t in robot]
    r_b, t_b = [s.cam_board[:3, :3] for s in samples], [s.cam_board[:3, 3] for s in samples]
    out = []
    for name, flag in HAND_EYE_METHODS.items():
        try:
            r, t = cv2.calibrateHandEye(r_g, t_g, r_b, t_b, method=flag)
        except cv2.error:
            continue
        if np.all(np.isfinite(r)) and np.all(np.isfinite(t)):
            out.append(_residuals(mount, name, transform(r, t), samples, intr))
    # The robot-world formulation solves X and Y together: for eye-to-hand the board is the moving "camera" and
    # the fixed camera the "world".
    if mount == "eye-to-hand":
        world_cam = [inv(s.cam_board) for s in samples]
    else:
        world_cam = list(s.cam_board for s in samples)
    base_gripper = [inv(s.base_tcp) for s in samples]
    for name, flag in ROBOT_WORLD_METHODS.items():
        try:
            rw, tw, rg, tg = cv2.calibrateRobotWorldHandEye(
                [t[:3, :3] for t in world_cam], [t[:3, 3:4] for t in world_cam],
                [t[:3, :3] for t in base_gripper], [t[:3, 3:4] for t in base_gripper], method=flag,
            )  # fmt: skip
        except cv2.error:
            continue
        base_world, gripper_cam = transform(rw, tw), transform(rg, tg)
        x = inv(base_world) if mount == "eye-to-hand" else inv(gripper_cam)
        if np.all(np.isfinite(x)):
            out.append(_residuals(mount, f"robot-world {name}", x, samples, intr))
    if not out:
        raise CalibrationError("every hand-eye method failed: the views are too alike (vary the rotations)")
    out.sort(key=lambda s: s.reprojection_px)
    refined = refine(mount, out[0], samples, intr)
    return sorted([*out, refined], key=lambda s: s.reprojection_px)


# ---------------------------------------------------------------------------------------------------- refinement
def _exp(v: np.ndarray) -> np.ndarray:
    return transform(cv2.Rodrigues(v[:3])[0], v[3:])


def refine(mount: str, start: Solution, samples: list[Sample], intr: Intrinsics, iterations: int = 30) -> Solution:
    """Levenberg-Marquardt on X and Y together, minimising the corners' reprojection through the chain (the quantity
    the methods are ranked by; the closed-form methods minimise algebraic errors instead)."""

    def residual(p: np.ndarray) -> np.ndarray:
        x, y = start.x @ _exp(p[:6]), start.y @ _exp(p[6:])
        res = []
        for s in samples:
            t = predicted_cam_board(mount, x, y, s.base_tcp)
            proj, _ = cv2.projectPoints(s.detection.object_points, cv2.Rodrigues(t[:3, :3])[0], t[:3, 3],
                                        intr.camera_matrix, intr.dist)  # fmt: skip
            res.append((proj.reshape(-1, 2) - s.detection.image_points).ravel())
        return np.concatenate(res)

    p, lam = np.zeros(12), 1e-3
    r = residual(p)
    cost = float(r @ r)
    steps = np.full(12, 1e-6)  # rad and m: numeric derivatives, far above round-off at these magnitudes
    for _ in range(iterations):
        jac = np.empty((len(r), 12))
        for k in range(12):
            dp = np.zeros(12)
            dp[k] = steps[k]
            jac[:, k] = (residual(p + dp) - r) / steps[k]
        g, h = jac.T @ r, jac.T @ jac
        improved = False
        while lam < 1e8:
            step = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), -g)
            r_new = residual(p + step)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                p, r, cost, lam, improved = p + step, r_new, c_new, lam / 3, True
                break
            lam *= 4
        if not improved or np.linalg.norm(step) < 1e-10:
            break
    x, y = start.x @ _exp(p[:6]), start.y @ _exp(p[6:])
    refined = _residuals(mount, f"refined ({start.method})", x, samples, intr)
    # Y from the joint fit, not re-averaged: the reprojection is the fit's own.
    rms, per_view = chain_reprojection(mount, x, y, samples, intr)
    if rms < refined.reprojection_px:
        refined.y, refined.reprojection_px, refined.extra = y, rms, {"per_view_px": per_view.tolist()}
    return refined
