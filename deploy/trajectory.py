"""Jerk-limited joint trajectories with ruckig, one servo period at a time, re-targetable every cycle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError

from fame.errors import ConfigError, SafetyError

_OK = (Result.Working, Result.Finished)


@dataclass(frozen=True)
class TrajectoryLimits:
    """Per-joint limits (one value for all joints, or six). Defaults sit well inside the xArm6's joint maxima as
    UFACTORY gives them (support article "Guide to run robotic arm at the maximum speed": 180 deg/s, 1146 deg/s^2,
    28647 deg/s^3, i.e. 3.14 rad/s, 20 rad/s^2, 500 rad/s^3): 32, 20 and 40 % of them."""

    max_velocity: float | tuple[float, ...] = 1.0  # rad/s
    max_acceleration: float | tuple[float, ...] = 4.0  # rad/s^2
    # 200, not the 40 it was: a spliced reference (the spline through a policy's waypoints) asks for more jerk than
    # 40 at times, and the command trailed it by 3-23 mm p50, 48-72 mm p99 (0.1-8 and 26-33 mm at 200; 90-s traced
    # runs of the mock, README: "Executing chunks")
    max_jerk: float | tuple[float, ...] = 200.0  # rad/s^3

    def arrays(self, dof: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Velocity, acceleration and jerk limits as (dof,) arrays, checked positive and finite."""
        out = []
        for name in ("max_velocity", "max_acceleration", "max_jerk"):
            v = np.broadcast_to(np.asarray(getattr(self, name), float), (dof,)).copy()
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ConfigError(f"trajectory {name} must be positive and finite for every joint, got {v}")
            out.append(v)
        return out[0], out[1], out[2]


class JointTrajectory:
    """Online trajectory generation: each `step()` advances one period `dt` from the last *commanded* state (never the
    measured one, so measurement noise cannot enter the command), towards the latest target."""

    def __init__(
        self,
        q0: np.ndarray,
        dt: float,
        limits: TrajectoryLimits = TrajectoryLimits(),
    ) -> None:
        q0 = np.asarray(q0, float)
        self.dof = q0.size
        if dt <= 0:
            raise ConfigError(f"servo period must be positive, got {dt}")
        self.dt = dt
        self.limits = limits
        self._otg = Ruckig(self.dof, dt)
        self._inp = InputParameter(self.dof)
        self._out = OutputParameter(self.dof)
        v, a, j = limits.arrays(self.dof)
        self._inp.max_velocity, self._inp.max_acceleration, self._inp.max_jerk = v, a, j
        self.fallbacks = 0  # follow() cycles ruckig could not plan, taken as position targets at rest
        # Position limits are not ruckig's job here (the community edition ignores min/max_position): the safety
        # layer only ever gives it targets inside the limits and clips each step.
        self.reset(q0)

    def reset(self, q: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """Start again at q (6,): at rest at start-up and after a stop (from the measured joints), or moving at
        `velocity` when the safety layer shortened a step (so the motion continues instead of stopping dead)."""
        q = np.asarray(q, float).reshape(self.dof)
        v = np.zeros(self.dof) if velocity is None else np.asarray(velocity, float).reshape(self.dof)
        vmax = np.asarray(self._inp.max_velocity, float)
        v = np.clip(v, -vmax, vmax)
        self._inp.current_position = q
        self._inp.current_velocity = v
        self._inp.current_acceleration = np.zeros(self.dof)
        self._inp.target_position = q
        self._inp.target_velocity = np.zeros(self.dof)
        self._inp.target_acceleration = np.zeros(self.dof)
        self._inp.control_interface = ControlInterface.Position
        self._inp.minimum_duration = None
        self._q, self._v, self._a = q.copy(), v.copy(), np.zeros(self.dof)

    def set_target(self, q: np.ndarray) -> None:
        """Head for q (6,) and arrive at rest; may be called every cycle."""
        q = np.asarray(q, float).reshape(self.dof)
        if not np.all(np.isfinite(q)):
            raise SafetyError(f"trajectory target {q} is not finite")
        self._inp.control_interface = ControlInterface.Position
        self._inp.minimum_duration = None
        self._inp.target_position = q
        self._inp.target_velocity = np.zeros(self.dof)
        self._inp.target_acceleration = np.zeros(self.dof)

    def follow(self, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Be at the reference state (q, v, a) (6,) each one period on: the target is a moving state, not a stop.
        Where the limits allow it the step lands on the reference exactly (the duration is one period); where they
        do not (a reference faster than the limits) ruckig gets there as fast as they allow."""
        q = np.asarray(q, float).reshape(self.dof)
        if not np.all(np.isfinite(q)):
            raise SafetyError(f"trajectory reference {q} is not finite")
        vmax = np.asarray(self._inp.max_velocity, float)
        amax = np.asarray(self._inp.max_acceleration, float)
        jmax = np.asarray(self._inp.max_jerk, float)
        v = np.clip(np.asarray(v, float).reshape(self.dof), -0.99 * vmax, 0.99 * vmax)
        a = np.clip(np.asarray(a, float).reshape(self.dof), -amax, amax)
        # A target state ruckig accepts: with acceleration a the velocity passes |v| + a^2 / 2j on one side of the
        # target (after it if a speeds up, before it if a slows down), and that must stay inside the limit.
        room = np.sqrt(2 * jmax * np.maximum(0.0, vmax - np.abs(v)))
        a = np.clip(a, -room, room)
        self._inp.control_interface = ControlInterface.Position
        self._inp.minimum_duration = self.dt
        self._inp.target_position = q
        self._inp.target_velocity = v
        self._inp.target_acceleration = a

    def decelerate(self) -> None:
        """Come to rest as fast as the limits allow, wherever that is (the watchdog and soft stops)."""
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.minimum_duration = None
        self._inp.target_velocity = np.zeros(self.dof)
        self._inp.target_acceleration = np.zeros(self.dof)

    def step(self) -> np.ndarray:
        """The next commanded joints (6,), one period on."""
        # Round-off left by a finished motion (|v|, |a| ~ 1e-17) can make ruckig's step 2 fail on a trajectory that
        # is already at its target: snap it to exact rest first.
        for name in ("current_velocity", "current_acceleration"):
            x = np.asarray(getattr(self._inp, name), float)
            if np.any(x) and np.all(np.abs(x) < 1e-9):
                setattr(self._inp, name, np.zeros(self.dof))
        try:
            result = self._otg.update(self._inp, self._out)
        except RuckigError:
            result = Result.Error
        if result not in _OK and self._inp.minimum_duration is not None:
            # A moving target ruckig finds no profile to (far off, near the limits): head for its position at rest
            # this cycle instead; the next cycle gives the reference again.
            self.fallbacks += 1
            self._inp.minimum_duration = None
            self._inp.target_velocity = np.zeros(self.dof)
            self._inp.target_acceleration = np.zeros(self.dof)
        try:
            if result not in _OK:
                result = self._otg.update(self._inp, self._out)
        except RuckigError as e:  # the binding raises on some inputs instead of returning an error code
            raise SafetyError(
                f"ruckig could not plan from q={np.round(self._q, 4)} v={np.round(self._v, 4)}: {e}"
            ) from e
        if result not in _OK:
            raise SafetyError(
                f"ruckig could not plan from q={np.round(self._q, 4)} v={np.round(self._v, 4)} to "
                f"{np.round(np.asarray(self._inp.target_position), 4)}: {result.name} (a target outside the joint "
                "limits, or limits too tight to stop in time)"
            )
        self._q = np.asarray(self._out.new_position, float)
        self._v = np.asarray(self._out.new_velocity, float)
        self._a = np.asarray(self._out.new_acceleration, float)
        self._out.pass_to_input(self._inp)
        return self._q.copy()

    @property
    def position(self) -> np.ndarray:
        """The commanded joints (dof,) rad."""
        return self._q.copy()

    @property
    def velocity(self) -> np.ndarray:
        """The commanded joint velocities (dof,) rad/s."""
        return self._v.copy()

    @property
    def acceleration(self) -> np.ndarray:
        """The commanded joint accelerations (dof,) rad/s^2."""
        return self._a.copy()

    @property
    def at_rest(self) -> bool:
        """Whether velocity and acceleration are (numerically) zero."""
        return bool(np.all(np.abs(self._v) < 1e-6) and np.all(np.abs(self._a) < 1e-6))

    @property
    def target(self) -> np.ndarray:
        """The joint target (dof,) rad ruckig is heading for."""
        return np.asarray(self._inp.target_position, float).copy()
