"""The contracts every producer and consumer of actions and proprioception shares: sim, mock, xArm, teleop, policies.

Action (what a policy, the keyboard and the scripted expert emit): [dx, dy, dz] end-effector position change in the
robot base frame in metres per policy step, then a gripper command in [-1, 1] (-1 open, +1 closed), optionally a yaw
change (rad): Meta-World's action, so a head trained in simulation transfers.

Proprioception: end-effector position (3, metres, base frame), then the gripper opening in Meta-World's unit: the
distance between the two fingers divided by 0.1 m, clipped to [0, 1] (Meta-World's `_get_curr_obs_combined_no_goal`:
"the gripper can be at maximum about ~0.1 m apart. dividing by 0.1 normalized the gripper distance between 0 and 1").
The same physical opening gives the same number on every robot: the xArm Gripper fully open (85 mm) reads 0.85.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Episodes record the contract they were written under. 1: before this module; the mock and the xArm stored the
# gripper opening in metres. 2: the opening in Meta-World's unit everywhere.
CONTRACT_VERSION = 2
POLICY_RATE_HZ = 10.0  # policy steps (and recorded frames) per second, by default everywhere
ACTION_DIM = 4  # [dx, dy, dz, gripper]; 5 with yaw
PROPRIO_DIM = 4  # [x, y, z, gripper opening]
GRIPPER_INDEX = 3  # in both the action and the proprioception
GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0  # the gripper command's ends
GRIPPER_FULL_SCALE_M = 0.1  # finger distance that reads 1.0
# The teacher's default view: Meta-World's corner camera at 126 x 126 (H, W), nine 14-pixel DINOv2 patches a side.
TEACHER_CAMERA = "corner"
TEACHER_IMAGE_SIZE = (126, 126)


def delta_dims(action_dim: int) -> list[int]:
    """The action entries that are changes per step (everything but the gripper command)."""
    return [i for i in range(action_dim) if i != GRIPPER_INDEX]


def gripper_reading(opening_m: float | np.ndarray) -> float | np.ndarray:
    """Finger distance in metres -> the proprioception's gripper entry in [0, 1]."""
    return np.clip(np.asarray(opening_m, np.float64) / GRIPPER_FULL_SCALE_M, 0.0, 1.0)


def proprio(tcp_position: Sequence[float] | np.ndarray, opening_m: float) -> np.ndarray:
    """The proprioception (4,) float32 from the TCP position (3,) in metres and the finger distance in metres."""
    return np.array([*np.asarray(tcp_position, np.float64).reshape(3), gripper_reading(opening_m)], np.float32)


def gripper_target(command: float, max_opening_m: float) -> float:
    """A gripper command in [-1 open, +1 closed] -> the finger distance (m) to servo to, on a gripper that opens to
    `max_opening_m`: linear in between, so a policy's intermediate values mean intermediate openings."""
    return float(np.clip((GRIPPER_CLOSED - command) / (GRIPPER_CLOSED - GRIPPER_OPEN), 0.0, 1.0)) * max_opening_m


def upgrade_proprio(proprio_rows: np.ndarray, version: int, robot: str) -> tuple[np.ndarray, str | None]:
    """Proprioception (T, 4) recorded under contract `version` -> contract CONTRACT_VERSION, and a note when changed.

    Version 1 differs only on the kit's xArm robots (mock and real), which stored the opening in metres.
    """
    if version == CONTRACT_VERSION or robot not in ("mock-xarm6", "xarm6"):
        return proprio_rows, None
    out = np.array(proprio_rows, np.float32, copy=True)
    out[:, GRIPPER_INDEX] = gripper_reading(out[:, GRIPPER_INDEX])
    return out, f"gripper opening converted from metres (episode contract {version}) to Meta-World's unit"
