"""What each `fame-calib` command does, from a robot and camera named on the command line to the files it writes."""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from calib.board import BoardDetector, BoardSpec, Detection, draw_detection
from calib.calibration import Calibration
from calib.handeye import Sample
from calib.intrinsics import (
    CaptureStatus,
    Intrinsics,
    IntrinsicsConfig,
    calibrate,
    capture_views,
    compare,
    format_comparison,
    views_from_folder,
)
from calib.procedures import CheckConfig, CheckResult, HandEyeConfig, camera_intrinsics, check, format_methods, handeye
from deploy.camera import Camera, make_camera
from deploy.robot import MockRobot, Robot
from fame.errors import CalibrationError, ConfigError

INTRINSICS_KIND = "fame-intrinsics"


@dataclass(frozen=True)
class CameraSetup:
    """The camera a command uses: its spec (deploy.camera's forms) and frame size."""

    spec: str = "mock"
    size: tuple[int, int] = (640, 480)


def _mock_camera_name(spec: str, default: str) -> str | None:
    """The scene camera of a mock spec ('mock' -> default, 'mock:NAME' -> NAME); None for a real camera."""
    kind, _, name = spec.partition(":")
    return (name or default) if kind == "mock" else None


def _board_mount(mount: str) -> str:
    return "gripper" if mount == "eye-to-hand" else "table"


def _printer(stream: TextIO | None) -> Callable[[str], None]:
    return (lambda s: None) if stream is None else (lambda s: print(s, file=stream, flush=True))


# ---------------------------------------------------------------------------------------------------- intrinsics
def intrinsics_command(
    camera: CameraSetup,
    board: BoardSpec,
    out: str | Path,
    cfg: IntrinsicsConfig | None = None,
    from_dir: str | Path | None = None,
    preview: str | Path | None = None,
    seed: int = 0,
    stream: TextIO | None = None,
) -> Intrinsics:
    """Calibrate a camera's intrinsics from live views (on the mock, the board is shown to it from many places) or
    from a folder of images, compare them with the camera's own where it has some, and write camera.json."""
    cfg = cfg or IntrinsicsConfig()
    detector = BoardDetector(board)
    say = _printer(stream)
    factory: dict[str, Any] | None = None
    info: dict[str, Any] = {}
    if from_dir is not None:
        views, size, n = views_from_folder(from_dir, detector)
        source = f"{n} images in {from_dir}"
        say(f"{len(views)} of {n} images show the board")
    else:
        views, size, factory, info = _live_views(camera, board, detector, cfg, preview, seed, stream)
        source = f"live capture from {camera.spec}"
    intr = calibrate(views, size, cfg, source)
    if factory:
        diff = compare(intr, Intrinsics.from_dict(factory))
        intr.extra = {"factory": factory, "factory_difference": diff}
        say(format_comparison(diff))
    doc = {
        "kind": INTRINSICS_KIND,
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "intrinsics": intr.to_dict(),
        "board": board.to_dict(),
        "camera": {"spec": camera.spec, **info},
    }
    _write_json(out, doc)
    say(
        f"fx {intr.fx:.2f} fy {intr.fy:.2f} cx {intr.cx:.2f} cy {intr.cy:.2f} px, distortion "
        f"{np.round(intr.dist, 4).tolist()}, RMS {intr.rms:.3f} px over {intr.views} views "
        f"({100 * (intr.coverage or 0):.0f} % of the image covered); written to {out}"
    )
    return intr


def _live_views(
    camera: CameraSetup,
    board: BoardSpec,
    detector: BoardDetector,
    cfg: IntrinsicsConfig,
    preview: str | Path | None,
    seed: int,
    stream: TextIO | None,
) -> tuple[list[Detection], tuple[int, int], dict[str, Any] | None, dict[str, Any]]:
    """Capture views live; (views, size, the camera's own intrinsics, its info)."""
    from calib.mock import BoardWaver, calibration_robot

    w, h = camera.size
    name = _mock_camera_name(camera.spec, "realsense")
    if preview is not None:
        Path(preview).parent.mkdir(parents=True, exist_ok=True)
    robot = None
    if name is not None:
        robot = calibration_robot(board, "free")
        robot.connect()
        cam: Camera = make_camera(camera.spec if ":" in camera.spec else f"mock:{name}", robot, w, h)
        waver = BoardWaver(robot, name, seed)
    else:
        cam = make_camera(camera.spec, width=w, height=h)
        waver = None

    def read() -> np.ndarray:
        if waver is not None:
            waver()  # the mock's stand-in for a person moving the board
        return cam.read().image

    def show(status: CaptureStatus, image: np.ndarray, det: Detection | None) -> None:
        if stream is not None:
            stream.write("\r" + status.line(cfg)[:150].ljust(150))
            stream.flush()
        if preview is not None and (status.message == "kept" or status.frames % 10 == 1):
            picture = draw_detection(image, det)
            cv2.putText(picture, status.line(cfg)[:70], (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
            cv2.imwrite(str(preview), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))

    try:
        with cam:
            if stream is not None and waver is None:
                where = f" (preview: {preview})" if preview else ""
                print(f"show the board to {camera.spec}: whole, tilted, near and far, into the corners; "
                      f"{cfg.views} views are kept{where}", file=stream)  # fmt: skip
            views, size = capture_views(read, detector, cfg, show, max_frames=cfg.views * 8 if waver else None)
            info = {k: v for k, v in cam.info().items() if k != "intrinsics"}
            factory = cam.info().get("intrinsics")
    finally:
        if stream is not None:
            stream.write("\n")
        if robot is not None:
            robot.disconnect()
    return views, size, factory, info


# ---------------------------------------------------------------------------------------------------- hand-eye
def _robot_and_camera(
    robot_kind: str, ip: str | None, camera: CameraSetup, board: BoardSpec, mount: str, factors: dict | None = None
) -> tuple[Robot, Camera, str | None]:
    """The robot (the mock carries the board as the mount says) and the camera; the mock camera's scene name."""
    from deploy.factory import make_robot

    default = "realsense" if mount == "eye-to-hand" else "wrist"
    name = _mock_camera_name(camera.spec, default)
    w, h = camera.size
    if robot_kind == "mock":
        from calib.mock import calibration_robot

        robot: Robot = calibration_robot(board, _board_mount(mount))
        if factors:
            _apply_mock_factors(robot, factors)
        cam = make_camera(f"mock:{name}" if name else camera.spec, robot, w, h)
    else:
        if factors:
            raise ConfigError("--factor changes the mock's scene; on a real arm, change the scene itself")
        robot = make_robot(robot_kind, ip)
        cam = make_camera(camera.spec, width=w, height=h)
    return robot, cam, name


def _apply_mock_factors(robot: MockRobot, factors: dict[str, Any]) -> None:
    """Scene factor values (JSON objects, e.g. camera_pose) applied to the mock before a calibration or check."""
    from deploy.scene import scene_factors

    for k, v in factors.items():
        if not isinstance(v, dict):
            raise ConfigError(f"--factor {k}: give the value as JSON, e.g. camera_pose='{{\"azimuth_deg\": 3}}'")
    fs = scene_factors(list(factors)).bind(robot.model, robot.data)
    fs.apply(robot.model, robot.data, factors)


def handeye_command(
    robot_kind: str,
    ip: str | None,
    camera: CameraSetup,
    board: BoardSpec,
    out: str | Path,
    cfg: HandEyeConfig | None = None,
    intrinsics: str | Path | None = None,
    manual: bool = False,
    factors: dict[str, Any] | None = None,
    stream: TextIO | None = None,
    confirm: Callable[[str], bool] | None = None,
) -> Calibration:
    """Calibrate where the camera is (eye-to-hand: in the base frame; eye-in-hand: on the hand) and write
    calibration.json; nothing is written when it fails. A real arm moves only after `confirm` says yes (None: no
    question, for scripts that asked already)."""
    from calib.calibration import load_intrinsics
    from calib.procedures import mock_start

    cfg = cfg or HandEyeConfig()
    say = _printer(stream)
    given = load_intrinsics(intrinsics) if intrinsics else None
    robot, cam, name = _robot_and_camera(robot_kind, ip, camera, board, cfg.mount, factors)
    if manual and robot_kind == "mock":
        raise ConfigError("--manual is for a real arm a person moves by hand; on the mock the arm moves itself")
    ask = (lambda q: input(q)) if manual else None

    def progress(i: int, image: np.ndarray, s: Sample | None, msg: str) -> None:
        say(f"  pose {i + 1:2d}: {msg}")

    if confirm is not None and not manual and not isinstance(robot, MockRobot):
        t = cfg.poses.translation_m
        question = (
            f"the arm will visit {cfg.poses.views + 1} poses within +-{100 * t[0]:g}/{100 * t[1]:g}/{100 * t[2]:g} cm "
            f"and {cfg.poses.rotation_deg:g} deg of where it is now, inside the safety box; keep the space clear and "
            "a hand on the emergency stop. Move it?"
        )
        if not confirm(question):
            raise CalibrationError("not confirmed: the arm did not move and nothing was written")
    with robot, cam:
        intr = camera_intrinsics(cam, given)
        start = mock_start(robot, name, cfg.mount) if isinstance(robot, MockRobot) else None
        if not manual:
            say(f"visiting {cfg.poses.views + 1} poses through the control loop ({cfg.mount}); Ctrl-C stops the arm")
        cal = handeye(robot, cam, intr, board, cfg, start=start, on_view=progress, ask=ask)
    cal.camera["spec"] = camera.spec if name is None else f"mock:{name}"
    cal.save(out)
    say(format_methods(cal))
    say(
        f"kept {cal.method}: {cal.residuals['reprojection_px']:.3f} px through the chain, board mount spread "
        f"{cal.residuals['spread_mm']:.2f} mm / {cal.residuals['spread_deg']:.3f} deg over "
        f"{cal.residuals['views']} views; written to {out}"
    )
    return cal


# ---------------------------------------------------------------------------------------------------- check
def check_command(
    calibration: str | Path,
    robot_kind: str,
    ip: str | None,
    camera_spec: str | None = None,
    cfg: CheckConfig | None = None,
    overlay: str | Path | None = None,
    factors: dict[str, Any] | None = None,
    json_out: str | Path | None = None,
    stream: TextIO | None = None,
) -> CheckResult:
    """Revisit some of a calibration's poses and say how far the camera moved since; writes the overlay picture."""
    cal = Calibration.load(calibration)
    say = _printer(stream)
    spec = camera_spec or cal.camera.get("spec") or "mock"
    camera = CameraSetup(spec, (cal.intrinsics.width, cal.intrinsics.height))
    if overlay is None:
        overlay = Path(calibration).with_name(Path(calibration).stem + "_check.png")
    robot, cam, _ = _robot_and_camera(robot_kind, ip, camera, cal.board, cal.mount, factors)
    with robot, cam:
        result = check(robot, cam, cal, cfg, overlay, lambda i, im, s, msg: say(f"  pose {i + 1}: {msg}"))
    say(("WARNING: " if result.moved else "") + result.message())
    say(f"overlay (base and TCP axes through the calibration): {result.overlay}")
    if json_out:
        _write_json(json_out, result.to_dict())
    return result


def _write_json(path: str | Path, doc: dict[str, Any]) -> None:
    path = Path(path)
    if path.suffix.lower() != ".json":
        raise CalibrationError(f"--out {path}: write a .json file")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)
