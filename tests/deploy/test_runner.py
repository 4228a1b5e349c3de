"""A policy driving the mock through the runner: chunk timing, latency compensation, faults, shadow mode, `eval`."""

import itertools
import json
import sys
import time

import numpy as np
import pytest

from deploy.camera import MockCamera
from deploy.cli import main
from deploy.factory import make_robot
from deploy.loop import ControlLoop
from deploy.run import RunConfig, run_episodes
from deploy.runner import PolicyRunner, RunnerConfig, RunStopped
from deploy.session import Session
from fame.checkpoint import load_policy
from fame.data.episode import read_episode, read_episodes
from tests.conftest import built_once
from tests.deploy.reach import HOME, TARGET, train_reach_policy
from tests.pty_program import PtyProgram

P = 0.1


@pytest.fixture(scope="module")
def reach(request):
    """A tiny policy trained on mock episodes that head the TCP to TARGET (built once for both parts of the suite)."""
    helpers = ["tests/deploy/reach.py", "tests/conftest.py"]
    return built_once(request.config, "reach", train_reach_policy, sources=helpers)


def _session_run(policy, out, runner, seconds=2.0, camera=None):
    arm = make_robot("mock", realtime=False)
    with arm, (camera or MockCamera)(arm, width=32, height=32) as cam:
        cfg = RunConfig(out=str(out), max_seconds=seconds, seed=1, runner=runner)
        return arm, run_episodes(Session(arm, cam, cfg.record), policy, cfg)


def test_zero_latency_equals_the_synchronous_run_action_for_action(reach, tmp_path):
    policy = load_policy(reach)
    _session_run(policy, tmp_path / "async", RunnerConfig(sim_latency=0.0))
    _session_run(policy, tmp_path / "sync", RunnerConfig(sync=True))
    a, s = read_episodes(tmp_path / "async")[0], read_episodes(tmp_path / "sync")[0]
    assert len(a.actions) == len(s.actions) > 15
    np.testing.assert_array_equal(a.actions, s.actions)
    assert np.abs(a.actions[:, :3]).max() > 1e-3  # the policy moved the arm


@pytest.mark.parametrize("latency", [0.1, 0.25])
def test_simulated_latency_drops_exactly_ceil_latency_over_period_actions_per_chunk(reach, latency):
    policy = load_policy(reach)
    skip = int(np.ceil(latency / P - 1e-9))
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=32) as cam, ControlLoop(arm) as loop:
        runner = PolicyRunner(policy, arm, cam, loop, RunnerConfig(sim_latency=latency))
        seen = {}
        for _ in range(40):
            now = arm.clock.now()
            r = runner.tick()
            if r.chunk is not None:
                # The executed action follows the chunk's timing: slot i at start + i periods, the start being the
                # stamp for a chunk that continues another, and the tick that took it for the episode's first.
                assert r.slot == round((now - r.chunk.start) / P)
                np.testing.assert_array_equal(r.action, r.chunk.actions[r.slot])
                seen.setdefault(id(r.chunk), []).append((r.chunk.index, r.slot))
            loop.wait(P)
        stats = runner.schedule.stats
    assert len(seen) >= 4
    for slots in seen.values():
        first = 0 if slots[0][0] == 0 else skip  # the first chunk's motion has not happened yet: none is dropped
        assert [s for _, s in slots] == list(range(first, first + len(slots)))
    assert stats.dropped == skip * (stats.chunks - 1)
    assert stats.starved == skip  # only while the very first chunk was computed: later ones arrive in time
    assert stats.superseded == 0


def test_measured_latency_charges_each_chunk_the_wall_time_its_inference_took(reach, monkeypatch):
    """sim_latency="measured": a chunk is released on the simulated clock once the seconds its inference measured
    have passed, so each continuing chunk drops ceil(seconds / P) slots. The measurement is set to 0.25 s (the
    machine's own timing would make the count depend on its load)."""
    from deploy.runner import Inference

    real = Inference.compute
    monkeypatch.setattr(Inference, "compute", lambda self, window: (*real(self, window)[:2], 0.25))
    policy = load_policy(reach)
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=32) as cam, ControlLoop(arm) as loop:
        runner = PolicyRunner(policy, arm, cam, loop, RunnerConfig(sim_latency="measured"))
        for _ in range(30):
            runner.tick()
            loop.wait(P)
        stats = runner.schedule.stats
    assert stats.chunks >= 4 and stats.dropped == 3 * (stats.chunks - 1) and stats.starved == 3
    assert runner.stats.latencies and set(runner.stats.latencies) == {0.25}


def test_a_policy_trained_to_reach_a_target_takes_the_mocks_tcp_there(reach, tmp_path, capsys):
    out = tmp_path / "log"
    code = main(["run", "--robot", "mock", "--clock", "sim", "--policy", str(reach), "--max-seconds", "6",
                 "--record", str(out), "--keys", "none"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    ep = read_episodes(out)[0]
    start, end = (np.linalg.norm(ep.proprio[i, :3] - TARGET) for i in (0, -1))
    assert start == pytest.approx(np.linalg.norm(HOME - TARGET), abs=0.01)
    assert end < 0.045 and end < 0.5 * start, (start, end)
    assert ep.meta.extra["policy"]["runtime"] == "torch" and ep.meta.extra["run"]["chunks"] > 5
    assert "logged to" in capsys.readouterr().out


@pytest.mark.parametrize("execution", ["slots", "splice"])
def test_fame_deploy_run_drives_the_simulated_xarm_through_the_real_sdk(reach, tmp_path, capsys, xarm_sim, execution):
    sim = xarm_sim()  # in this process: the mock camera renders the simulated controller's physics
    out = tmp_path / "log"
    # --max-chunk-age 5: on a loaded machine a chunk was once 1.52 s old (the 1.5 s guard has its own test); this
    # test is about the SDK path, not the machine's speed.
    code = main(["run", "--robot", "xarm", "--ip", sim.address, "--camera", "mock", "--policy", str(reach),
                 "--max-seconds", "8", "--record", str(out), "--keys", "none", "--max-chunk-age", "5",
                 "--execution", execution])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    ep = read_episodes(out)[0]
    assert ep.meta.robot == "xarm6" and ep.meta.complete
    run = ep.meta.extra["run"]
    assert run["execution"] == execution and run["chunks"] >= 3
    if execution == "splice":  # the plans ran in the xArm's 200 Hz servo loop, every slot accounted for
        assert run["unaccounted"] == 0 and run["executed"] > 0 and run["truncated"] == 0
    distance = np.linalg.norm(ep.proprio[:, :3] - TARGET, axis=1)
    # How far it gets on the wall clock depends on how fast this machine infers while other work runs (a loaded
    # suite saw 0.70 and 0.94 of the start after 5 s); the simulated-clock test above checks that it arrives.
    # Here: through the SDK, it heads for the target.
    assert distance.min() < 0.85 * distance[0], (distance[0], distance.min())
    assert len(sim.servo_log) > 300 and sim.error == 0 and sim.state == 4


def test_an_expired_chunk_stops_the_arm_keeps_the_episode_incomplete_and_exits_nonzero(reach, tmp_path, capsys):
    out = tmp_path / "log"
    code = main(["run", "--clock", "sim", "--policy", str(reach), "--sim-latency", "2000", "--record", str(out),
                 "--keys", "none"])  # fmt: skip
    assert code == 3
    assert "expired chunk" in capsys.readouterr().err
    (path,) = out.glob("episode_*.mcap")
    ep = read_episode(path)
    assert not ep.complete and ep.meta.success is None
    assert "expired chunk" in ep.meta.extra["run"]["stop_reason"]


def test_a_prefix_mask_without_the_prefix_is_refused_on_the_command_line(reach, tmp_path, capsys):
    code = main(["run", "--clock", "sim", "--policy", str(reach), "--execution", "splice", "--prefix-mask", "hard",
                 "--record", str(tmp_path / "log"), "--keys", "none"])  # fmt: skip
    assert code != 0
    assert "--prefix-mask shapes the committed prefix: use it with --prefix" in capsys.readouterr().err
    assert not list((tmp_path / "log").glob("episode_*.mcap"))


class FrozenCamera(MockCamera):
    """The mock's camera, but after 12 frames it keeps returning the last one (a stalled stream)."""

    def read(self, timeout=None):
        if self._index < 12:
            self._last = super().read(timeout)
        return self._last


class FailingPolicy:
    """The real policy, except that its third chunk raises (a stand-in for a runtime failure)."""

    def __init__(self, policy):
        self._p, self.calls = policy, 0

    def __getattr__(self, name):
        return getattr(self._p, name)

    def chunk_from_features(self, *a, **k):
        self.calls += 1
        if self.calls == 3:
            raise RuntimeError("simulated ONNX Runtime failure")
        return self._p.chunk_from_features(*a, **k)


@pytest.mark.parametrize("fault", ["camera", "inference"])
def test_a_stalled_camera_or_an_inference_error_stops_the_arm_and_keeps_the_episode(reach, tmp_path, fault):
    policy = load_policy(reach)
    policy = FailingPolicy(policy) if fault == "inference" else policy
    camera = FrozenCamera if fault == "camera" else MockCamera
    with pytest.raises(RunStopped, match="camera stalled" if fault == "camera" else "inference failed") as e:
        _session_run(policy, tmp_path / "log", RunnerConfig(), seconds=5.0, camera=camera)
    (path,) = (tmp_path / "log").glob("episode_*.mcap")
    ep = read_episode(path)
    assert not ep.complete and str(e.value) in ep.meta.extra["run"]["stop_reason"]
    assert len(ep) >= 2
    # Stopped within the loop's limits: the arm came to rest (the runner held it before the episode closed).
    assert ep.meta.extra["run"]["seconds"] < 5.0


def test_shadow_mode_moves_nothing_and_logs_the_intended_actions(reach, tmp_path):
    out = tmp_path / "log"
    assert main(["run", "--clock", "sim", "--policy", str(reach), "--shadow", "--max-seconds", "2", "--record",
                 str(out), "--keys", "none"]) == 0  # fmt: skip
    ep = read_episodes(out)[0]
    assert np.abs(ep.joints - ep.joints[0]).max() < 1e-4  # no servo displacement
    assert np.abs(ep.actions[:, :3]).max() > 1e-3  # but the policy's intended motion is in the log


def test_eval_is_reproducible_with_a_seed_and_writes_table_ii(reach, tmp_path, capsys):
    args = ["eval", "--policy", str(reach), "--vary", "table_texture", "--episodes", "1", "--episodes-ood", "1",
            "--max-seconds", "1", "--seed", "4"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    a, b = (json.loads((tmp_path / x / "eval.json").read_text()) for x in "ab")
    assert set(a["cells"]) == {"table_texture/id", "table_texture/ood"}
    for key in a["cells"]:
        ea, eb = a["cells"][key]["episodes_detail"][0], b["cells"][key]["episodes_detail"][0]
        assert ea["final_tcp"] == eb["final_tcp"] and ea["factors"] == eb["factors"]
    assert a["cells"]["table_texture/ood"]["episodes_detail"][0]["factors"]  # the texture was drawn
    table = (tmp_path / "a" / "eval.md").read_text()
    assert "| | Table Texture ID | Table Texture OOD | Average |" in table
    assert "Average" in capsys.readouterr().out


@pytest.mark.serial  # a terminal on the wall clock: run alone (conftest)
def test_keys_pause_mark_and_quit_a_run_through_a_pty(reach, tmp_path):
    out = tmp_path / "log"
    term = PtyProgram([sys.executable, "-m", "deploy.cli", "run", "--policy", str(reach), "--episodes", "3",
                       "--max-seconds", "60", "--record", str(out), "--keys", "terminal"])  # fmt: skip
    term.wait_for("episode 1/3")
    term.press(" ")
    term.wait_for("PAUSED")
    term.press(" ")
    time.sleep(0.5)
    term.press("y")  # the first episode is a success
    term.wait_for("episode 2/3")
    term.press("Q")  # quit: the second episode ends unmarked, no third
    assert term.close() == 0
    screen = term.screen.decode(errors="ignore")
    for text in ("policy rate", "inference p50", "chunk age", "dropped", "space: pause/resume"):
        assert text in screen
    first, second = read_episodes(out)
    assert first.meta.success is True and second.meta.success is None and second.complete
    assert second.meta.extra["run"]["stop_reason"] == "stopped at the keyboard"


def test_a_session_puts_the_scene_factors_back_so_the_next_session_starts_from_nominal(tmp_path):
    from deploy.session import SessionConfig

    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=32) as cam:
        cam_id = arm.model.camera("realsense").id
        nominal = arm.model.cam_pos[cam_id].copy()
        session = Session(arm, cam, SessionConfig(out=str(tmp_path / "a"), vary=("camera_pose",), seed=3))
        session.reset_scene()
        assert not np.allclose(arm.model.cam_pos[cam_id], nominal)  # the camera moved for the episode
        session.close()
        np.testing.assert_allclose(arm.model.cam_pos[cam_id], nominal)


def test_a_pause_discards_the_chunk_in_flight_and_resume_starts_afresh(reach):
    policy = load_policy(reach)
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=32) as cam, ControlLoop(arm) as loop:
        runner = PolicyRunner(policy, arm, cam, loop, RunnerConfig(sim_latency=0.3))
        runner.tick()  # submits the first chunk, due at 0.3 s
        loop.wait(P)
        runner.pause()
        while arm.clock.now() < 2.5:  # far longer than the chunk age limit
            assert runner.tick().chunk is None
            loop.wait(P)
        runner.resume()
        resumed = arm.clock.now()
        stamps = set()
        for _ in range(10):
            r = runner.tick()  # no "expired chunk": the pre-pause chunk was dropped
            if r.chunk is not None:
                stamps.add(r.chunk.stamp)
            loop.wait(P)
    assert stamps and min(stamps) >= resumed - 1e-9


@pytest.mark.parametrize(
    "bad",
    [
        {"max_chunk_age": float("nan")},
        {"camera_timeout": 0.0},
        {"sim_latency": -1.0},
        {"execution": "splice", "prefix": True, "prefix_mask": "cosine"},
        {"execution": "splice", "prefix_mask": "hard"},  # a mask without the prefix it shapes
    ],
)
def test_unsafe_runner_settings_are_refused(bad):
    from fame.errors import ConfigError

    with pytest.raises(ConfigError):
        RunnerConfig(**bad)


@pytest.mark.parametrize("mask", ["soft", "hard"])
def test_the_committed_prefix_makes_each_spliced_chunk_continue_the_plan_before(reach, mask):
    """--execution splice --prefix: a continuing chunk's first actions (those the arm runs while it is computed) are
    the plan before's, so its waypoints there are the ones already committed and the plans barely differ where the
    new one takes over; without the prefix they differ by what the policy changed its mind about. The soft mask
    also pulls the rest of the overlap towards the plan before (weights decaying from 1 to 0), the hard one not."""
    policy = load_policy(reach)
    mismatch = {}
    for prefix in (False, True):
        arm = make_robot("mock", realtime=False)
        with arm, MockCamera(arm, width=32, height=32) as cam, ControlLoop(arm) as loop:
            cfg = RunnerConfig(
                sim_latency=0.2, execution="splice", prefix=prefix, prefix_mask=mask if prefix else "soft"
            )
            runner = PolicyRunner(policy, arm, cam, loop, cfg)
            for _ in range(40):
                runner.tick()
                loop.wait(P)
            if prefix:
                _, w = runner._committed(runner.window[-1].stamp, 2)
                assert len(w) >= 3 and (w[:2] == 1).all()
                tail = w[2:]
                assert (
                    (tail == 0).all()
                    if mask == "hard"
                    else ((tail > 0) & (tail < 1)).all() and (np.diff(tail) < 0).all()
                )
            runner.stop_arm()
        plans = [p for p in runner.plans if p.spliced is not None]
        assert len(plans) >= 5 and runner.execution_stats()["unaccounted"] == 0
        if prefix:
            for old, new in itertools.pairwise(plans):
                d = round((new.stamp - old.start) / P)  # the old plan's slot at the new one's stamp
                np.testing.assert_allclose(new.actions[:2], old.actions[d : d + 2], atol=1e-5)
        mismatch[prefix] = np.median([p.mismatch for p in plans[1:]])
    assert mismatch[True] < 0.25 * mismatch[False], mismatch


def test_sync_holds_the_arm_through_the_charged_latency_and_then_runs_the_chunk_whole(reach):
    """--sync on the simulated clock: each chunk costs its charged latency with the arm holding, then every one of
    its actions runs, none dropped (the comparison --execution splice is measured against)."""
    policy = load_policy(reach)
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=32) as cam, ControlLoop(arm) as loop:
        runner = PolicyRunner(policy, arm, cam, loop, RunnerConfig(sync=True, sim_latency=0.2))
        for _ in range(40):
            runner.tick()
            loop.wait(P)
        stats = runner.schedule.stats
    h = policy.config.action_horizon
    assert stats.chunks >= 3 and stats.dropped == 0
    assert stats.starved >= 2 * stats.chunks - 2  # two held ticks per 0.2 s chunk
    assert stats.executed >= h * (stats.chunks - 1)
