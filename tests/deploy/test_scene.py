"""The mock scene is stable under random factor values, and the task's privileged state is what the camera sees."""

import mujoco
import numpy as np
import pytest

from deploy.robot import MockConfig, MockRobot
from deploy.scene import CAMERA, SCENE_FACTORS, load_scene, scene_factors
from deploy.task import TARGET, WORKPIECES, PickPlaceTask


@pytest.fixture(scope="module")
def robot():
    r = MockRobot(MockConfig(realtime=False), model=load_scene())
    with r:
        yield r


@pytest.mark.parametrize("seed", [0, 1])
def test_ten_seconds_with_random_factors_stay_stable(robot, seed):
    task = PickPlaceTask(robot)
    layout = task.reset(seed, ood=bool(seed))
    factors = scene_factors(SCENE_FACTORS, seed=seed).bind(robot.model, robot.data)
    values = factors.apply(robot.model, robot.data)
    assert set(values) == set(SCENE_FACTORS)
    rng = np.random.default_rng(seed)
    with robot.lock:
        for _ in range(10):  # random joint targets around home, one per second
            robot.data.ctrl[:6] = robot.model.key("home").qpos[:6] + rng.uniform(-0.3, 0.3, 6)
            robot.advance_to(robot.sim_time + 1.0)
            assert np.all(np.isfinite(robot.data.qpos)) and np.all(np.isfinite(robot.data.qvel))
        assert robot.sim_time == pytest.approx(10.0, abs=0.01)
        assert not any(robot.data.warning[i].number for i in range(len(robot.data.warning)))
    for w in WORKPIECES:  # the arm stayed above them, so they rest where the reset put them, on the table
        p, _ = task.workpiece_pose(w)
        assert p[2] == pytest.approx(0.02, abs=0.003)
        np.testing.assert_allclose(p[:2], layout[w]["xy"], atol=0.002)
    factors.restore(robot.model, robot.data)


def _project(model, data, camera: str, point: np.ndarray, width: int, height: int) -> tuple[int, int]:
    """World point -> pixel (column, row) of a MuJoCo camera (looking along -z, y up)."""
    cam = model.camera(camera).id
    pos, rot = data.cam_xpos[cam], data.cam_xmat[cam].reshape(3, 3)
    local = rot.T @ (point - pos)
    f = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    u = width / 2 + f * local[0] / -local[2]
    v = height / 2 - f * local[1] / -local[2]
    return round(u), round(v)


@pytest.mark.parametrize("ood", [False, True])
def test_privileged_state_is_where_the_camera_sees_the_workpiece(robot, ood):
    task = PickPlaceTask(robot)
    task.reset(3, ood=ood)
    width, height = 160, 120
    renderer = mujoco.Renderer(robot.model, height, width)
    renderer.enable_segmentation_rendering()
    with robot.lock:
        renderer.update_scene(robot.data, CAMERA)
        seg = renderer.render()[..., 0]  # geom ids per pixel
        for name in WORKPIECES:
            p = task.privileged()[name]["position"]
            u, v = _project(robot.model, robot.data, CAMERA, p, width, height)
            assert 0 <= u < width and 0 <= v < height
            assert seg[v, u] == robot.model.geom(name).id, f"{name} is not rendered at its privileged position"
        drawer = task.privileged()["drawer"]["centre"].copy()
        drawer[2] = 0.01  # the drawer's floor
        u, v = _project(robot.model, robot.data, CAMERA, drawer, width, height)
        assert robot.model.geom(seg[v, u]).name == "drawer_bottom"
    renderer.close()


def test_success_needs_the_workpiece_in_the_drawer_and_the_gripper_open(robot):
    task = PickPlaceTask(robot)
    task.reset(4)
    assert not task.success()
    c, _ = task.drawer_box()
    with robot.lock:  # drop the target into the drawer by hand
        adr = robot.model.joint(TARGET).qposadr[0]
        robot.data.qpos[adr : adr + 3] = [c[0], c[1], 0.04]
        robot.advance_to(robot.sim_time + 1.0)
    assert task.in_drawer(TARGET)
    assert task.success()  # home keyframe: gripper open
    with robot.lock:
        robot.data.ctrl[robot.model.actuator("gripper").id] = 0.0
        robot.advance_to(robot.sim_time + 1.0)
    assert not task.success()
