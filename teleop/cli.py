"""`fame-teleop`: record demonstrations (keyboard or scripted expert), replay them on the mock, inspect a folder."""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import json
import logging
import signal
import sys
from pathlib import Path

from fame.cliutil import guarded
from fame.errors import ConfigError


def _factor(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--factor takes NAME=VALUE, got {text!r}")
    name, value = text.split("=", 1)
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value  # a plain word, e.g. table_texture=dark_oak


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--size takes WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from e
    return w, h


def main(argv: list[str] | None = None) -> int:
    from teleop.record import DEFAULT_TASK, RecordConfig

    defaults = RecordConfig(out="")
    ap = argparse.ArgumentParser(prog="fame-teleop", description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record demonstrations into DIR (one episode file per episode)")
    r.add_argument("--robot", choices=["mock", "xarm"], default="mock")
    r.add_argument("--ip", help="the xArm controller's address")
    r.add_argument("--camera", default="mock", help="mock[:NAME] | opencv:N | opencv:PATH | realsense[:SERIAL]")
    r.add_argument("--size", type=_size, default=(320, 240), help="camera frame size WIDTHxHEIGHT (default 320x240)")
    r.add_argument("--out", required=True)
    r.add_argument("--episodes", type=int, default=defaults.episodes)
    r.add_argument("--task", default=DEFAULT_TASK)
    r.add_argument("--factor", type=_factor, action="append", default=[], metavar="NAME=VALUE",
                   help="a value recorded in each episode's metadata (the mock applies JSON objects)")  # fmt: skip
    r.add_argument("--vary", nargs="+", default=[],
                   help="mock: scene factors drawn per episode (camera_pose, table_texture, lighting)")  # fmt: skip
    r.add_argument("--split", choices=["train", "eval"], default="train", help="which range --vary draws from")
    r.add_argument("--ood", action="store_true", help="mock: workpieces outside the training region, drawer shifted")
    r.add_argument("--expert", choices=["scripted"], help="the scripted expert instead of the keyboard (mock only)")
    r.add_argument("--keys", choices=["auto", "terminal", "desktop"], default="auto")
    r.add_argument("--rate", type=float, default=defaults.rate_hz, help="recording rate, Hz")
    r.add_argument("--yaw", action="store_true", help="actions carry a fifth entry, a TCP yaw change (keys q/e)")
    r.add_argument("--max-seconds", type=float, default=defaults.max_seconds)
    r.add_argument("--on-interrupt", choices=["keep", "discard"], default=None,
                   help="Ctrl-C or an error mid-episode: keep it (closed, marked incomplete; the keyboard's default) "
                   "or delete it (the expert's default)")  # fmt: skip
    r.add_argument("--seed", type=int, default=None, help="for reproducible layouts and factor draws (default: random)")
    r.add_argument("--calibration", help="a calibration JSON file to store in each episode's metadata")
    p = sub.add_parser("replay", help="re-execute an episode's actions on the mock; report tracking and success")
    p.add_argument("episode")
    p.add_argument("--robot", choices=["mock"], default="mock")
    i = sub.add_parser("info", help="a table of a folder's episodes and the problems found; --sheets writes PNGs")
    i.add_argument("folder")
    i.add_argument("--sheets", action="store_true", help="write a contact sheet per episode to FOLDER/contact_sheets")
    a = ap.parse_args(argv)
    with contextlib.suppress(AttributeError, OSError, ValueError):  # no real stderr (captured): no dumps
        faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 PID` shows where a session is stuck
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    return guarded("fame-teleop", lambda: _run(a), "interrupted; every finished episode is saved")


def _run(a: argparse.Namespace) -> int:
    if a.command == "info":
        from teleop.info import contact_sheet, format_table, summarise_folder

        rows = summarise_folder(a.folder)
        print(format_table(rows))
        if a.sheets:
            for row in rows:
                if row.steps:
                    out = Path(a.folder) / "contact_sheets" / (Path(row.name).stem + ".png")
                    print("wrote", contact_sheet(Path(a.folder) / row.name, out))
        return 0
    if a.command == "replay":
        from deploy.robot import MockConfig, MockRobot
        from deploy.scene import load_scene
        from teleop.replay import replay

        robot = MockRobot(MockConfig(realtime=False), model=load_scene())
        with robot:
            result = replay(a.episode, robot)
        print(result.text())
        return 0 if result.success or result.recorded_success is not True else 1
    return _record(a)


def _record(a: argparse.Namespace) -> int:
    from deploy.camera import make_camera
    from deploy.cli import make_robot
    from deploy.loop import LoopConfig
    from teleop.record import RecordConfig, Screen, Session, record_expert, record_keyboard

    if a.expert and a.robot != "mock":
        raise ConfigError("--expert scripted needs --robot mock (it reads the simulation's privileged state)")
    calibration = json.loads(Path(a.calibration).read_text()) if a.calibration else None
    cfg = RecordConfig(
        out=a.out,
        episodes=a.episodes,
        task=a.task,
        rate_hz=a.rate,
        max_seconds=a.max_seconds,
        on_interrupt=a.on_interrupt or ("discard" if a.expert else "keep"),
        factors=dict(a.factor),
        vary=tuple(a.vary),
        split=a.split,
        ood=a.ood,
        seed=a.seed,
        calibration=calibration,
        loop=LoopConfig(yaw=a.yaw),
    )

    def as_interrupt(signum, frame):  # a closed SSH session or a kill: the same clean ending as Ctrl-C
        raise KeyboardInterrupt

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, as_interrupt)
    # Ctrl-C must interrupt even when this process was started with SIGINT ignored (a background job of a script,
    # or a parent that ignores it): Python then installs no handler of its own.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    robot = make_robot(a.robot, a.ip, realtime=a.expert is None)
    width, height = a.size
    with robot, make_camera(a.camera, robot=robot, width=width, height=height) as camera:
        if a.expert:
            session = Session(robot, camera, cfg, Screen(None, ""))
            stats = record_expert(session)
        else:
            from teleop.keyboard import KeyboardConfig, KeyboardTeleop, open_keys

            keys = open_keys(a.keys)
            try:
                title = f"fame-teleop record: {a.robot} robot, camera {camera.name}, out {a.out}"
                session = Session(robot, camera, cfg, Screen(sys.stdout, title))
                teleop = KeyboardTeleop(keys, KeyboardConfig(rate_hz=a.rate, yaw=a.yaw))
                stats = record_keyboard(session, teleop)
            finally:
                keys.close()
    share = 100 * stats.cpu_seconds / stats.seconds if stats.seconds else 0.0
    print(
        f"recorded {len(stats.kept)} episodes to {a.out} ({stats.discarded} discarded, {stats.failures} failed of "
        f"{stats.attempts or len(stats.kept)} attempts); {stats.frames} frames in {stats.seconds:.1f} s = "
        f"{stats.fps:.1f} frames/s, CPU {share:.0f}% of one core"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
