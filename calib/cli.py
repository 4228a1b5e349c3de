"""`fame-calib`: the calibration board, camera intrinsics, hand-eye calibration and the drift check (parsing only)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import fame.startup  # noqa: F401  (first of the kit: Ctrl-C while the command starts ends it quietly)
from calib.board import BoardSpec, parse_squares
from calib.collect import SettleConfig
from calib.intrinsics import IntrinsicsConfig
from calib.poses import PoseSetConfig
from calib.procedures import CheckConfig, HandEyeConfig
from fame.cliutil import guarded


def _factor(text: str) -> tuple[str, object]:
    name, eq, value = text.partition("=")
    if not eq:
        raise argparse.ArgumentTypeError(f"--factor takes NAME=JSON, got {text!r}")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"--factor {name}: the value is not JSON ({e})") from None


def _json_out(path: str) -> str:
    if Path(path).suffix.lower() != ".json":
        raise argparse.ArgumentTypeError(f"{path}: the result is a .json file")
    return path


def main(argv: list[str] | None = None) -> int:
    """`fame-calib`'s entry point; returns the exit status."""
    from deploy.factory import ROBOTS

    ap = argparse.ArgumentParser(prog="fame-calib", description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    d = BoardSpec()
    b = sub.add_parser("board", help="a printable ChArUco board at true scale (and its board JSON)")
    b.add_argument("--out", required=True, help="board.pdf or board.png; board.json is written beside it")
    b.add_argument("--squares", default=f"{d.squares[0]}x{d.squares[1]}", help="columns x rows (default %(default)s)")
    b.add_argument("--square-mm", type=float, default=d.square_mm)
    b.add_argument("--marker-mm", type=float, default=d.marker_mm)
    b.add_argument("--dictionary", default=d.dictionary, help="an OpenCV ArUco dictionary (default %(default)s)")
    b.add_argument("--dpi", type=int, default=300, help="PNG resolution; a PDF is vector-exact at any size")

    def board_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--board", help="the board JSON `fame-calib board` wrote (default: the kit's 7x5 board)")

    def camera_args(p: argparse.ArgumentParser, default: str | None = "mock") -> None:
        p.add_argument("--camera", default=default, help="mock[:NAME] | opencv:N | opencv:PATH | realsense[:SERIAL]")
        p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"), help="frame size")

    ic = IntrinsicsConfig()
    i = sub.add_parser("intrinsics", help="camera intrinsics from ChArUco views (live, or a folder of images)")
    camera_args(i)
    board_arg(i)
    i.add_argument("--from", dest="from_dir", metavar="DIR", help="calibrate from the images in DIR instead")
    i.add_argument("--views", type=int, default=ic.views, help="views a live capture keeps (default %(default)s)")
    i.add_argument("--min-views", type=int, default=ic.min_views)
    i.add_argument("--max-rms", type=float, default=ic.max_rms, help="px; a higher reprojection error is refused")
    i.add_argument("--tangential", action="store_true", help="also estimate tangential distortion (p1, p2)")
    i.add_argument("--preview", help="a picture of the current view, rewritten as it goes (open it in a viewer)")
    i.add_argument("--seed", type=int, default=0, help="mock: where the board is shown")
    i.add_argument("--out", required=True, type=_json_out, help="camera.json")

    pc, hc = PoseSetConfig(), HandEyeConfig()
    h = sub.add_parser("handeye", help="camera-to-robot calibration: the arm shows the board (or the camera) around")
    h.add_argument("--robot", choices=ROBOTS, default="mock")
    h.add_argument("--ip", help="the xArm controller's address")
    camera_args(h)
    board_arg(h)
    h.add_argument("--mount", choices=("eye-to-hand", "eye-in-hand"), default=hc.mount,
                   help="eye-to-hand: fixed camera, board on the gripper; eye-in-hand: camera on the gripper, "
                   "board on the table")  # fmt: skip
    h.add_argument("--intrinsics", help="camera.json from `fame-calib intrinsics` (default: the camera's own)")
    h.add_argument("--views", type=int, default=pc.views, help="poses generated (default %(default)s)")
    h.add_argument("--min-views", type=int, default=pc.min_views)
    h.add_argument("--rotation", type=float, default=pc.rotation_deg, help="deg, the largest tilt from the start")
    h.add_argument("--translation", type=float, nargs=3, default=pc.translation_m, metavar=("X", "Y", "Z"),
                   help="m, the poses' range around the start")  # fmt: skip
    h.add_argument("--seed", type=int, default=pc.seed)
    h.add_argument("--factor", type=_factor, action="append", default=[], metavar="NAME=JSON",
                   help="mock: a scene factor applied first (e.g. camera_pose: a moved camera)")  # fmt: skip
    h.add_argument("--manual", action="store_true", help="xarm: move the arm by hand (manual mode), Enter per pose")
    h.add_argument("--yes", action="store_true", help="xarm: move without asking first")
    h.add_argument("--out", required=True, type=_json_out, help="calibration.json")

    cc = CheckConfig()
    c = sub.add_parser("check", help="has the camera moved since calibration? (and an overlay picture)")
    c.add_argument("--calibration", required=True, help="calibration.json from `fame-calib handeye`")
    c.add_argument("--robot", choices=ROBOTS, default="mock")
    c.add_argument("--ip", help="the xArm controller's address")
    c.add_argument("--camera", help="default: the calibration's camera")
    c.add_argument("--poses", type=int, default=cc.poses, help="calibration poses revisited (default %(default)s)")
    c.add_argument("--warn-mm", type=float, default=cc.warn_mm)
    c.add_argument("--warn-deg", type=float, default=cc.warn_deg)
    c.add_argument("--overlay", help="the overlay picture (default: beside the calibration, *_check.png)")
    c.add_argument("--factor", type=_factor, action="append", default=[], metavar="NAME=JSON",
                   help="mock: a scene factor applied first, e.g. camera_pose='{\"azimuth_deg\": 3, "
                   "\"elevation_deg\": 0, \"radius_frac\": 0}'")  # fmt: skip
    c.add_argument("--json", help="write the result as JSON here")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    return guarded("fame-calib", lambda: _run(a), "interrupted (the robot was stopped; nothing written)")


def _run(a: argparse.Namespace) -> int:
    from calib import commands

    if a.command == "board":
        from calib.printable import write_board

        board = BoardSpec(parse_squares(a.squares), a.square_mm, a.marker_mm, a.dictionary)
        page, js = write_board(board, a.out, a.dpi)
        print(f"{board.label()}\nwritten to {page} (print at 100 %, check the 50 mm bar) and {js}")
        return 0
    if a.command == "intrinsics":
        cfg = IntrinsicsConfig(views=a.views, min_views=a.min_views, max_rms=a.max_rms, tangential=a.tangential)
        camera = commands.CameraSetup(a.camera, tuple(a.size))
        board = BoardSpec.load(a.board)
        commands.intrinsics_command(camera, board, a.out, cfg, a.from_dir, a.preview, a.seed, sys.stderr)
        return 0
    if a.command == "handeye":
        poses = PoseSetConfig(views=a.views, min_views=a.min_views, rotation_deg=a.rotation,
                              translation_m=tuple(a.translation), seed=a.seed)  # fmt: skip
        cfg = HandEyeConfig(mount=a.mount, poses=poses, settle=SettleConfig())
        camera = commands.CameraSetup(a.camera, tuple(a.size))
        confirm = None if a.yes else (lambda q: input(f"{q} [y/N] ").strip().lower() in ("y", "yes"))
        commands.handeye_command(a.robot, a.ip, camera, BoardSpec.load(a.board), a.out, cfg, a.intrinsics, a.manual,
                                 dict(a.factor), sys.stderr, confirm)  # fmt: skip
        return 0
    if a.command == "check":
        cfg = CheckConfig(poses=a.poses, warn_mm=a.warn_mm, warn_deg=a.warn_deg)
        result = commands.check_command(a.calibration, a.robot, a.ip, a.camera, cfg, a.overlay, dict(a.factor),
                                        a.json, sys.stderr)  # fmt: skip
        return 1 if result.moved else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
