"""The controller simulator itself: the wire format against the SDK's own parsers, the fault schedule, the Unix
socket's hygiene, and the command line."""

from __future__ import annotations

import os
import re
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deploy.xarm import protocol as P
from deploy.xarm.rehearse import FAULTS, ScheduledFault, rehearse
from deploy.xarm.sim import XArmSim, XArmSimConfig, current
from fame.errors import ConfigError, RobotError

# Wall clock (the controller simulator's rates and lifetimes): these run alone, after the parallel part (conftest).
pytestmark = pytest.mark.serial


def test_a_report_packet_reads_back_through_the_sdks_own_structure():
    from xarm.x3.report import ReportDataStructure

    fields = P.ReportFields(
        state=2, mode=1, cmd_count=7, angles=np.array([0.1, -0.4, -0.8, 0.0, 1.2, 0.3, 0.0]),
        pose=np.array([361.8, 0.0, 229.0, np.pi, 0.0, 0.0]), torques=np.arange(7.0), brakes=0xFF, enables=0xFF,
        error=31, warning=11, tcp_offset=np.array([0.0, 0.0, 172.0, 0.0, 0.0, 0.0]), collision_sensitivity=3,
    )  # fmt: skip
    packet = P.report_packet(fields)
    assert len(packet) == P.REPORT_SIZE == int.from_bytes(packet[:4], "big")
    report = ReportDataStructure.create(30002, is_radian=True)
    report.update(packet)
    assert (report.state_mode & 0x0F, report.state_mode >> 4, report.error_code, report.warn_code) == (2, 1, 31, 11)
    assert (report.cmd_num, report.collision_sens, report.robot_axis, report.robot_type) == (7, 3, 6, 6)
    assert np.allclose(report.actual_joint_angle[:6], fields.angles[:6], atol=1e-4)
    assert np.allclose(report.actual_tcp_pose, fields.pose, atol=1e-3)
    assert np.allclose(report.tcp_offset, fields.tcp_offset, atol=1e-4)


def test_frames_split_on_their_length_field_and_replies_echo_the_header():
    a = bytes([0, 5, 0, 3, 0, 1, 13])  # get_state, tid 5, protocol 3
    b = bytes([0, 6, 0, 3, 0, 3, 19, 1, 0])  # set_mode(1), two payload bytes
    frames, rest = P.split_frames(a + b + b[:4])
    assert [(f.tid, f.protocol, f.register, f.payload) for f in frames] == [(5, 3, 13, b""), (6, 3, 19, b"\x01\x00")]
    assert rest == b[:4]
    assert P.reply(frames[0], P.STATUS_WARNING, b"\x02") == bytes([0, 5, 0, 3, 0, 3, 13, 0x20, 2])


def test_fault_specs_parse_or_say_what_is_wrong():
    assert ScheduledFault.parse("error=31@5") == ScheduledFault("error", 31.0, 5.0)
    assert ScheduledFault.parse("estop@2.5") == ScheduledFault("estop", None, 2.5)
    for bad, why in (("error@5", "needs a value"), ("nope=1@2", "unknown kind"), ("stall", "needs a time"),
                     ("delay=x@1", "numbers")):  # fmt: skip
        with pytest.raises(ConfigError, match=why):
            ScheduledFault.parse(bad)
    assert set(FAULTS) >= {"error", "warning", "estop", "gripper", "drop", "stall", "delay"}


def test_the_config_keeps_the_simulator_on_loopback_and_the_sdks_parser_happy():
    for bad, why in (
        (dict(host="0.0.0.0"), "loopback"),
        (dict(transport="udp"), "uds or tcp"),
        (dict(serial="SIMARM"), "digits"),
        (dict(collision_force_n=(1.0, 2.0)), "5 positive"),
    ):
        with pytest.raises(ConfigError, match=why):
            XArmSimConfig(**bad)
    if os.geteuid() != 0:
        with pytest.raises(ConfigError, match="needs root"):
            XArmSimConfig(transport="tcp", control_port=502)
    assert XArmSimConfig().version_string() == "6,6,XI1304000001,AC1300000001,v1.12.0"


def test_scheduled_faults_happen_and_the_simulator_stops_by_itself():
    cfg = dict(transport="tcp", host="127.77.7.7", control_port=20000 + os.getpid() % 20000, lifetime_s=1.0)
    said: list[str] = []
    t0 = time.monotonic()
    faults = [ScheduledFault.parse("warning=11@0.2"), ScheduledFault.parse("error=24@0.4")]
    assert rehearse(XArmSimConfig(**cfg), faults, seconds=None, say=said.append) == 0
    assert 0.9 < time.monotonic() - t0 < 5.0  # the lifetime ended it
    assert any("warning=11 at 0.2 s" in s for s in said) and any("error=24 at 0.4 s" in s for s in said)
    assert current() is None


def test_the_unix_socket_is_cleaned_up_and_a_live_one_is_not_taken_over(tmp_path, monkeypatch):
    monkeypatch.setattr(P, "UDS_PATH", str(tmp_path / "uds_{port}"))
    stale = tmp_path / "uds_502"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))  # a socket file nobody listens on (a crashed simulator's)
    s.close()
    with XArmSim(XArmSimConfig(lifetime_s=30.0)) as sim:
        assert sim.running and (tmp_path / "uds_30002").exists()
        with pytest.raises(RobotError, match="already listens"):
            XArmSim(XArmSimConfig(lifetime_s=30.0), robot=sim.robot)._listen(502, sim._serve_commands)
    assert not list(tmp_path.iterdir())  # sockets removed


def test_the_mock_camera_renders_the_simulators_physics_in_the_same_process(xarm_sim):
    from deploy.camera import make_camera
    from deploy.xarm import XArmConfig, XArmRobot
    from fame.errors import CameraError

    robot = XArmRobot(XArmConfig(ip="192.0.2.1"))
    with pytest.raises(CameraError, match="xarm-sim -- COMMAND"):
        make_camera("mock", robot=robot)
    sim = xarm_sim()
    with make_camera("mock", robot=robot, width=32, height=24) as cam:
        assert cam.robot is sim.robot and cam.read().image.shape == (24, 32, 3)


def test_a_pasted_path_to_the_kits_entry_point_runs_that_command_in_the_simulators_process(tmp_path, capsys):
    # `fame-deploy xarm-sim -- .venv/bin/fame-teleop info DIR`, as a user pastes it: the path's basename is the kit's
    # entry point, looked up by name (deploy/xarm/rehearse.py imports no CLI), and run against the simulator.
    from deploy.cli import main
    from fame.data.episode import EpisodeMeta, EpisodeWriter

    with EpisodeWriter(tmp_path / "episode_0000.mcap", EpisodeMeta(task="reach", robot="xarm6")) as w:
        for i in range(3):
            w.add_step(10**9 + i * 10**8, np.zeros((8, 8, 3), np.uint8), np.zeros(4), np.zeros(4))
    pasted = os.path.relpath(Path(sys.executable).parent / "fame-teleop")
    host, port = f"127.{60 + os.getpid() % 150}.8.8", 20000 + (os.getpid() * 71) % 20000
    rc = main(["xarm-sim", "--transport", "tcp", "--host", host, "--port", str(port), "--", pasted, "info",
               str(tmp_path)])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0 and f"listens on {host}:{port}" in out and "episode_0000.mcap" in out
    with pytest.raises(ConfigError, match=re.escape("after --, e.g. `fame-deploy xarm-sim -- fame-teleop record")):
        rehearse(XArmSimConfig(transport="tcp", host=host, control_port=port), command=["--", "python", "run"])
