"""The shared action/proprio contract: one gripper unit in Meta-World and on the mock, and old episodes converted."""

import mujoco
import numpy as np
import pytest

from fame import contracts
from fame.data.episode import EpisodeMeta, EpisodeWriter, read_episode
from fame.errors import EpisodeError


def _mock_with_fingers(distance):
    """The mock xArm6 with its fingers set `distance` metres apart (measured between the finger bodies)."""
    from deploy.robot import MockConfig, MockRobot
    from deploy.scene import load_scene

    robot = MockRobot(MockConfig(realtime=False), model=load_scene())
    m, d = robot.model, robot.data
    for side in ("left", "right"):
        d.qpos[m.joint(f"{side}_finger").qposadr[0]] = distance / 2
    mujoco.mj_forward(m, d)
    physical = float(np.linalg.norm(d.body("left_finger").xpos - d.body("right_finger").xpos))
    return robot, physical


def test_the_same_physical_opening_gives_the_same_proprio_in_meta_world_and_on_the_mock():
    from fame.sim.metaworld import MetaWorldConfig, MetaWorldEnvFactor

    env = MetaWorldEnvFactor(MetaWorldConfig(image_size=(16, 16)))
    obs, _ = env.reset(seed=1)
    readings = []
    for _ in range(12):  # closing: the opening sweeps from ~0.1 m down to ~0.045 m
        obs, *_ = env.step(np.array([0.0, 0.0, 0.0, contracts.GRIPPER_CLOSED], np.float32))
        # The kit's proprio is Meta-World's own first four observation entries...
        np.testing.assert_allclose(obs["proprio"], obs["state"][:4], rtol=0, atol=1e-6)
        readings.append((env.finger_distance(), float(obs["proprio"][3])))
    env.close()
    with_mock = 0
    for distance, mw_value in readings:
        assert mw_value == pytest.approx(min(distance / 0.1, 1.0), abs=1e-6)
        if distance > 0.085:  # beyond the xArm gripper's stroke
            continue
        # ...and the mock reports the same number at the same finger distance.
        robot, physical = _mock_with_fingers(distance)
        with robot:
            state = robot.read_state()
        assert physical == pytest.approx(distance, abs=1e-9) and state.gripper == pytest.approx(distance, abs=1e-9)
        assert state.proprio()[3] == pytest.approx(mw_value, abs=1e-6)
        with_mock += 1
    assert with_mock >= 5


def test_the_gripper_command_maps_onto_the_stroke():
    assert contracts.gripper_target(contracts.GRIPPER_OPEN, 0.085) == pytest.approx(0.085)
    assert contracts.gripper_target(contracts.GRIPPER_CLOSED, 0.085) == 0.0
    assert contracts.gripper_target(0.0, 0.085) == pytest.approx(0.0425)
    assert contracts.gripper_target(5.0, 0.085) == 0.0  # clipped


def _episode(path, robot, contract, opening):
    meta = EpisodeMeta(task="t", robot=robot, contract=contract)
    with EpisodeWriter(path, meta) as w:
        for i in range(3):
            w.add_step(i * 100_000_000, np.zeros((8, 8, 3), np.uint8), [0.3, 0.0, 0.2, opening], [0, 0, 0, -1])
        w.close(success=True)
    return path


def test_episodes_of_the_first_contract_are_converted_or_refused(tmp_path):
    old = read_episode(_episode(tmp_path / "mock.mcap", "mock-xarm6", 1, 0.05))
    np.testing.assert_allclose(old.proprio[:, 3], 0.5, atol=1e-6)  # metres -> Meta-World's unit
    assert old.meta.contract == contracts.CONTRACT_VERSION and any("converted" in p for p in old.problems)
    sim = read_episode(_episode(tmp_path / "sim.mcap", "metaworld-sawyer", 1, 0.7))
    np.testing.assert_allclose(sim.proprio[:, 3], 0.7, atol=1e-6)  # Meta-World's unit all along
    assert sim.problems == []
    new = read_episode(_episode(tmp_path / "new.mcap", "mock-xarm6", contracts.CONTRACT_VERSION, 0.5))
    np.testing.assert_allclose(new.proprio[:, 3], 0.5, atol=1e-6)
    assert new.problems == []
    with pytest.raises(EpisodeError, match="newer kit"):
        read_episode(_episode(tmp_path / "future.mcap", "mock-xarm6", contracts.CONTRACT_VERSION + 1, 0.5))
