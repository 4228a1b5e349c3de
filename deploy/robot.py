"""The robot interface the control loop drives, its clocks, and the in-process MuJoCo mock of the xArm6."""

from __future__ import annotations

import math
import os
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import mujoco
import numpy as np

from deploy.model import GRIPPER_MAX, JOINT_NAMES, SCENE_XML
from fame.contracts import proprio
from fame.errors import RobotError


@dataclass
class RobotState:
    """One reading of the robot: joints (6,) rad and rad/s, gripper opening (m, the distance between the fingers;
    NaN when the reading failed), TCP pose in the base frame, and the monotonic time (s, the robot's clock) it was
    taken at."""

    q: np.ndarray
    dq: np.ndarray
    gripper: float
    tcp_position: np.ndarray
    tcp_rotation: np.ndarray
    stamp: float

    def proprio(self, gripper_fallback: float = math.nan) -> np.ndarray:
        """The kit's proprioception (4,) (fame.contracts): TCP position and the opening in Meta-World's unit; a
        failed gripper reading is replaced by `gripper_fallback` (m)."""
        opening = self.gripper if math.isfinite(self.gripper) else gripper_fallback
        return proprio(self.tcp_position, opening)


class Clock(Protocol):
    """Where the control loop gets its time: the wall, or a simulation that advances when asked."""

    realtime: bool

    def now(self) -> float:
        """The current time (s)."""

    def sleep_until(self, t: float) -> None:
        """Return at time t (s): sleep on the wall clock, step the physics on a simulated one."""


class WallClock:
    """time.monotonic; sleeps coarsely, then spins the last half millisecond (sleep() alone overshoots by ~0.1 ms+)."""

    realtime = True

    def now(self) -> float:
        """time.monotonic()."""
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        """Sleep until monotonic time t (s)."""
        while True:
            left = t - time.monotonic()
            if left <= 0:
                return
            if left > 0.0005:
                time.sleep(left - 0.0005)


class SimClock:
    """Simulated time of a MockRobot: sleeping steps the physics, so a loop runs as fast as the machine allows."""

    realtime = False

    def __init__(self, robot: MockRobot) -> None:
        self._robot = robot

    def now(self) -> float:
        """The physics' time (s since reset)."""
        return self._robot.sim_time

    def sleep_until(self, t: float) -> None:
        """Step the physics until its time is t (s)."""
        self._robot.advance_to(t)


class Robot(ABC):
    """A 6-joint arm with a parallel gripper. Use it as a context manager: connect on enter, stop and disconnect on
    exit, even when the body raised."""

    name = "robot"
    max_servo_rate = 250.0  # Hz the robot accepts servo commands at
    clock: Clock

    @property
    @abstractmethod
    def servo_rate_hz(self) -> float:
        """The rate (Hz) this robot is to be servoed at: the control loop's default."""

    @abstractmethod
    def connect(self) -> None:
        """Open the connection and make the robot ready to servo."""

    @abstractmethod
    def disconnect(self) -> None:
        """Close the connection (idempotent)."""

    @abstractmethod
    def read_state(self) -> RobotState:
        """The robot's current state."""

    @abstractmethod
    def servo(self, q: np.ndarray) -> None:
        """Stream one joint target (6,) rad; the robot tracks the newest."""

    @abstractmethod
    def set_gripper(self, opening: float) -> None:
        """Gripper opening in metres, 0 (closed) .. 0.085 (open)."""

    @abstractmethod
    def stop(self) -> None:
        """Halt now and hold; servo commands are refused until `recover()`."""

    @abstractmethod
    def recover(self) -> None:
        """Clear errors and a stop, and make the robot accept servo commands again."""

    def info(self) -> dict[str, Any]:
        """What the robot says about itself (model, firmware, units) for logs and `fame-deploy doctor`."""
        return {"name": self.name}

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        finally:
            self.disconnect()


@dataclass
class MockConfig:
    """The MuJoCo mock: the scene, real time or as-fast-as-possible simulated time."""

    scene: str = str(SCENE_XML)
    realtime: bool = True
    timestep: float | None = None  # None: the scene's (2 ms)
    keyframe: str = "home"
    servo_rate_hz: float = 250.0  # the mock takes the xArm's ceiling
    max_catch_up: float = 0.5  # s of physics a real-time mock runs at once before it says it fell behind
    render_shadows: bool | None = None  # None: off on a software renderer, where shadows cost ~10x
    extra: dict[str, Any] = field(default_factory=dict)


class MockRobot(Robot):
    """The xArm6 in MuJoCo, in this process. Joint targets go to position actuators; the physics advances to the
    clock's time whenever the robot is used (wall time), or when the loop sleeps on the sim clock."""

    name = "mock"

    def __init__(self, cfg: MockConfig | None = None, model: mujoco.MjModel | None = None) -> None:
        self.cfg = cfg or MockConfig()
        if model is None:
            path = Path(self.cfg.scene)
            if not path.is_file():
                raise RobotError(f"no MuJoCo scene at {path}")
            model = mujoco.MjModel.from_xml_path(str(path))
        self.model = model
        if self.cfg.timestep:
            self.model.opt.timestep = self.cfg.timestep
        shadows = self.cfg.render_shadows
        if shadows is None:
            shadows = os.environ.get("MUJOCO_GL") != "osmesa"
        if not shadows:
            self.model.vis.quality.shadowsize = 0  # before the first render
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()  # physics and reads from several threads
        self._render_lock = threading.Lock()  # the renderers (one GL context each), used by one thread at a time
        self._joints = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._dofs = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES])
        self._lower = self.model.jnt_range[[self.model.joint(n).id for n in JOINT_NAMES], 0].copy()
        self._upper = self.model.jnt_range[[self.model.joint(n).id for n in JOINT_NAMES], 1].copy()
        self._tcp = self.model.site("tcp").id
        self._gripper_tendon = self.model.tendon("gripper_opening").id
        self._arm_act = np.array([self.model.actuator(f"act{i + 1}").id for i in range(6)])
        self._gripper_act = self.model.actuator("gripper").id
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._connected = False
        self._stopped = False
        self._t0 = 0.0
        self.clock: Clock = WallClock() if self.cfg.realtime else SimClock(self)
        self.reset()

    # ------------------------------------------------------------------ simulation
    @property
    def servo_rate_hz(self) -> float:
        """The control loop's servo rate on the mock (MockConfig.servo_rate_hz)."""
        return self.cfg.servo_rate_hz

    def reset(self, keyframe: str | None = None) -> None:
        """Back to the keyframe (physics time 0), at rest."""
        with self.lock:
            key = keyframe or self.cfg.keyframe
            mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key(key).id)
            mujoco.mj_forward(self.model, self.data)
            self.restart_clock()

    def restart_clock(self) -> None:
        """Align wall time with the physics' current time (after a reset or a pause)."""
        self._t0 = time.monotonic() - self.data.time

    @property
    def sim_time(self) -> float:
        """The physics' time (s since reset)."""
        return float(self.data.time)

    def advance_to(self, t: float) -> None:
        """Step the physics until its time reaches t (s since reset)."""
        with self.lock:
            n = int(np.ceil((t - self.data.time) / self.model.opt.timestep - 1e-9))
            for _ in range(max(0, n)):
                mujoco.mj_step(self.model, self.data)

    def _sync(self) -> None:
        if self.cfg.realtime:
            behind = (time.monotonic() - self._t0) - self.data.time
            if behind > self.cfg.max_catch_up:  # a paused process: do not replay seconds of physics at once
                self._t0 += behind - self.model.opt.timestep
            self.advance_to(time.monotonic() - self._t0)

    def render(self, camera: str, width: int, height: int) -> np.ndarray:
        """An RGB image (height, width, 3) uint8 from one of the scene's cameras, at the current physics state."""
        return self.render_stamped(camera, width, height)[0]

    def render_stamped(self, camera: str, width: int, height: int) -> tuple[np.ndarray, float]:
        """render() and the clock's time of the physics state it shows (s).

        Only the scene update holds the physics lock; the GL render (tens of ms on a software renderer) runs after
        it is released, so a servo loop on another thread is not held up by the camera."""
        with self._render_lock:
            r = self._renderers.get((width, height))
            if r is None:  # before the stamp: creating a GL context takes up to a second on a loaded machine
                r = self._renderers[(width, height)] = mujoco.Renderer(self.model, height, width)
            with self.lock:
                self._sync()
                stamp = self.clock.now()
                r.update_scene(self.data, camera)
            return r.render().copy(), stamp

    # ------------------------------------------------------------------ Robot
    def connect(self) -> None:
        """Mark the mock connected (it lives in this process)."""
        self._connected = True

    def disconnect(self) -> None:
        """Mark the mock disconnected and free its renderers."""
        self._connected = False
        with self._render_lock:
            for r in self._renderers.values():
                r.close()
            self._renderers.clear()

    def _check(self) -> None:
        if not self._connected:
            raise RobotError("the mock robot is not connected: use it as a context manager or call connect()")

    def read_state(self) -> RobotState:
        """The mock's state at the clock's time."""
        self._check()
        with self.lock:
            self._sync()
            d = self.data
            return RobotState(
                q=d.qpos[self._joints].copy(),
                dq=d.qvel[self._dofs].copy(),
                gripper=float(d.ten_length[self._gripper_tendon]),
                tcp_position=d.site_xpos[self._tcp].copy(),
                tcp_rotation=d.site_xmat[self._tcp].reshape(3, 3).copy(),
                stamp=self.clock.now(),
            )

    def servo(self, q: np.ndarray) -> None:
        """Set the arm's position targets to q (6,) rad (refused outside the limits, or when stopped)."""
        self._check()
        q = np.asarray(q, float).reshape(6)
        if not np.all(np.isfinite(q)):
            raise RobotError(f"servo target {q} is not finite")
        if np.any(q < self._lower - 1e-9) or np.any(q > self._upper + 1e-9):
            raise RobotError(f"servo target {np.round(q, 4)} is outside the joint limits")
        with self.lock:
            if self._stopped:  # checked under the lock: stop() from another thread wins
                raise RobotError("the mock robot is stopped: call recover() before streaming servo commands again")
            self._sync()
            self.data.ctrl[self._arm_act] = q

    def set_gripper(self, opening: float) -> None:
        """Set the gripper's target opening (m, clipped to 0..0.085)."""
        self._check()
        if not np.isfinite(opening):
            raise RobotError(f"gripper opening {opening} is not finite")
        with self.lock:
            self._sync()
            self.data.ctrl[self._gripper_act] = float(np.clip(opening, 0.0, GRIPPER_MAX))

    def stop(self) -> None:
        """Hold where the arm is and refuse servo commands until recover()."""
        with self.lock:
            self._sync()
            self.data.ctrl[self._arm_act] = self.data.qpos[self._joints]  # hold where it is
            self._stopped = True

    def recover(self) -> None:
        """Accept servo commands again."""
        self._stopped = False

    @property
    def stopped(self) -> bool:
        """Whether stop() latched the mock."""
        return self._stopped

    def info(self) -> dict[str, Any]:
        """What the mock says about itself (model, scene, clock, units)."""
        return {
            "name": self.name,
            "model": "xArm6 (MuJoCo mock)",
            "scene": self.cfg.scene,
            "mujoco": mujoco.__version__,
            "timestep_s": self.model.opt.timestep,
            "clock": "wall" if self.cfg.realtime else "simulated",
            "units": "radians, metres",
        }
