"""`fame-teleop info` flags broken episodes instead of crashing; contact sheets; replay on the mock."""

import numpy as np
import pytest

from deploy.camera import MockCamera
from deploy.robot import MockConfig, MockRobot
from deploy.scene import load_scene
from fame.data.episode import EpisodeMeta, EpisodeWriter
from teleop.cli import main
from teleop.record import RecordConfig, Session, record_expert


def _write(path, n=20, rate=10.0, period=None):
    with EpisodeWriter(path, EpisodeMeta(task="t", robot="mock-xarm6", rate_hz=rate)) as w:
        for i in range(n):
            img = np.full((8, 8, 3), i * 10 % 255, np.uint8)
            w.add_step(int(i * (period or 1 / rate) * 1e9), img, np.zeros(4), np.zeros(4))
        w.close(success=True)


def test_info_flags_a_truncated_file_and_a_broken_rate(tmp_path, capsys):
    _write(tmp_path / "episode_0000.mcap")
    _write(tmp_path / "episode_0001.mcap", period=0.2)  # declared 10 Hz, taken at 5 Hz
    _write(tmp_path / "episode_0002.mcap", n=200)
    data = (tmp_path / "episode_0002.mcap").read_bytes()
    (tmp_path / "episode_0002.mcap").write_bytes(data[: len(data) // 2])  # cut mid-file, as a crash would
    (tmp_path / "episode_0003.mcap").write_bytes(b"not an mcap file at all")
    assert main(["info", str(tmp_path), "--sheets"]) == 0
    out = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in out.splitlines() if line.startswith("| episode_")}
    assert rows["episode_0000.mcap"].rstrip().endswith("| ok |")
    assert "differs from the declared 10 Hz" in rows["episode_0001.mcap"]
    assert "incomplete" in rows["episode_0002.mcap"] and "| NO |" in rows["episode_0002.mcap"]
    assert "unreadable" in rows["episode_0003.mcap"]
    assert "4 episodes" in out and "3 with problems" in out
    assert (tmp_path / "contact_sheets" / "episode_0000.png").is_file()
    assert (tmp_path / "contact_sheets" / "episode_0002.png").is_file()  # the intact part of the cut file


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    robot = MockRobot(MockConfig(realtime=False), model=load_scene())
    with robot, MockCamera(robot, width=64, height=48) as camera:
        record_expert(Session(robot, camera, RecordConfig(out=str(out), episodes=1, vary=("table_texture",))))
    return out


def test_replay_reproduces_a_scripted_episode(demos, capsys):
    assert main(["replay", str(demos / "episode_0000.mcap")]) == 0
    out = capsys.readouterr().out
    assert "task success on replay: yes (recorded: True)" in out
    mean = float(out.split("error mean ")[1].split(" mm")[0])
    assert mean < 2.0


def test_contact_sheet_is_a_grid_of_frames(demos):
    import cv2

    from teleop.info import contact_sheet

    png = contact_sheet(demos / "episode_0000.mcap", demos / "sheet.png", frames=12, columns=4)
    img = cv2.imread(str(png))
    assert img.shape == (3 * 48, 4 * 64, 3)
    assert img[:48, :64].std() > 5  # a rendered frame, not a blank tile
