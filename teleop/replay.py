"""`fame-teleop replay`: re-execute an episode's recorded actions through the control loop on the mock and report the
tracking error and whether the task succeeded again."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deploy.loop import ControlLoop, LoopConfig
from deploy.robot import MockRobot
from deploy.scene import SCENE_FACTORS, scene_factors
from deploy.task import PickPlaceTask
from fame.data.episode import read_episode
from fame.errors import EpisodeError


@dataclass
class ReplayResult:
    """How closely the replay followed the recording (TCP positions at each frame), and the task's outcome."""

    steps: int
    mean_error: float  # m
    max_error: float  # m
    final_error: float  # m
    success: bool
    recorded_success: bool | None
    layout_restored: bool
    notes: list[str]

    def text(self) -> str:
        """The result as the terminal shows it."""
        lines = [
            f"replayed {self.steps} steps: TCP tracking error mean {1000 * self.mean_error:.2f} mm, max "
            f"{1000 * self.max_error:.2f} mm, final {1000 * self.final_error:.2f} mm",
            f"task success on replay: {'yes' if self.success else 'no'} (recorded: {self.recorded_success})",
        ]
        return "\n".join(lines + [f"note: {n}" for n in self.notes])


def replay(path: str | Path, robot: MockRobot, loop_cfg: LoopConfig | None = None) -> ReplayResult:
    """Restore the episode's scene (layout from its reset seed, factor values) on the mock, then send its actions at
    its own rate. The arm starts where the recording started (the home keyframe on the mock)."""
    ep = read_episode(path, decode_images=False, recover=True)
    if len(ep) == 0:
        raise EpisodeError(f"{path} has no steps to replay")
    if ep.tcp_pose is None:
        raise EpisodeError(f"{path} has no TCP poses, so there is nothing to compare a replay with")
    notes = list(ep.problems)
    task = PickPlaceTask(robot)
    extra = ep.meta.extra
    layout_restored = False
    if "reset_seed" in extra:
        layout = task.reset(int(extra["reset_seed"]), ood=bool(extra.get("ood", False)))
        layout_restored = layout.get("workpiece0") == extra.get("layout", {}).get("workpiece0")
        if not layout_restored:
            notes.append("the recorded layout could not be reproduced (another kit version?)")
    else:
        task.reset(0)
        notes.append("no mock layout in this episode (a real-robot recording?): replaying in the default scene")
    scene = {k: v for k, v in ep.meta.factors.items() if k in SCENE_FACTORS and isinstance(v, dict)}
    if scene:
        factors = scene_factors(list(scene)).bind(robot.model, robot.data)
        factors.apply(robot.model, robot.data, scene)
    dt = 1.0 / ep.meta.rate_hz
    errors = []
    if loop_cfg is None:
        loop_cfg = LoopConfig(yaw=ep.actions.shape[1] == 5)
    with ControlLoop(robot, loop_cfg) as loop:
        for i in range(len(ep)):
            errors.append(float(np.linalg.norm(robot.read_state().tcp_position - ep.tcp_pose[i, :3])))
            loop.command(ep.actions[i])
            loop.wait(dt)
        loop.wait(1.0)  # let the last commands and the release finish
        success = task.success()
        notes += [f"safety: {k} x{n}" for k, n in loop.interventions.items()]
    robot.recover()
    e = np.array(errors)
    return ReplayResult(len(ep), float(e.mean()), float(e.max()), float(e[-1]), success, ep.meta.success,
                        layout_restored, notes)  # fmt: skip
