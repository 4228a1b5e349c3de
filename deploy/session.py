"""A session on the arm: robot, camera, control loop, the episode folder and the mock's scene, shared by recording
(teleop) and policy runs (deploy.run); each episode is written through the shared episode folder, nothing lost."""

from __future__ import annotations

import json
import logging
import math
import signal
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

import fame
from deploy.camera import Camera, Frame
from deploy.loop import ControlLoop, LoopConfig
from deploy.proprio import proprio_at
from deploy.robot import MockRobot, Robot, RobotState
from deploy.safety import SafetyConfig
from deploy.scene import SCENE_FACTORS, scene_factors
from deploy.task import STATE_NAMES, STATE_SOURCE, PickPlaceTask
from fame.contracts import POLICY_RATE_HZ
from fame.data.episode import EpisodeMeta, EpisodeWriter
from fame.data.folder import EpisodeFolder
from fame.errors import ConfigError
from fame.factors.camera import camera_pose_values
from fame.geometry import pose7

log = logging.getLogger(__name__)
DEFAULT_TASK = "pick up the workpiece and place it in the drawer"  # the mock task's instruction


def load_calibration(path: str | None, option: str = "--calibration") -> dict[str, Any] | None:
    """A calibration.json from `fame-calib handeye` (stored in each episode), or None without a path."""
    if not path:
        return None
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{option} {path}: cannot read it as JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("kind") != "fame-calibration":
        raise ConfigError(f"{option} {path}: not a calibration.json from `fame-calib handeye` (its kind is missing)")
    return doc


def camera_look_at(camera_to_base: np.ndarray, safety: SafetyConfig | None = None) -> np.ndarray:
    """The point (3,) a fixed camera's pose factor turns about: on its optical axis (the z column of T_base_cam,
    OpenCV axes), nearest the middle of the safety box. The mock's camera_pose factor turns about a look-at point too;
    a real camera has none, so the kit takes the point of the workspace the camera looks through."""
    box = safety or SafetyConfig()
    centre = (np.asarray(box.workspace_min) + np.asarray(box.workspace_max)) / 2
    t = np.asarray(camera_to_base, float)
    p, z = t[:3, 3], t[:3, 2]
    return p + max(0.0, float((centre - p) @ z)) * z


def measured_camera_pose(calibration: dict[str, Any], reference: dict[str, Any]) -> dict[str, Any]:
    """A session's camera_pose factor measured from its calibration against a reference calibration (both the JSON
    `fame-calib handeye` writes, eye-to-hand): the mock factor's fields (azimuth_deg, elevation_deg, radius_frac,
    target) and the camera's displacement (mm) and rotation (deg) since the reference."""
    try:
        now = np.asarray(calibration["camera_to_base"], float).reshape(4, 4)
        ref = np.asarray(reference["camera_to_base"], float).reshape(4, 4)
    except (KeyError, TypeError, ValueError):
        raise ConfigError(
            "a camera-pose factor is measured between two eye-to-hand calibrations (camera_to_base): give the "
            "calibration.json files `fame-calib handeye --mount eye-to-hand` wrote"
        ) from None
    values = camera_pose_values(ref[:3, 3], now[:3, 3], camera_look_at(ref))
    cos = np.clip((np.trace(ref[:3, :3].T @ now[:3, :3]) - 1) / 2, -1.0, 1.0)
    values["displacement_mm"] = 1000 * float(np.linalg.norm(now[:3, 3] - ref[:3, 3]))
    values["rotation_deg"] = float(np.degrees(np.arccos(cos)))
    values["source"] = "calibration"
    return values


def end_like_ctrl_c() -> None:
    """SIGTERM and SIGHUP (a kill, a closed SSH session) end the session as Ctrl-C does; Ctrl-C works even when this
    process was started with SIGINT ignored (a script's background job), where Python installs no handler."""

    def as_interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, as_interrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)


@dataclass
class SessionConfig:
    """A session on the arm: where episodes go, how many, at what rate, the mock's scene, and what to do with an
    interrupted episode."""

    out: str
    episodes: int = 1
    task: str = DEFAULT_TASK
    rate_hz: float = POLICY_RATE_HZ
    max_seconds: float = 120.0  # an episode longer than this stops (and, for the expert, counts as a failure)
    on_interrupt: str = "keep"  # keep: close the unfinished episode, marked incomplete | discard: delete it
    factors: dict[str, Any] = field(default_factory=dict)  # given on the command line: recorded (mock: applied)
    vary: tuple[str, ...] = ()  # mock only: scene factors drawn afresh for every episode
    # Mock: each episode varies a random subset of `vary` whose size is drawn from these (the paper's D_multi:
    # "any subset of i factors vary simultaneously, with i in {2,3,4,K}"); empty: every factor in `vary`.
    vary_sizes: tuple[int, ...] = ()
    split: str = "train"
    ood: bool = False
    seed: int | None = None  # None: a fresh random seed (recorded: each episode's reset seed is in its metadata)
    calibration: dict[str, Any] | None = None  # calibration.json's contents, stored in every episode
    # A reference calibration: the camera_pose factor is then recorded as the camera's measured move since it.
    reference_calibration: dict[str, Any] | None = None
    loop: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self) -> None:
        if (
            self.episodes < 1
            or not (math.isfinite(self.rate_hz) and self.rate_hz > 0)
            or not (math.isfinite(self.max_seconds) and self.max_seconds > 0)
        ):
            raise ConfigError("episodes must be >= 1, rate_hz and max_seconds positive")
        if self.on_interrupt not in ("keep", "discard"):
            raise ConfigError(f"on_interrupt is keep or discard, not {self.on_interrupt!r}")
        if self.seed is None:
            self.seed = int(np.random.SeedSequence().entropy % 2**31)
        if self.reference_calibration is not None and self.calibration is None:
            raise ConfigError("--reference-calibration compares with this session's calibration: give --calibration")
        unknown = [f for f in self.vary if f not in SCENE_FACTORS]
        if unknown:
            raise ConfigError(f"cannot vary {unknown}: the mock scene varies {', '.join(SCENE_FACTORS)}")
        if any(not 1 <= k <= len(self.vary) for k in self.vary_sizes):
            raise ConfigError(
                f"--vary-sizes {list(self.vary_sizes)}: each size is between 1 and the {len(self.vary)} factors "
                "of --vary"
            )


@dataclass
class SessionStats:
    """What a session did: episodes kept and discarded, attempts, frames, time, and the frames-per-second written."""

    kept: list[str] = field(default_factory=list)
    discarded: int = 0
    failures: int = 0
    attempts: int = 0
    frames: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    interrupted: bool = False
    stale_gripper: int = 0  # steps whose gripper reading failed (the last good one was recorded)

    @property
    def fps(self) -> float:
        """Frames written per second of session."""
        return self.frames / self.seconds if self.seconds else 0.0


class Screen:
    """The terminal UI: the key map (`help_lines`) and the live state, redrawn in place (ANSI), readable over SSH and by
    `tmux capture-pane`. Writes nothing when `stream` is None."""

    def __init__(self, stream: TextIO | None, title: str, help_lines: list[str] | None = None) -> None:
        self.stream = stream
        self.title = title
        self.help = help_lines or []
        self.message = ""
        self._last = 0.0

    def draw(self, lines: list[str], force: bool = False) -> None:
        """Redraw the screen with `lines` (at most every 0.2 s unless forced)."""
        if self.stream is None or (not force and time.monotonic() - self._last < 0.2):
            return
        self._last = time.monotonic()
        text = "\n".join([self.title, "", *self.help, "", *lines, "", self.message])
        self.stream.write("\x1b[H\x1b[2J" + text.replace("\n", "\r\n") + "\r\n")
        self.stream.flush()


class Session:
    """Owns the robot's control loop, the camera and the folder for a recording session."""

    def __init__(self, robot: Robot, camera: Camera, cfg: SessionConfig, screen: Screen | None = None) -> None:
        self.robot = robot
        self.camera = camera
        self.cfg = cfg
        self.folder = EpisodeFolder(cfg.out)
        self.screen = screen or Screen(None, "")
        self.stats = SessionStats()
        self.mock = isinstance(robot, MockRobot)
        self.task = PickPlaceTask(robot) if self.mock else None
        self.factors = None
        if cfg.vary and not self.mock:
            raise ConfigError("--vary needs the mock robot; on a real arm, change the scene and pass --factor")
        # Scene factors given as values (a JSON object on the command line) are applied to every mock episode.
        self.fixed = {k: v for k, v in cfg.factors.items() if self.mock and k in SCENE_FACTORS and isinstance(v, dict)}
        words = [k for k, v in cfg.factors.items() if self.mock and k in SCENE_FACTORS and not isinstance(v, dict)]
        if words:
            raise ConfigError(
                f"on the mock, {words} would be recorded but not shown: give a value the mock applies (JSON, e.g. "
                'table_texture=\'{"texture": "table_train_3"}\'), or draw them with --vary'
            )
        both = set(self.fixed) & set(cfg.vary)
        if both:
            raise ConfigError(f"{sorted(both)} given both as --factor values and in --vary: choose one")
        self.fixed_set = scene_factors(list(self.fixed)).bind(robot.model, robot.data) if self.fixed else None
        self.measured_camera = None
        if cfg.reference_calibration is not None:
            self.measured_camera = measured_camera_pose(cfg.calibration, cfg.reference_calibration)
        self.loop: ControlLoop | None = None
        self._periods: deque[float] = deque(maxlen=20)
        self._resets = 0
        self._gripper = 0.0
        self._states: deque[RobotState] = deque(maxlen=4)  # this episode's readings, for the proprio at a frame

    # ------------------------------------------------------------------ scene and loop
    def reset_scene(self) -> dict[str, Any]:
        """Mock: a fresh task layout (and factor values); the loop restarts from the arm's new state."""
        extra: dict[str, Any] = {}
        if self.loop is not None:
            self.loop.close()
            self.robot.recover()
        if self.mock:
            # From the session seed, the episode's number in the folder and the attempt: a folder recorded in several
            # sessions with one --seed, or a retried attempt, still gets a fresh layout and fresh factor values.
            words = [self.cfg.seed, self.folder.next_index(), self._resets]
            seed = int(np.random.SeedSequence(words).generate_state(1)[0])
            self._resets += 1
            layout = self.task.reset(seed, ood=self.cfg.ood)
            extra = {"reset_seed": seed, "layout": layout, "ood": self.cfg.ood}
            values = {}
            if self.fixed_set is not None:
                self.fixed_set.restore(self.robot.model, self.robot.data)
                values.update(self.fixed_set.apply(self.robot.model, self.robot.data, self.fixed))
            if self.cfg.vary:
                m, d = self.robot.model, self.robot.data
                if self.factors is not None:
                    self.factors.restore(m, d)  # back to nominal before the next draw binds to it
                self.factors = scene_factors(self.episode_factors(seed), self.cfg.split, seed).bind(m, d)
                values.update(self.factors.apply(m, d))
            extra["factor_values"] = values
        self.loop = ControlLoop(self.robot, self.cfg.loop).start()
        return extra

    def episode_factors(self, seed: int) -> tuple[str, ...]:
        """The factors one episode varies: all of cfg.vary, or a subset of a size from cfg.vary_sizes (its order)."""
        if not self.cfg.vary_sizes:
            return tuple(self.cfg.vary)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        size = int(rng.choice(self.cfg.vary_sizes))
        chosen = set(rng.choice(len(self.cfg.vary), size=size, replace=False).tolist())
        return tuple(f for i, f in enumerate(self.cfg.vary) if i in chosen)

    def factor_metadata(self, extra: dict[str, Any]) -> dict[str, Any]:
        """The factor values an episode records: the command line's, then the mock's applied ones."""
        factors = dict(self.cfg.factors)
        factors.update(extra.get("factor_values", {}))
        if self.measured_camera is not None:  # beside a value the mock applied (or one typed in), not over it
            factors["camera_pose" if "camera_pose" not in factors else "camera_pose_measured"] = self.measured_camera
        return factors

    def meta(self, extra: dict[str, Any], source: str) -> EpisodeMeta:
        """An episode's metadata from the session, the reset's extras and the action source."""
        return EpisodeMeta(
            task=self.cfg.task,
            robot="mock-xarm6" if self.mock else "xarm6",
            rate_hz=self.cfg.rate_hz,
            camera=self.camera.name,
            factors=self.factor_metadata(extra),
            calibration=self.cfg.calibration,
            kit_version=fame.__version__,
            extra={
                **{k: v for k, v in extra.items() if k != "factor_values"},
                "source": source,
                "camera_info": {k: v for k, v in self.camera.info().items() if k != "intrinsics"},
                "intrinsics": self.camera.info().get("intrinsics"),
                "robot_info": self.robot.info(),
                # The layout of the privileged-state channel (fame.data.episode.STATE_TOPIC), mock only.
                **({"state": {"source": STATE_SOURCE, "names": list(STATE_NAMES)}} if self.mock else {}),
            },
        )

    # ------------------------------------------------------------------ one step
    def observe(self) -> tuple[Frame, RobotState]:
        """The newest camera frame and the robot's state."""
        frame = self.camera.read()
        return frame, self.robot.read_state()

    def write(
        self,
        writer: EpisodeWriter,
        frame: Frame,
        state: RobotState,
        action: np.ndarray,
        proprio: np.ndarray | None = None,
        gate_weights: np.ndarray | None = None,
        sim_state: np.ndarray | None = None,
    ) -> None:
        """Log one step: frame, proprio (default: at the frame's capture stamp from `state` and the episode's earlier
        readings, as the policy runner's proprio_at; a runner passes its own), action,
        joints, TCP pose, an MoE policy's gate weights and, on the mock, the task's privileged state (default: read
        now; a runner passes the one its policy saw)."""
        if np.isfinite(state.gripper):
            self._gripper = state.gripper
        else:
            self.stats.stale_gripper += 1
        if writer.num_steps == 0:  # a new episode: the last one's readings are not this one's
            self._states.clear()
        self._states.append(state)
        writer.add_step(
            round(frame.stamp * 1e9),
            frame.image,
            # A failed gripper reading (NaN): the last good one.
            proprio_at(self._states, frame.stamp, self._gripper) if proprio is None else proprio,
            action,
            joints=state.q,
            joint_velocities=state.dq,
            tcp_pose=pose7(state.tcp_position, state.tcp_rotation),
            gate_weights=gate_weights,
            state=self.task.state_vector() if sim_state is None and self.mock else sim_state,
        )
        self.stats.frames += 1

    def pace(self, next_t: float) -> float:
        """Wait for the next step on the robot's clock; returns its time. A late step is taken late, not faked."""
        clock = self.robot.clock
        now = clock.now()
        if next_t > now:
            self.loop.wait(next_t - now)
        else:
            self.loop.wait(0.0)
        return max(next_t, clock.now() - 0.5 / self.cfg.rate_hz)

    def rate(self) -> float:
        """The recording rate achieved over the last steps (Hz)."""
        mean = float(np.mean(self._periods)) if self._periods else 0.0
        return 1.0 / mean if mean > 0 else self.cfg.rate_hz

    def abort(self, writer: EpisodeWriter | None, final: Path | None) -> None:
        """An interrupt or error during an episode: close it the way the session was told to (keep or discard)."""
        self.stats.interrupted = True
        if writer is None or final is None or writer.closed:
            return
        if self.cfg.on_interrupt == "keep":
            path = self.folder.finish(writer, final, success=None, complete=False)
            log.warning("kept the interrupted episode as %s, marked incomplete", path)
            self.stats.kept.append(str(path))
        else:
            self.folder.discard(writer)
            log.warning("discarded the interrupted episode")
            self.stats.discarded += 1

    def close(self) -> None:
        """Stop the control loop, put the mock's scene factors back to nominal (a later session on the same robot
        binds to them) and release the episode folder."""
        if self.loop is not None:
            self.loop.close()
            self.loop = None
        if self.mock:
            for applied in (self.factors, self.fixed_set):
                if applied is not None:
                    applied.restore(self.robot.model, self.robot.data)
            self.factors = None
        self.folder.close()
