"""`fame-deploy doctor` on the mock, and the doctor and the control loop driving XArmRobot on the SDK stand-in."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deploy.cli import main
from deploy.doctor import run_doctor
from deploy.kinematics import Kinematics
from deploy.loop import ControlLoop
from deploy.xarm import XArmConfig
from tests.deploy.test_xarm import FakeXArmAPI, Rig, sent

KIN = Kinematics()


@pytest.fixture
def tracking_pose(monkeypatch):
    """The stand-in reports the TCP pose of the joints it was last sent (a perfectly tracking arm), in SDK units."""

    def get_position(self, is_radian=None):
        p, r = KIN.fk(np.asarray(self.q[:6]))
        rpy = Rotation.from_matrix(r).as_euler("xyz")  # the xArm's roll-pitch-yaw: extrinsic x, y, z
        return self._rec("get_position", is_radian=is_radian), [*(1000 * p), *rpy]

    monkeypatch.setattr(FakeXArmAPI, "get_position", get_position)


def test_doctor_on_the_mock_reports_every_check_and_the_timing_table(capsys):
    code = main(["doctor", "--robot", "mock", "--seconds", "0.5", "--move"])
    out = capsys.readouterr().out
    for line in ("[ok] connect", "[ok] FK vs robot TCP", "[ok] hold", "[ok] move", "xArm6 (MuJoCo mock)"):
        assert line in out
    assert "loop timing" in out and "period" in out and "p99 ms" in out
    assert code in (0, 1)  # 1 only when this busy machine made the loop overrun, which the report then says
    assert (code == 0) == ("all checks passed" in out)


def test_doctor_on_the_xarm_stand_in(tracking_pose):
    rig = Rig(KIN)
    report = run_doctor(rig.robot, seconds=0.5, move=True)
    checks = {c.name: c for c in report.checks}
    for name in ("connect", "FK vs robot TCP", "hold", "move", "loop timing"):
        assert checks[name].ok, checks[name].detail
    assert report.ok
    api = rig.api
    assert api.names()[-3:] == ["set_state", "set_mode", "disconnect"]  # state 4, mode 0, then disconnect
    assert api.named("set_state")[-1].args == (4,) and api.named("set_mode")[-1].args == (0,)


def test_loop_on_the_xarm_stand_in_sends_only_capped_servo_commands():
    cfg = XArmConfig(ip="192.0.2.1")
    rig = Rig(KIN, cfg)
    with rig.robot, ControlLoop(rig.robot) as loop:
        for _ in range(20):
            loop.command(np.array([0.02, -0.01, -0.01, 1.0]))  # fast: the caps must engage, never be exceeded
            loop.wait(0.1)
        loop.wait(0.5)
    qs = sent(rig.api)
    times = np.array([c.t for c in rig.api.named("set_servo_angle_j")])
    assert len(qs) > 300
    assert np.min(np.diff(times)) >= 1 / cfg.servo_rate_hz - 1e-9
    tcp = np.array([KIN.fk(q)[0] for q in qs])
    assert np.max(np.linalg.norm(np.diff(tcp, axis=0), axis=1)) <= cfg.max_tcp_step_m + 1e-9
    assert np.max(np.abs(np.diff(np.array(qs), axis=0))) <= cfg.max_joint_step_rad + 1e-9
    assert all(c.kwargs.get("is_radian") is True for c in rig.api.named("set_servo_angle_j"))
    assert rig.api.named("set_state")[-1].args == (4,)
