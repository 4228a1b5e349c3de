"""The shipped robot files are deploy/model.py's output, and MuJoCo and pinocchio load them."""

import mujoco
import numpy as np
import pinocchio as pin

from deploy import model
from fame.geometry import quat_wxyz, rpy_matrix


def test_shipped_files_are_generated_from_the_parameters():
    assert model.URDF.read_text() == model.urdf(), "run `python -m deploy.model` after editing deploy/model.py"
    assert model.ROBOT_XML.read_text() == model.mjcf(), "run `python -m deploy.model` after editing deploy/model.py"


def test_both_models_have_the_same_joints_and_limits():
    m = mujoco.MjModel.from_xml_path(str(model.ROBOT_XML))
    p = pin.buildModelFromUrdf(str(model.URDF))
    lo = np.array([m.joint(n).range[0] for n in model.JOINT_NAMES])
    hi = np.array([m.joint(n).range[1] for n in model.JOINT_NAMES])
    np.testing.assert_allclose(lo, p.lowerPositionLimit, atol=1e-9)
    np.testing.assert_allclose(hi, p.upperPositionLimit, atol=1e-9)
    np.testing.assert_allclose(m.key("home").qpos[:6], model.HOME)


def test_gripper_opens_to_85_mm_and_closes():
    m = mujoco.MjModel.from_xml_path(str(model.ROBOT_XML))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    tendon = m.tendon("gripper_opening").id
    for target in (0.0, model.GRIPPER_MAX):
        d.ctrl[m.actuator("gripper").id] = target
        for _ in range(1000):
            mujoco.mj_step(m, d)
        assert abs(d.ten_length[tendon] - target) < 1e-3


def test_rpy_to_quat_matches_pinocchio():
    rng = np.random.default_rng(0)
    for _ in range(20):
        rpy = rng.uniform(-np.pi, np.pi, 3)
        q = quat_wxyz(rpy_matrix(*rpy))
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, q)
        np.testing.assert_allclose(r.reshape(3, 3), pin.rpy.rpyToMatrix(*rpy), atol=1e-12)
