"""Rotations and poses, once: the conversions the kit's simulation, kinematics, drivers and episode files share."""

from __future__ import annotations

import math

import numpy as np


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about a unit axis (3,) by `angle` rad (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation (3, 3) about the z axis by `yaw` rad."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Roll, pitch, yaw about the fixed x, y, z axes (URDF's rpy, the xArm's orientation) -> R = Rz Ry Rx (3, 3)."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def matrix_rpy(rotation: np.ndarray) -> np.ndarray:
    """The inverse of rpy_matrix: R (3, 3) -> (roll, pitch, yaw), pitch in [-pi/2, pi/2]."""
    r = np.asarray(rotation, float)
    pitch = math.asin(float(np.clip(-r[2, 0], -1.0, 1.0)))
    if abs(r[2, 0]) < 1.0 - 1e-12:
        return np.array([math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])])
    return np.array([0.0, pitch, math.atan2(-r[0, 1], r[1, 1])])  # gimbal lock: all the turn in yaw


def quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (4,) (w, x, y, z), MuJoCo's order, w >= 0."""
    r = np.asarray(rotation, np.float64)
    # Shepperd: divide by the largest of 4w^2, 4x^2, 4y^2, 4z^2, so no near-zero divisor.
    t = np.array([np.trace(r), r[0, 0], r[1, 1], r[2, 2]])
    k = int(np.argmax(t))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + t[0])
        q = np.array([s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    else:
        i, j, m = k - 1, k % 3, (k + 1) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[m, m], 0.0))
        q = np.empty(4)
        q[0] = (r[m, j] - r[j, m]) / s
        q[1 + i] = s / 4
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + m] = (r[m, i] + r[i, m]) / s
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def rotation_angle(r1: np.ndarray, r2: np.ndarray) -> float:
    """The angle (rad, 0..pi) of the rotation that takes r1 (3, 3) to r2 (3, 3)."""
    return math.acos(float(np.clip((np.trace(r1.T @ r2) - 1) / 2, -1.0, 1.0)))


def pose7(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Position (3,) m and rotation (3, 3) -> pose (7,): xyz + quaternion (x, y, z, w), as episode files store it."""
    w, x, y, z = quat_wxyz(rotation)
    return np.array([*np.asarray(position, np.float64).reshape(3), x, y, z, w])
