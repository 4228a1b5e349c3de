"""The scripted expert as a chunk policy (`--policy expert:scripted`): the runner's ceiling on the mock.

Each time the runner asks for a chunk, the expert plans the next actions from the observation alone: the task's
privileged state (the workpieces, the drawer), the measured TCP and gripper, and the control loop's TCP target (the
reference the deltas add to). Whatever the runner loses with it at a given latency is the runner's cost, not a
learned policy's. The expert's phase (approach, descend, close, ...) carries over between chunks by time: the plan
made at the last observation, advanced by the policy periods elapsed since. Two steps wait for the measured arm,
as the recorded expert does: the gripper closes (and opens) only once the measured TCP has reached the grasp (drop)
point, so a chunk that plans past such a step holds there until the next observation confirms it.
"""

from __future__ import annotations

import copy
from types import SimpleNamespace
from typing import Any

import numpy as np

from deploy.expert import ExpertConfig, ScriptedExpert
from deploy.task import STATE_NAMES, STATE_SOURCE, WORKPIECES
from fame.contracts import ACTION_DIM, POLICY_RATE_HZ
from fame.errors import ConfigError
from fame.models.policy import PolicyConfig

EXPERT_POLICIES = ("scripted",)
GRIPPER_PHASES = ("close", "open")
# The measured TCP must be this close to the grasp (drop) point before the gripper acts: the recorded expert's
# waypoint tolerance (4 mm) with room for the arm's settling under a moving reference.
CONFIRM_TOLERANCE = 0.008  # m


def is_expert(name: str) -> bool:
    """Whether a --policy value names an expert (`expert:NAME`) rather than a checkpoint folder."""
    return str(name).startswith("expert:")


def load_expert(name: str, rate_hz: float = POLICY_RATE_HZ) -> ExpertPolicy:
    """`expert:scripted` -> the policy; another name is refused with the ones there are."""
    kind = str(name).partition(":")[2]
    if kind not in EXPERT_POLICIES:
        raise ConfigError(f"unknown expert {name!r}: the kit has {', '.join('expert:' + e for e in EXPERT_POLICIES)}")
    return ExpertPolicy(ExpertConfig(rate_hz=rate_hz, action_noise=0.0))


class _StateView:
    """The task as the expert reads it (`privileged()`), rebuilt from an observed state vector (STATE_NAMES)."""

    def __init__(self, state: np.ndarray) -> None:
        s = dict(zip(STATE_NAMES, np.asarray(state, float)))
        self.values = {w: np.array([s[f"{w}_x"], s[f"{w}_y"], s[f"{w}_z"]]) for w in WORKPIECES}
        self.drawer = np.array([s["drawer_x"], s["drawer_y"], s["drawer_z"]])

    def privileged(self) -> dict[str, Any]:
        """What ScriptedExpert reads: the workpieces' positions and the drawer's centre."""
        return {**{w: {"position": p} for w, p in self.values.items()}, "drawer": {"centre": self.drawer}}


class ExpertPolicy:
    """A ChunkPolicy-like oracle: `plan(window)` -> actions (T_action, A) from the newest observation."""

    # It resumes its last plan advanced by the elapsed periods (its phase and waypoints), and adds its deltas to the
    # newest plan's target: a spliced chunk of it continues that plan (deploy.runner RunnerConfig.anchor).
    continues_plans = True

    def __init__(self, cfg: ExpertConfig | None = None, pred_horizon: int = 16, action_horizon: int = 8) -> None:
        self.expert_cfg = cfg or ExpertConfig(action_noise=0.0)
        self.config = PolicyConfig(
            encoder="expert:scripted",
            encoder_weights="none",
            obs="state",
            state_dim=len(STATE_NAMES),
            state_source=STATE_SOURCE,
            obs_horizon=1,
            pred_horizon=pred_horizon,
            action_horizon=action_horizon,
            action_dim=ACTION_DIM,
            camera="",
            encoder_weights_source="none (the scripted expert)",
        )
        self.action_norm = self.proprio_norm = self.state_norm = None
        self.last_gate_weights = None
        self.device = "cpu"
        self.reset()

    def reset(self) -> None:
        """A new episode: no plan yet (the runner builds a fresh policy state per episode through this)."""
        self._snapshots: list[ScriptedExpert] = []
        self._stamp: float | None = None
        self._seed = 0

    def plan(self, window: list[Any], horizon: int | None = None) -> np.ndarray:
        """Observations (the runner's Observed: stamp, proprio, sim_state, target) -> actions (T_action, A), T_action
        `horizon` or the config's action_horizon."""
        obs = window[-1]
        if obs.sim_state is None:
            raise ConfigError("the scripted expert reads the mock task's privileged state: run it with --robot mock")
        view = _StateView(obs.sim_state)
        expert = self._resume(obs, view)
        start_phase = expert.PHASES[expert.phase]
        reference = np.asarray(obs.target if obs.target is not None else obs.proprio[:3], float).copy()
        actions, snapshots = [], []
        held: np.ndarray | None = None
        for _ in range(self.config.action_horizon if horizon is None else horizon):
            snapshots.append(copy.copy(expert))
            name = expert.PHASES[expert.phase]
            if held is None and name in GRIPPER_PHASES and name != start_phase:
                # The gripper acts only when an observation shows the arm there: hold the rest of this chunk.
                held = np.array([0.0, 0.0, 0.0, expert._gripper])
            if held is not None:
                actions.append(held)
                continue
            a = expert.act(SimpleNamespace(tcp_position=reference))
            reference = reference + a[:3]
            actions.append(a)
        snapshots.append(copy.copy(expert) if held is None else snapshots[-1])
        self._snapshots, self._stamp = snapshots, obs.stamp
        return np.asarray(actions, np.float64)

    def _resume(self, obs: Any, view: _StateView) -> ScriptedExpert:
        """The expert's state at this observation: the last plan advanced by the elapsed periods, a gripper step
        taken back when the measured TCP has not reached its point; a fresh expert at an episode's first chunk."""
        if not self._snapshots or self._stamp is None or obs.stamp < self._stamp:
            expert = ScriptedExpert(view, self.expert_cfg, seed=self._seed)  # type: ignore[arg-type]
            self._seed += 1
            return expert
        n = round((obs.stamp - self._stamp) * self.expert_cfg.rate_hz)
        expert = copy.copy(self._snapshots[min(max(n, 0), len(self._snapshots) - 1)])
        expert.task = view  # the newest privileged state (the workpiece may have moved)
        name = expert.PHASES[expert.phase]
        if name in GRIPPER_PHASES and expert._timer == 0:
            before = copy.copy(expert)
            before.phase -= 1  # descend (lower): its waypoint is where the gripper acts
            point = before._waypoint()
            if point is not None and np.linalg.norm(point - obs.proprio[:3]) > CONFIRM_TOLERANCE:
                before._wp, before._wp_phase = point, before.phase
                return before
        return expert
