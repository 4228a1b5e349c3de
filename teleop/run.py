"""A recording session from start to end: signals, robot, camera, keys, the session itself and its summary line."""

from __future__ import annotations

import sys
from dataclasses import dataclass

from deploy.session import end_like_ctrl_c
from fame.errors import ConfigError
from teleop.record import RecordConfig, Screen, Session, SessionStats, record_expert, record_keyboard


@dataclass(frozen=True)
class RecordSetup:
    """What a session records with: the robot, the camera and its frame size, and who commands the arm."""

    robot: str = "mock"  # mock | xarm
    ip: str | None = None  # the xArm controller's address
    camera: str = "mock"  # mock[:NAME] | opencv:N | opencv:PATH | realsense[:SERIAL]
    size: tuple[int, int] = (320, 240)  # camera frames, (width, height)
    expert: str | None = None  # "scripted" (mock only), else the keyboard
    keys: str = "auto"  # the keyboard: auto | terminal | desktop


def record(cfg: RecordConfig, setup: RecordSetup = RecordSetup()) -> SessionStats:
    """Record cfg.episodes episodes as `setup` says; every finished episode is kept whatever ends the session."""
    from deploy.camera import make_camera
    from deploy.factory import make_robot

    if setup.expert and setup.robot != "mock":
        raise ConfigError("--expert scripted needs --robot mock (it reads the simulation's privileged state)")
    end_like_ctrl_c()
    arm = make_robot(setup.robot, setup.ip, realtime=setup.expert is None)
    width, height = setup.size
    with arm, make_camera(setup.camera, robot=arm, width=width, height=height) as cam:
        if setup.expert:
            return record_expert(Session(arm, cam, cfg, Screen(None, "")))
        from deploy.keys import open_keys
        from teleop.keyboard import HELP, KeyboardConfig, KeyboardTeleop

        source = open_keys(setup.keys)
        try:
            title = f"fame-teleop record: {setup.robot} robot, camera {cam.name}, out {cfg.out}"
            session = Session(arm, cam, cfg, Screen(sys.stdout, title, HELP))
            teleop = KeyboardTeleop(source, KeyboardConfig(rate_hz=cfg.rate_hz, yaw=cfg.loop.yaw))
            return record_keyboard(session, teleop)
        finally:
            source.close()


def summary(stats: SessionStats, out: str) -> str:
    """The line a finished session prints."""
    share = 100 * stats.cpu_seconds / stats.seconds if stats.seconds else 0.0
    return (
        f"recorded {len(stats.kept)} episodes to {out} ({stats.discarded} discarded, {stats.failures} failed of "
        f"{stats.attempts or len(stats.kept)} attempts); {stats.frames} frames in {stats.seconds:.1f} s = "
        f"{stats.fps:.1f} frames/s, CPU {share:.0f}% of one core"
    )
