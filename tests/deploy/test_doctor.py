"""`fame-deploy doctor` on the mock and on the simulated xArm (the real SDK), and the control loop driving it."""

import numpy as np
import pytest

from deploy.cli import main
from deploy.kinematics import Kinematics
from deploy.loop import ControlLoop
from deploy.xarm import XArmConfig, XArmRobot

KIN = Kinematics()


def test_doctor_on_the_mock_reports_every_check_and_the_timing_table(capsys):
    code = main(["doctor", "--robot", "mock", "--seconds", "0.5", "--move"])
    out = capsys.readouterr().out
    for line in ("[ok] connect", "[ok] FK vs robot TCP", "[ok] hold", "[ok] move", "xArm6 (MuJoCo mock)"):
        assert line in out
    assert "loop timing" in out and "period" in out and "p99 ms" in out
    assert code in (0, 1)  # 1 only when this busy machine made the loop overrun, which the report then says
    assert (code == 0) == ("all checks passed" in out)


def _checks(out: str) -> dict[str, bool]:
    return {line.split("] ")[1].split(":")[0]: line.strip().startswith("[ok]") for line in out.splitlines()
            if line.strip().startswith(("[ok]", "[FAIL]"))}  # fmt: skip


def test_doctor_passes_on_the_simulated_xarm_through_the_real_sdk_at_127_0_0_1(capsys):
    # The SDK's Unix socket (transport uds): `--ip 127.0.0.1` from an unmodified SDK reaches the simulator.
    from deploy.xarm.sim import XArmSim, XArmSimConfig

    with XArmSim(XArmSimConfig(lifetime_s=120.0)) as sim:
        code = main(["doctor", "--robot", "xarm", "--ip", "127.0.0.1", "--seconds", "0.5", "--move"])
        moved = len(sim.servo_log)
    out = capsys.readouterr().out
    checks = _checks(out)
    for name in ("connect", "state", "joint limits", "FK vs robot TCP", "hold", "move"):
        assert checks[name], out
    assert code == (0 if all(checks.values()) else 1)  # only the timing may fail on a loaded machine, and says so
    assert "serial: XI1304000001" in out and "tcp_offset_matches: True" in out
    assert moved > 100 and sim.state == 4  # it streamed servo commands, and left the arm stopped


def test_doctor_offers_to_set_the_controllers_tcp_offset(capsys, xarm_sim):
    sim = xarm_sim(tcp_offset=(0.0,) * 6)  # a controller not set up for the gripper
    assert main(["doctor", "--robot", "xarm", "--ip", sim.address, "--seconds", "0.2"]) == 1
    out = capsys.readouterr().out
    assert not _checks(out)["FK vs robot TCP"] and "--set-tcp-offset" in out
    main(["doctor", "--robot", "xarm", "--ip", sim.address, "--seconds", "0.2", "--set-tcp-offset", "--yes"])
    out = capsys.readouterr().out
    assert _checks(out)["FK vs robot TCP"] and "after setting the controller's TCP offset" in out
    assert sim.tcp_offset[2] == pytest.approx(172.0)


def test_the_loop_on_the_simulated_xarm_sends_only_capped_servo_commands(xarm_sim):
    sim = xarm_sim()
    cfg = XArmConfig(ip=sim.address)
    robot = XArmRobot(cfg, kinematics=KIN)
    with robot, ControlLoop(robot) as loop:
        for _ in range(10):
            loop.command(np.array([0.02, -0.01, -0.01, 1.0]))  # fast: the caps must engage, never be exceeded
            loop.wait(0.1)
        loop.wait(0.3)
        info = robot.info()
    qs = np.array([q for _, q in sim.servo_log])
    assert len(qs) > 150 and sim.error == 0
    tcp = np.array([KIN.fk(q)[0] for q in qs])
    assert np.max(np.linalg.norm(np.diff(tcp, axis=0), axis=1)) <= cfg.max_tcp_step_m + 1e-6
    assert np.max(np.abs(np.diff(qs, axis=0))) <= cfg.max_joint_step_rad + 1e-6
    assert np.linalg.norm(tcp[-1] - tcp[0]) > 0.02  # it went somewhere
    assert sim.state == 4 and info["interventions"]["warnings"] == 0
