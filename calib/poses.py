"""The poses a hand-eye calibration visits: varied around a start pose, each reachable by IK inside the safety box."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deploy.kinematics import Kinematics
from deploy.safety import SafetyConfig
from fame.errors import CalibrationError, ConfigError
from fame.geometry import axis_angle_matrix


@dataclass(frozen=True)
class PoseSetConfig:
    """How many poses, how far from the start they range, and how far from the safety box's walls they stay."""

    views: int = 15
    min_views: int = 8  # fewer usable views than this: refuse (CalibrationError), nothing written
    translation_m: tuple[float, float, float] = (0.08, 0.08, 0.06)  # +- around the start position (base axes)
    rotation_deg: float = 25.0  # largest tilt away from the start orientation (hand-eye needs varied rotations)
    box_margin_m: float = 0.03  # poses keep this far inside the safety box
    seed: int = 0
    candidates: int = 20  # candidates drawn per wanted pose before giving up

    def __post_init__(self) -> None:
        if self.views < self.min_views or self.min_views < 3:
            raise ConfigError(f"views ({self.views}) must be >= min_views ({self.min_views}) >= 3")
        if not 0 < self.rotation_deg <= 60:
            raise ConfigError(f"rotation_deg {self.rotation_deg} must be in (0, 60]")


@dataclass
class Pose:
    """A TCP pose to visit (base frame) and the joints IK found for it."""

    position: np.ndarray
    rotation: np.ndarray
    q: np.ndarray


def generate_poses(
    start_position: np.ndarray,
    start_rotation: np.ndarray,
    q_start: np.ndarray,
    cfg: PoseSetConfig,
    safety: SafetyConfig,
    kin: Kinematics | None = None,
) -> tuple[list[Pose], dict[str, int]]:
    """cfg.views poses around the start, in visiting order (each next one near the last in joint space), and how many
    candidates were refused and why. CalibrationError when fewer than cfg.min_views are reachable."""
    kin = kin or Kinematics()
    rng = np.random.default_rng(cfg.seed)
    lo = np.asarray(safety.workspace_min) + cfg.box_margin_m
    hi = np.asarray(safety.workspace_max) - cfg.box_margin_m
    lower = kin.lower + safety.joint_margin
    upper = kin.upper - safety.joint_margin
    refused = {"outside the box": 0, "unreachable (IK)": 0, "too far a joint move": 0}
    poses: list[Pose] = []
    q_prev = np.asarray(q_start, float)
    span = np.asarray(cfg.translation_m, float)
    for _ in range(cfg.views * cfg.candidates):
        if len(poses) == cfg.views:
            break
        p = np.asarray(start_position, float) + rng.uniform(-1, 1, 3) * span
        axis = rng.normal(size=3)
        angle = np.radians(cfg.rotation_deg) * rng.uniform(0.3, 1.0)
        r = axis_angle_matrix(axis / np.linalg.norm(axis), angle) @ start_rotation
        if np.any(p < lo) or np.any(p > hi):
            refused["outside the box"] += 1
            continue
        result = kin.ik(p, r, q_prev)
        if not result.success or np.any(result.q < lower) or np.any(result.q > upper):
            refused["unreachable (IK)"] += 1
            continue
        if np.max(np.abs(result.q - q_prev)) > safety.max_joint_jump:
            refused["too far a joint move"] += 1  # the loop's safety would refuse it
            continue
        poses.append(Pose(p, r, result.q))
        q_prev = result.q
    if len(poses) < cfg.min_views:
        why = ", ".join(f"{n} {k}" for k, n in refused.items() if n)
        raise CalibrationError(
            f"only {len(poses)} of the {cfg.views} poses wanted around {np.round(start_position, 3).tolist()} m are "
            f"reachable inside the safety box ({why}); {cfg.min_views} are needed: start nearer the middle of the "
            "workspace, or narrow --translation/--rotation"
        )
    return poses, refused
