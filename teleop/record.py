"""Recording demonstrations: a fixed-rate session that drives the control loop from a keyboard or the scripted expert
and writes one episode file per episode, losing nothing on Ctrl-C or a crash."""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

import fame
from deploy.camera import Camera, Frame
from deploy.loop import ControlLoop, LoopConfig
from deploy.robot import MockRobot, Robot, RobotState
from deploy.scene import SCENE_FACTORS, scene_factors
from deploy.task import PickPlaceTask
from fame.contracts import POLICY_RATE_HZ
from fame.data.episode import EpisodeMeta, EpisodeWriter
from fame.data.folder import EpisodeFolder
from fame.errors import ConfigError
from fame.geometry import pose7
from teleop.expert import ExpertConfig, ScriptedExpert
from teleop.keyboard import HELP, KeyboardTeleop

log = logging.getLogger(__name__)
DEFAULT_TASK = "pick up the workpiece and place it in the drawer"


@dataclass
class RecordConfig:
    """One recording session: where, how many, at what rate, and what to do with an interrupted episode."""

    out: str
    episodes: int = 1
    task: str = DEFAULT_TASK
    rate_hz: float = POLICY_RATE_HZ
    max_seconds: float = 120.0  # an episode longer than this stops (and, for the expert, counts as a failure)
    on_interrupt: str = "keep"  # keep: close the unfinished episode, marked incomplete | discard: delete it
    factors: dict[str, Any] = field(default_factory=dict)  # given on the command line: recorded (mock: applied)
    vary: tuple[str, ...] = ()  # mock only: scene factors drawn afresh for every episode
    split: str = "train"
    ood: bool = False
    seed: int | None = None  # None: a fresh random seed (recorded: each episode's reset seed is in its metadata)
    keep_failures: bool = False  # expert: failed attempts are normally deleted and retried
    max_attempts: int = 3  # expert: attempts per kept episode before giving up
    calibration: dict[str, Any] | None = None
    loop: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.rate_hz <= 0 or self.max_seconds <= 0:
            raise ConfigError("episodes must be >= 1, rate_hz and max_seconds positive")
        if self.on_interrupt not in ("keep", "discard"):
            raise ConfigError(f"on_interrupt is keep or discard, not {self.on_interrupt!r}")
        if self.seed is None:
            self.seed = int(np.random.SeedSequence().entropy % 2**31)
        unknown = [f for f in self.vary if f not in SCENE_FACTORS]
        if unknown:
            raise ConfigError(f"cannot vary {unknown}: the mock scene varies {', '.join(SCENE_FACTORS)}")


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
    """The terminal UI: the key map and the live state, redrawn in place (ANSI), readable over SSH and by
    `tmux capture-pane`. Writes nothing when `stream` is None."""

    def __init__(self, stream: TextIO | None, title: str, help_lines: list[str] | None = None) -> None:
        self.stream = stream
        self.title = title
        self.help = HELP if help_lines is None else help_lines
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

    def __init__(self, robot: Robot, camera: Camera, cfg: RecordConfig, screen: Screen | None = None) -> None:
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
        self.loop: ControlLoop | None = None
        self._periods: deque[float] = deque(maxlen=20)
        self._resets = 0
        self._gripper = 0.0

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
                self.factors = scene_factors(self.cfg.vary, self.cfg.split, seed).bind(m, d)
                values.update(self.factors.apply(m, d))
            extra["factor_values"] = values
        self.loop = ControlLoop(self.robot, self.cfg.loop).start()
        return extra

    def factor_metadata(self, extra: dict[str, Any]) -> dict[str, Any]:
        """The factor values an episode records: the command line's, then the mock's applied ones."""
        factors = dict(self.cfg.factors)
        factors.update(extra.get("factor_values", {}))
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
    ) -> None:
        """Log one step: frame, proprio (default: from `state`; a runner passes it at the frame's stamp), action,
        joints, TCP pose and an MoE policy's gate weights."""
        if np.isfinite(state.gripper):
            self._gripper = state.gripper
        else:
            self.stats.stale_gripper += 1
        writer.add_step(
            round(frame.stamp * 1e9),
            frame.image,
            # A failed gripper reading (NaN): the last good one.
            state.proprio(gripper_fallback=self._gripper) if proprio is None else proprio,
            action,
            joints=state.q,
            joint_velocities=state.dq,
            tcp_pose=pose7(state.tcp_position, state.tcp_rotation),
            gate_weights=gate_weights,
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
        """Stop the control loop and release the episode folder."""
        if self.loop is not None:
            self.loop.close()
            self.loop = None
        self.folder.close()


def record_expert(session: Session, expert_cfg: ExpertConfig | None = None) -> SessionStats:
    """The scripted expert on the mock, as fast as the simulation runs: cfg.episodes successful episodes (failed
    attempts deleted unless keep_failures), each through the same action interface a person or a policy uses."""
    cfg, stats = session.cfg, session.stats
    if not session.mock:
        raise ConfigError("the scripted expert needs the mock robot (it reads the task's privileged state)")
    expert = ScriptedExpert(session.task, expert_cfg or ExpertConfig(rate_hz=cfg.rate_hz), seed=cfg.seed)
    t0, c0 = time.perf_counter(), time.process_time()
    dt = 1.0 / cfg.rate_hz
    try:
        kept = 0
        while kept < cfg.episodes:
            if stats.attempts >= cfg.episodes * cfg.max_attempts:
                raise ConfigError(f"the expert failed {stats.failures} of {stats.attempts} attempts; giving up")
            stats.attempts += 1
            extra = session.reset_scene()
            expert.reset()
            writer, final = session.folder.open(session.meta(extra, "scripted"))
            try:
                next_t = session.robot.clock.now()
                steps = int(cfg.max_seconds * cfg.rate_hz)
                for _ in range(steps):
                    frame, state = session.observe()
                    action = expert.act(state)
                    session.loop.command(action)
                    session.write(writer, frame, state, action)
                    if expert.done:
                        break
                    next_t = session.pace(next_t + dt)
                success = session.task.success()
                if success or cfg.keep_failures:
                    stats.kept.append(str(session.folder.finish(writer, final, success)))
                    kept += int(success or cfg.keep_failures)
                else:
                    session.folder.discard(writer)
                    stats.discarded += 1
                stats.failures += int(not success)
            except BaseException:
                session.abort(writer, final)
                raise
            session.screen.draw([f"expert: {kept}/{cfg.episodes} kept, {stats.failures} failed"], force=True)
    finally:
        stats.seconds += time.perf_counter() - t0
        stats.cpu_seconds += time.process_time() - c0
        session.close()
    return stats


def record_keyboard(session: Session, teleop: KeyboardTeleop) -> SessionStats:
    """A person at the keyboard: moves the arm at any time, Enter starts and stops an episode, y/n/x keep it as a
    success or failure or discard it; ends after cfg.episodes kept episodes or on quit."""
    cfg, stats, screen = session.cfg, session.stats, session.screen
    dt = 1.0 / cfg.rate_hz
    t0, c0 = time.perf_counter(), time.process_time()
    state_name = "idle"
    writer: EpisodeWriter | None = None
    final: Path | None = None
    extra = session.reset_scene()
    started = 0.0
    frames = 0
    try:
        next_t = session.robot.clock.now()
        last_t = None
        while True:
            action, commands = teleop.step()
            frame, robot_state = session.observe()
            now = frame.stamp
            tick = session.robot.clock.now()  # the loop's own pace, whatever clock the camera stamps with
            if last_t is not None:
                session._periods.append(tick - last_t)
            last_t = tick
            if "quit" in commands:
                if writer is not None:
                    raise KeyboardInterrupt  # handled as an interrupt of the open episode
                break
            if state_name == "idle" and "record" in commands:
                if session.mock and (stats.kept or stats.discarded):  # a fresh layout for every further episode
                    extra = session.reset_scene()
                    frame, robot_state = session.observe()
                    now, next_t, last_t = frame.stamp, session.robot.clock.now(), None
                writer, final = session.folder.open(session.meta(extra, "keyboard"))
                state_name, started, frames = "recording", now, 0
            elif state_name == "recording" and "record" in commands:
                state_name = "review"
            elif state_name == "review" and any(c in commands for c in ("success", "failure", "discard")):
                if "discard" in commands:
                    session.folder.discard(writer)
                    stats.discarded += 1
                    screen.message = "discarded: press Enter to record it again"
                else:
                    ok = "success" in commands
                    path = session.folder.finish(writer, final, ok)
                    stats.kept.append(str(path))
                    screen.message = f"saved {path.name} ({'success' if ok else 'failure'})"
                writer, state_name = None, "idle"
                if len(stats.kept) >= cfg.episodes:
                    break
            session.loop.command(action if state_name != "review" else np.array([0, 0, 0, action[3], *action[4:]]))
            if state_name == "recording":
                session.write(writer, frame, robot_state, action)
                frames += 1
                if now - started > cfg.max_seconds:
                    state_name = "review"
                    screen.message = f"stopped at {cfg.max_seconds:.0f} s: y/n/x"
            rate = session.rate()
            slow = rate < 0.95 * cfg.rate_hz
            number = int(final.stem.split("_")[-1]) if writer else session.folder.next_index()
            screen.draw(
                [
                    f"state: {state_name.upper():<10} episode {number}   kept {len(stats.kept)}/{cfg.episodes}",
                    f"elapsed {now - started if writer else 0.0:6.1f} s   frames {frames if writer else 0}"
                    f"   rate {rate:5.1f} Hz (declared {cfg.rate_hz:.0f})"
                    + ("   SLOW: stamps are the true capture times" if slow else ""),
                    f"speed {100 * teleop.speed:.1f} cm/s   gripper {'CLOSED' if teleop.gripper > 0 else 'open'}"
                    f" ({1000 * robot_state.gripper:.0f} mm)   moving {'yes' if teleop.moving else 'no'}",
                    f"TCP {np.round(robot_state.tcp_position, 3).tolist()} m   safety {session.loop.interventions}",
                ]
            )
            next_t = session.pace(next_t + dt)
    except BaseException:
        session.abort(writer, final)
        raise
    finally:
        stats.seconds += time.perf_counter() - t0
        stats.cpu_seconds += time.process_time() - c0
        session.close()
    return stats
