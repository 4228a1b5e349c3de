"""The scripted expert through the runner (`expert:scripted`), recorded actions replayed through it, state refusals."""

import numpy as np
import pytest

from deploy.camera import MockCamera
from deploy.cli import main
from deploy.expert_policy import ExpertPolicy, load_expert
from deploy.factory import make_robot
from deploy.run import RunConfig, run_episodes
from deploy.runner import PolicyRunner, RunnerConfig, check_observable
from deploy.schedule import lead_slots
from deploy.session import Session
from deploy.task import STATE_NAMES, STATE_SOURCE
from fame.data.episode import read_episodes
from fame.errors import ConfigError
from fame.models.policy import PolicyConfig
from teleop.record import RecordConfig, record_expert

P = 0.1


def _run(policy, out, latency, episodes=1, seed=7, seconds=30.0):
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=24) as cam:
        cfg = RunConfig(out=str(out), episodes=episodes, max_seconds=seconds, seed=seed,
                        runner=RunnerConfig(sim_latency=latency))  # fmt: skip
        return run_episodes(Session(arm, cam, cfg.record), policy, cfg)


@pytest.mark.parametrize("latency", ["pause", 0.3])
def test_the_expert_policy_succeeds_through_the_runner(tmp_path, latency):
    results = _run(load_expert("expert:scripted"), tmp_path, latency, episodes=2)
    assert [r.success for r in results] == [True, True]
    if latency != "pause":  # the chunks that continue others had their first ceil(0.3 / 0.1) slots run meanwhile
        assert all(r.stats["dropped"] >= 3 * (r.stats["chunks"] - 1) for r in results)


def test_the_cli_runs_the_expert_and_names_the_unknown(tmp_path, capsys):
    log = str(tmp_path / "log")
    code = main(["run", "--robot", "mock", "--clock", "sim", "--policy", "expert:scripted", "--episodes", "1",
                 "--max-seconds", "25", "--size", "32", "24", "--record", log, "--keys", "none"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    ep = read_episodes(tmp_path / "log")[0]
    assert ep.meta.success is True and ep.state is not None and ep.state.shape[1] == len(STATE_NAMES)
    assert main(["run", "--robot", "mock", "--clock", "sim", "--policy", "expert:dreamt", "--keys", "none"]) == 2
    assert "expert:scripted" in capsys.readouterr().err


class ReplayPolicy(ExpertPolicy):
    """Recorded actions replayed by time: the chunk for an observation at t holds the actions recorded from the step
    the arm has reached by t. The first chunk starts when it arrives (`lead` slots after its frame), so the recording's
    step at t is round(t / P) - lead."""

    def __init__(self, actions: np.ndarray, lead: int) -> None:
        super().__init__()
        self.actions, self.lead = actions, lead

    def plan(self, window, horizon=None):
        n = horizon or self.config.action_horizon
        i = max(0, round(window[-1].stamp / P) - self.lead)
        chunk = self.actions[i : i + n]
        hold = np.tile([0.0, 0.0, 0.0, self.actions[-1, 3]], (n - len(chunk), 1))
        return np.concatenate([chunk, hold])


@pytest.mark.parametrize("latency", [0.0, 0.15, 0.35])
def test_recorded_expert_actions_replayed_through_the_runner_reproduce_the_recording(tmp_path, latency):
    # The reviewer's case: with latency the first chunk was stamped at its frame, its leading slots counted as passed
    # and dropped although the arm never moved; deltas lost for good (20-56 mm off in the review's replay).
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=24) as cam:
        record_expert(Session(arm, cam, RecordConfig(out=str(tmp_path / "rec"), episodes=1, seed=7)))
    rec = read_episodes(tmp_path / "rec")[0]
    lead = lead_slots(latency, P)
    [result] = _run(ReplayPolicy(rec.actions.astype(float), lead), tmp_path / "replay", latency, seed=7)
    run = read_episodes(tmp_path / "replay")[0]
    assert result.success
    # Step j of the run is the recording's step j - lead (the arm held still while the first chunk was computed).
    n = min(len(run.proprio) - lead, len(rec.proprio))
    gap = np.linalg.norm(run.proprio[lead : lead + n, :3] - rec.proprio[:n, :3], axis=1)
    # Exact on the simulated clock (measured: 3e-8 m); before the fix 2.5-2.6 mm off here at 0.15 and 0.35 s.
    assert n > 50 and gap.max() < 1e-4, f"{gap.max() * 1000:.2f} mm off the recording"


def test_a_state_policy_is_refused_without_the_simulators_state():
    cfg = PolicyConfig(obs="state", state_dim=len(STATE_NAMES), state_source=STATE_SOURCE, camera="")
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=24) as cam:
        with pytest.raises(ConfigError, match="real arm has none"):
            check_observable(cfg, cam, None)
        check_observable(cfg, cam, lambda: np.zeros(len(STATE_NAMES)))  # the mock provides it
        metaworld = PolicyConfig(obs="state", state_dim=39, state_source="metaworld-obs-v3", camera="")
        with pytest.raises(
            ConfigError, match=f"39 entries \\(metaworld-obs-v3\\); this robot's has {len(STATE_NAMES)}"
        ):
            check_observable(metaworld, cam, lambda: np.zeros(len(STATE_NAMES)))
        with pytest.raises(ConfigError, match="trained on camera 'corner'"):
            check_observable(PolicyConfig(camera="corner"), cam, None)


def test_the_mock_state_holds_the_target_and_drawer_relative_to_the_tcp():
    from deploy.task import PickPlaceTask

    arm = make_robot("mock", realtime=False)
    with arm:
        task = PickPlaceTask(arm)
        task.reset(3)
        s = dict(zip(STATE_NAMES, task.state_vector()))
        tcp = arm.read_state().tcp_position
        for name, key in (("target", "workpiece0"), ("drawer", "drawer")):
            absolute = np.array([s[f"{key}_{k}"] for k in "xyz"])
            relative = np.array([s[f"{name}_from_tcp_{k}"] for k in "xyz"])
            np.testing.assert_allclose(relative, absolute - tcp, atol=1e-6)
        assert np.linalg.norm(relative) > 0.05  # the arm starts away from both: the vectors are not zero


def test_the_runner_executes_the_action_horizon_it_is_given(tmp_path):
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=24) as cam:
        cfg = RunConfig(out=str(tmp_path), episodes=1, max_seconds=30.0, seed=7,
                        runner=RunnerConfig(sim_latency="pause", action_horizon=4))  # fmt: skip
        [result] = run_episodes(Session(arm, cam, cfg.record), load_expert("expert:scripted"), cfg)
    assert result.success
    s = result.stats  # every chunk ran 4 actions, then the next was asked for (the expert plans 8 by default)
    assert s["executed"] <= 4 * s["chunks"] and s["chunks"] >= s["executed"] / 4
    with pytest.raises(ConfigError, match="at least 1"):
        RunnerConfig(action_horizon=0)
    policy = load_expert("expert:scripted")
    with pytest.raises(ConfigError, match=r"action_horizon=17 must lie in 1\.\.pred_horizon - obs_horizon \+ 1 = 16"):
        PolicyRunner(policy, arm, None, None, RunnerConfig(action_horizon=17))
