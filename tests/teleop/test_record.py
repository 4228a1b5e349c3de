"""`fame-teleop record` driven through a pseudo-terminal with scripted key presses; interrupts; the xArm path."""

import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from deploy.camera import MockCamera
from deploy.loop import LoopConfig
from deploy.robot import MockConfig, MockRobot
from deploy.xarm import XArmConfig, XArmRobot
from fame.data.episode import read_episode
from fame.errors import FameError
from teleop.keyboard import KeyboardConfig, KeyboardTeleop
from teleop.record import RecordConfig, Session, record_keyboard
from tests.pty_program import PtyProgram

# Wall clock (a terminal driven through a pty at the recorder's rate, the controller simulator): these run
# alone, after the parallel part (conftest).
pytestmark = pytest.mark.serial

RATE = 10.0


def Terminal(out: Path, *extra: str) -> PtyProgram:
    """`fame-teleop record` in a child process whose terminal is a pty we type into."""
    cmd = [sys.executable, "-m", "teleop.cli", "record", "--robot", "mock", "--keys", "terminal", "--out", str(out),
           "--size", "96x72", "--rate", str(RATE), *extra]  # fmt: skip
    return PtyProgram(cmd)


def test_keyboard_recording_through_a_pty(tmp_path):
    term = Terminal(tmp_path, "--episodes", "1", "--task", "pty test", "--factor", "workpiece=steel")
    term.wait_for("state: IDLE")
    term.press("\r")
    term.wait_for("state: RECORDING")
    time.sleep(0.5)
    first, last = term.hold("w", 1.5)
    time.sleep(1.0)
    term.press("\r")
    term.wait_for("state: REVIEW")
    term.press("y")
    assert term.close() == 0
    ep = read_episode(tmp_path / "episode_0000.mcap")
    t = ep.timestamps / 1e9
    duration = t[-1] - t[0]
    assert abs((len(ep) - 1) - duration * RATE) <= 1  # frames match duration x rate within one frame
    moving = np.abs(ep.actions[:, :3]).sum(axis=1) > 0
    hold_end = last + 0.12  # the dead-man switch's repeat hold
    slack = 1.5 / RATE  # a key press reaches an action at the next step
    assert np.all(moving[(t > first + slack) & (t < hold_end - slack)])
    assert not np.any(moving[(t < first - 0.01) | (t > hold_end + slack)])
    assert np.all(ep.actions[moving, 0] > 0) and np.allclose(ep.actions[:, 1:3], 0)  # only +x was commanded
    dx, dy, dz = ep.tcp_pose[-1, :3] - ep.tcp_pose[0, :3]
    assert dx > 0.03 and abs(dy) < 0.005 and abs(dz) < 0.005
    m = ep.meta
    assert (m.task, m.robot, m.rate_hz, m.success, m.complete) == ("pty test", "mock-xarm6", RATE, True, True)
    assert m.factors == {"workpiece": "steel"} and m.camera == "realsense" and m.kit_version
    assert m.extra["source"] == "keyboard" and "layout" in m.extra and m.extra["intrinsics"]
    assert ep.joints is not None and ep.joints.shape == (len(ep), 6)
    screen = term.screen.decode(errors="ignore")
    for text in ("Enter: start/stop recording", "rate", "gripper", "episode"):
        assert text in screen


@pytest.mark.parametrize("choice", ["keep", "discard"])
def test_sigint_mid_episode_keeps_earlier_episodes_and_handles_the_partial_one(tmp_path, choice):
    term = Terminal(tmp_path, "--episodes", "3", "--on-interrupt", choice)
    term.wait_for("state: IDLE")
    term.press("\r")
    term.wait_for("state: RECORDING")
    time.sleep(0.5)
    term.press("\r")
    term.wait_for("state: REVIEW")
    term.press("n")  # a kept failure
    term.wait_for("saved episode_0000.mcap")
    term.press("\r")
    term.wait_for("state: RECORDING")
    term.hold("a", 0.8)
    term.proc.send_signal(signal.SIGINT)
    assert term.close() == 130, f"SIGINT in this test process: {signal.getsignal(signal.SIGINT)}"
    first = read_episode(tmp_path / "episode_0000.mcap")
    assert first.complete and first.meta.success is False and len(first) >= 3
    files = sorted(tmp_path.glob("episode_*.mcap"))
    assert not list((tmp_path / ".partial").glob("*.mcap"))
    if choice == "keep":
        assert len(files) == 2
        partial = read_episode(files[1])
        assert not partial.complete and partial.meta.success is None and len(partial) >= 5
    else:
        assert len(files) == 1
    # Recording again into the same folder continues the numbering.
    again = Terminal(tmp_path, "--episodes", "1")
    again.wait_for("state: IDLE")
    again.press("\r")
    again.wait_for("state: RECORDING")
    time.sleep(0.3)
    again.press("\r")
    again.wait_for("state: REVIEW")
    again.press("y")
    assert again.close() == 0
    assert (tmp_path / f"episode_{len(files):04d}.mcap").is_file()


class ScriptedKeys:
    """Key taps at given times on a clock (a person on a schedule), for the in-process xArm test."""

    def __init__(self, clock, taps: list[tuple[float, str]]) -> None:
        self.clock, self.taps = clock, sorted(taps)

    def poll(self):
        now = self.clock.now()
        due = [(k, "tap") for t, k in self.taps if t <= now]
        self.taps = [(t, k) for t, k in self.taps if t > now]
        return due

    def close(self) -> None:
        pass


def test_keyboard_recording_on_the_simulated_xarm_moves_it_as_keyed(tmp_path):
    # The whole real-arm command line, rehearsed: `fame-deploy xarm-sim -- fame-teleop record --robot xarm ...` in a
    # terminal; the real SDK drives the simulated controller, whose physics the mock camera renders.
    host, port = f"127.{60 + os.getpid() % 150}.9.9", 20000 + (os.getpid() * 137) % 20000
    cmd = [sys.executable, "-m", "deploy.cli", "xarm-sim", "--transport", "tcp", "--host", host, "--port", str(port),
           "--", "fame-teleop", "record", "--robot", "xarm", "--ip", host, "--camera", "mock", "--keys", "terminal",
           "--out", str(tmp_path), "--size", "64x48", "--rate", str(RATE), "--episodes", "1"]  # fmt: skip
    term = PtyProgram(cmd)
    term.wait_for("state: IDLE")
    term.press("\r")
    term.wait_for("state: RECORDING")
    time.sleep(0.3)
    term.hold("w", 1.2)
    term.hold("r", 0.8)
    time.sleep(0.5)
    term.press("\r")
    term.wait_for("state: REVIEW")
    term.press("y")
    assert term.close() == 0
    ep = read_episode(tmp_path / "episode_0000.mcap")
    assert ep.meta.robot == "xarm6" and ep.meta.success is True and ep.meta.complete
    dx, dy, dz = ep.tcp_pose[-1, :3] - ep.tcp_pose[0, :3]  # the controller's TCP pose, recorded as keyed: +x, up
    assert dx > 0.02 and dz > 0.01 and abs(dy) < 0.005
    assert np.all(ep.actions[:, 0] >= 0) and np.any(ep.actions[:, 0] > 0) and np.any(ep.actions[:, 2] > 0)
    assert ep.images.shape[1:] == (48, 64, 3) and ep.images.std() > 1  # rendered frames, not blank ones
    assert ep.joints is not None and np.ptp(ep.joints[:, 1]) > 0.02  # the simulated arm's joints moved


FAULTS = {
    "collision": (lambda sim: sim.raise_error(31), r"C31 \(collision caused abnormal current\)", "recover"),
    "estop": (lambda sim: sim.press_estop(), r"C1 \(the emergency stop button", "release"),
    "gripper": (lambda sim: sim.fault_gripper(23), r"102 .*gripper error 23", "recover"),
    "reports": (lambda sim: sim.stall_reports(), r"no report from the xArm", "resume"),
    "link": (lambda sim: sim.drop_connections(), r"the link to the xArm at .* is down", "reconnect"),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_a_fault_mid_episode_stops_safely_and_loses_no_episode(tmp_path, xarm_sim, fault):
    """One finished episode, then a fault half a second into the next: a safe stop, a message with the code and its
    meaning, the finished episode intact, the current one kept marked incomplete, and recovery where it exists."""
    inject, message, then = FAULTS[fault]
    sim = xarm_sim()
    robot = XArmRobot(XArmConfig(ip=sim.address, report_timeout_s=0.6 if fault == "reports" else 2.0))
    t0 = time.monotonic()
    taps = [(t0 + 0.3, "\r"), (t0 + 1.3, "\r"), (t0 + 1.4, "y"), (t0 + 1.6, "\r")]
    taps += [(t0 + 0.4 + k * 0.05, "w") for k in range(40)]
    cfg = RecordConfig(out=str(tmp_path), episodes=2, rate_hz=RATE, loop=LoopConfig())
    timer = threading.Timer(2.2, inject, (sim,))
    with robot, MockCamera(sim.robot, width=48, height=36) as camera:
        teleop = KeyboardTeleop(ScriptedKeys(robot.clock, taps), KeyboardConfig(clock=robot.clock.now))
        timer.start()
        with pytest.raises(FameError, match=message):
            record_keyboard(Session(robot, camera, cfg), teleop)
        timer.join()
        assert sim.state == 4 or fault == "link"  # the arm stopped (a dropped link cannot be told)
        if then == "release":
            sim.press_estop(False)
        elif then == "resume":
            sim.stall_reports(False)
            time.sleep(0.3)
        if then != "reconnect":
            robot.recover()
            robot.servo(robot.read_state().q)
    finished, current = sorted(tmp_path.glob("episode_*.mcap"))
    first = read_episode(finished, decode_images=False)
    assert first.complete and first.meta.success is True and len(first) >= 5
    partial = read_episode(current, decode_images=False)
    assert not partial.complete and partial.meta.success is None and len(partial) >= 2
    if then == "reconnect":
        again = XArmRobot(XArmConfig(ip=sim.address))
        with again:
            again.servo(again.read_state().q)


def test_an_episode_left_by_a_killed_run_is_kept_not_deleted(tmp_path):
    from fame.data.folder import EpisodeFolder
    from fame.errors import EpisodeError
    from teleop.info import summarise
    from tests.teleop.test_info import _write

    (tmp_path / ".partial").mkdir()
    _write(tmp_path / ".partial" / "episode_0000.mcap", n=100)
    data = (tmp_path / ".partial" / "episode_0000.mcap").read_bytes()
    (tmp_path / ".partial" / "episode_0000.mcap").write_bytes(data[: len(data) // 2])
    with EpisodeFolder(tmp_path) as folder:
        assert folder.next_index() == 0  # kept outside the dataset: it takes no number
        row = summarise(tmp_path / "incomplete" / "episode_0000.mcap")
        assert row.steps > 10 and not row.complete
        with pytest.raises(EpisodeError, match="another process"):
            EpisodeFolder(tmp_path)  # one writer per folder
    EpisodeFolder(tmp_path).close()  # released
    (tmp_path / "file").write_text("")
    with pytest.raises(EpisodeError, match="is a file"):
        EpisodeFolder(tmp_path / "file")


def test_scene_factor_words_are_refused_on_the_mock(tmp_path):
    from fame.errors import ConfigError

    robot = MockRobot(MockConfig(realtime=False))
    with robot, MockCamera(robot, width=32, height=24) as camera, pytest.raises(ConfigError, match="recorded but not"):
        Session(robot, camera, RecordConfig(out=str(tmp_path), factors={"table_texture": "oak"}))


def test_an_out_that_is_a_file_ends_in_a_message_not_a_traceback(tmp_path, capsys):
    from teleop.cli import main

    (tmp_path / "demos").write_text("not a folder")
    args = ["record", "--robot", "mock", "--expert", "scripted", "--size", "32x24", "--out", str(tmp_path / "demos")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "is a file, not a folder of episodes" in err and "Traceback" not in err


def test_the_recorded_proprio_is_the_runners_at_the_frames_stamp(tmp_path):
    """On a wall clock a frame is captured before the state read after it: the recorder stores the proprio at the
    frame's stamp, interpolated as the policy runner does (deploy.runner.proprio_at), not the later reading."""
    from collections import deque
    from dataclasses import replace

    from deploy.camera import Frame
    from deploy.runner import proprio_at

    robot = MockRobot(MockConfig(realtime=False))
    with robot, MockCamera(robot, width=32, height=24) as camera:
        session = Session(robot, camera, RecordConfig(out=str(tmp_path)))
        extra = session.reset_scene()
        s = robot.read_state()
        image = camera.read().image
        p0 = np.asarray(s.tcp_position, float)
        readings = [replace(s, stamp=10.0 + 0.1 * i, tcp_position=p0 + np.array([0.01 * i, 0, 0])) for i in range(4)]
        action = np.array([0.0, 0, 0, -1])
        recorded = []
        for episode in ((0, 1), (2, 3)):  # the second episode starts without the first one's readings
            writer, final = session.folder.open(session.meta(extra, "keyboard"))
            for i in episode:  # each frame captured 25 ms before the reading that follows it
                session.write(writer, Frame(image, readings[i].stamp - 0.025, i), readings[i], action)
            recorded.append(read_episode(session.folder.finish(writer, final, True)).proprio)
        session.close()
    at = proprio_at(deque(readings[:2]), readings[1].stamp - 0.025, s.gripper)
    assert recorded[0][1] == pytest.approx(at) and recorded[0][1][0] == pytest.approx(p0[0] + 0.0075, abs=1e-6)
    assert recorded[1][0] == pytest.approx(readings[2].proprio())  # no reading of the last episode mixed in
