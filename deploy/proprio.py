"""The proprioception at a stamp: one definition for what the runner feeds a policy and what the recorder stores."""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np

from deploy.robot import RobotState


def proprio_at(states: deque[RobotState], t: float, gripper_fallback: float) -> np.ndarray:
    """The proprioception (P,) at time t, linearly interpolated between the two readings around it (clamped)."""
    items = list(states)
    if len(items) == 1 or t >= items[-1].stamp:
        return items[-1].proprio(gripper_fallback)
    if t <= items[0].stamp:
        return items[0].proprio(gripper_fallback)
    for a, b in itertools.pairwise(items):
        if a.stamp <= t <= b.stamp:
            w = (t - a.stamp) / max(b.stamp - a.stamp, 1e-12)
            pa, pb = a.proprio(gripper_fallback), b.proprio(gripper_fallback)
            return ((1 - w) * pa + w * pb).astype(np.float32)
    return items[-1].proprio(gripper_fallback)
