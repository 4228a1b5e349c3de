"""Pinocchio's FK equals MuJoCo's TCP site; IK reaches targets near a warm start and fails clearly otherwise."""

import math

import mujoco
import numpy as np
import pytest

from deploy.kinematics import DOWN, IKConfig, Kinematics
from deploy.model import HOME, JOINT_NAMES, ROBOT_XML
from fame.errors import KinematicsError


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


def test_fk_equals_mujoco_tcp_site(kin):
    m = mujoco.MjModel.from_xml_path(str(ROBOT_XML))
    d = mujoco.MjData(m)
    adr = [m.joint(n).qposadr[0] for n in JOINT_NAMES]
    site = m.site("tcp").id
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(kin.lower, kin.upper)
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        p, r = kin.fk(q)
        np.testing.assert_allclose(p, d.site_xpos[site], atol=1e-6)
        rel = r.T @ d.site_xmat[site].reshape(3, 3)
        angle = math.acos(np.clip((np.trace(rel) - 1) / 2, -1, 1))
        assert angle < 1e-6


def test_ik_reaches_targets_near_a_warm_start(kin):
    rng = np.random.default_rng(1)
    for _ in range(200):
        q0 = np.clip(np.array(HOME) + rng.uniform(-0.8, 0.8, 6), kin.lower, kin.upper)
        goal = np.clip(q0 + rng.normal(0, 0.15, 6), kin.lower, kin.upper)
        p, r = kin.fk(goal)
        res = kin.ik(p, r, q0)
        assert res.success, res.message
        p_got, r_got = kin.fk(res.q)
        assert np.linalg.norm(p_got - p) < 1e-3
        rel = r_got.T @ r
        assert math.acos(np.clip((np.trace(rel) - 1) / 2, -1, 1)) < 0.01
        assert kin.within_limits(res.q)


def test_unreachable_target_fails_clearly(kin):
    res = kin.ik(np.array([1.5, 0.0, 0.3]), DOWN, np.array(HOME))
    assert not res.success
    assert "did not converge" in res.message and "mm" in res.message
    with pytest.raises(KinematicsError, match="did not converge"):
        kin.solve(np.array([1.5, 0.0, 0.3]), DOWN, np.array(HOME))


def test_position_only_ik(kin):
    p, _ = kin.fk(np.array(HOME))
    goal = p + np.array([0.03, -0.02, 0.01])
    res = kin.ik(goal, None, np.array(HOME))
    assert res.success and np.linalg.norm(kin.fk(res.q)[0] - goal) < 1e-3


def test_continuous_joint_keeps_to_its_limits_by_changing_winding(kin):
    # Joint 6 starts just below its +2pi limit; the target needs +0.3 rad more: only the other winding reaches it.
    q0 = np.array(HOME)
    q0[5] = kin.upper[5] - 0.1
    goal = q0.copy()
    goal[5] = q0[5] + 0.3 - 2 * math.pi
    p, r = kin.fk(goal)
    res = kin.ik(p, r, q0, IKConfig(max_iterations=200))
    assert res.success, res.message
    assert kin.within_limits(res.q)
    assert abs(res.q[5] - goal[5]) < 1e-3
