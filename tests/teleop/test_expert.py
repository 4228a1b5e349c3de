"""The scripted expert picks and places reliably on the mock, with and without scene factor variations."""

import pytest

from deploy.camera import MockCamera
from deploy.robot import MockConfig, MockRobot
from deploy.scene import SCENE_FACTORS, load_scene
from fame.data.episode import read_episode
from teleop.record import RecordConfig, Session, record_expert


@pytest.mark.parametrize("vary", [(), SCENE_FACTORS], ids=["standard", "all-factors"])
def test_expert_succeeds_in_at_least_11_of_12_episodes(tmp_path, vary):
    # 12 episodes per case (the twin's tests record a dozen more, under every factor, each within 3 attempts).
    robot = MockRobot(MockConfig(realtime=False), model=load_scene())
    cfg = RecordConfig(out=str(tmp_path), episodes=12, vary=vary, keep_failures=True, seed=7)
    with robot, MockCamera(robot, width=48, height=36) as camera:
        stats = record_expert(Session(robot, camera, cfg))
    assert stats.attempts == 12 and len(stats.kept) == 12
    assert stats.failures <= 1, f"{stats.failures} of 12 failed"
    ep = read_episode(stats.kept[0], decode_images=False)
    assert ep.meta.success is not None and ep.complete
    assert set(ep.meta.factors) == set(vary)
    assert ep.meta.extra["source"] == "scripted" and "layout" in ep.meta.extra


def test_failed_attempts_are_discarded_unless_asked(tmp_path):
    robot = MockRobot(MockConfig(realtime=False), model=load_scene())
    # Too little time to finish: every attempt fails, is deleted, and the session gives up with a clear error.
    cfg = RecordConfig(out=str(tmp_path), episodes=1, max_seconds=1.0, max_attempts=2)
    with robot, MockCamera(robot, width=48, height=36) as camera:
        from fame.errors import ConfigError

        with pytest.raises(ConfigError, match="failed 2 of 2"):
            record_expert(Session(robot, camera, cfg))
    assert not list(tmp_path.glob("*.mcap")) and not list((tmp_path / ".partial").glob("*.mcap"))
