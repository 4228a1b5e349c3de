"""Rotations and poses, once: the conversions the kit's simulation, kinematics, drivers and episode files share."""

from __future__ import annotations

import math

import numpy as np


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """The (3, 3) rotation by `angle` radians about the unit vector `axis` (Rodrigues' formula)."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
