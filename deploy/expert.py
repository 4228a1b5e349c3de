"""A scripted expert for the mock pick-and-place task: privileged poses in, actions in the kit's contract out (it
records demonstrations in teleop, and drives the runner as `expert:scripted` in deploy.expert_policy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deploy.robot import RobotState
from deploy.task import TARGET, PickPlaceTask
from fame.contracts import GRIPPER_CLOSED, GRIPPER_OPEN, POLICY_RATE_HZ

OPEN, CLOSE = GRIPPER_OPEN, GRIPPER_CLOSED


@dataclass(frozen=True)
class ExpertConfig:
    """Speeds and heights of the pick-and-place script, and the noise that makes demonstrations differ."""

    rate_hz: float = POLICY_RATE_HZ
    speed: float = 0.12  # m/s of TCP target motion
    approach_height: float = 0.10  # m above the workpiece's centre before descending
    carry_height: float = 0.16  # m, TCP height while carrying
    drop_height: float = 0.11  # m, TCP height over the drawer when letting go
    tolerance: float = 0.004  # m: a waypoint counts as reached
    gain: float = 0.5  # near a waypoint each step closes this fraction of the gap (the target leads the arm a little)
    grip_time: float = 0.6  # s to close or open the gripper
    waypoint_noise: float = 0.004  # m, per waypoint and axis (drop point, approach)
    speed_jitter: float = 0.2  # the episode's speed scale is drawn from 1 +- this
    action_noise: float = 0.0005  # m per step, Gaussian


class ScriptedExpert:
    """approach -> descend -> close -> lift -> carry -> lower -> open -> retreat, one action per policy step."""

    PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "open", "retreat", "done")

    def __init__(self, task: PickPlaceTask, cfg: ExpertConfig | None = None, seed: int | None = None) -> None:
        self.task = task
        self.cfg = cfg or ExpertConfig()
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """A new episode: new noise, back to the first phase (call after task.reset)."""
        c = self.cfg
        self.phase = 0
        self._timer = 0
        self._step = c.speed * (1 + self.rng.uniform(-c.speed_jitter, c.speed_jitter)) / c.rate_hz
        self._noise = self.rng.normal(0, c.waypoint_noise, (8, 3))
        self._noise[:, 2] *= 0.25  # heights matter more than x/y offsets
        self._gripper = OPEN
        self._wp: np.ndarray | None = None
        self._wp_phase = -1

    @property
    def done(self) -> bool:
        """Whether the script has finished (workpiece released, arm withdrawn)."""
        return self.PHASES[self.phase] == "done"

    def _waypoint(self) -> np.ndarray | None:
        c, priv = self.cfg, self.task.privileged()
        wp = priv[TARGET]["position"]
        drawer = priv["drawer"]["centre"]
        name = self.PHASES[self.phase]
        n = self._noise[self.phase]
        if name == "approach":
            return wp + [0, 0, c.approach_height] + n * [1, 1, 0]
        if name == "descend":
            return wp + [0, 0, 0.005] + n * [0.5, 0.5, 0]
        if name == "lift":
            return np.array([wp[0], wp[1], c.carry_height])
        if name == "carry":
            return np.array([drawer[0], drawer[1], c.carry_height]) + n * [1, 1, 0]
        if name == "lower":
            return np.array([drawer[0], drawer[1], c.drop_height]) + n * [1, 1, 0]
        if name == "retreat":
            return np.array([drawer[0], drawer[1], c.carry_height])
        return None

    def act(self, state: RobotState) -> np.ndarray:
        """The action (4,) for this step: [dx, dy, dz] m toward the current waypoint, and the gripper command."""
        c = self.cfg
        name = self.PHASES[self.phase]
        delta = np.zeros(3)
        if name in ("close", "open"):
            self._gripper = CLOSE if name == "close" else OPEN
            self._timer += 1
            if self._timer >= int(c.grip_time * c.rate_hz):
                self._timer = 0
                self.phase += 1
        elif name != "done":
            # Each waypoint is fixed when its phase begins, except the descent's: it follows the workpiece as it is
            # now (the approach may have nudged it).
            if self._wp_phase != self.phase or name == "descend":
                self._wp, self._wp_phase = self._waypoint(), self.phase
            err = self._wp - state.tcp_position
            dist = float(np.linalg.norm(err))
            if dist < c.tolerance:
                self.phase += 1
            else:
                delta = err * min(c.gain, self._step / dist)
                delta = delta + self.rng.normal(0, c.action_noise, 3)
        return np.array([*delta, self._gripper])
