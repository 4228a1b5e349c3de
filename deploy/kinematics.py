"""Pinocchio kinematics of the xArm6: TCP forward kinematics and damped-least-squares IK within the joint limits."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from deploy.model import CONTINUOUS, URDF
from fame.errors import KinematicsError

TCP_FRAME = "link_tcp"
# The gripper pointing straight down with its fingers along the base y axis: the kit's nominal grasp orientation.
DOWN = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class IKConfig:
    """Damped least squares, warm-started: converges in a few iterations near the current joints."""

    max_iterations: int = 100
    pos_tolerance: float = 1e-4  # m
    rot_tolerance: float = 1e-3  # rad
    damping: float = 1e-4  # lambda^2 of (J J^T + lambda^2 I)
    max_step: float = 0.2  # rad per iteration and joint: keeps the linearisation honest
    rot_weight: float = 0.3  # m per rad: how much an orientation error counts against a position error


@dataclass
class IKResult:
    """What IK found: joints (6,), whether they meet the tolerances, and the residuals that say how close it got."""

    q: np.ndarray
    success: bool
    pos_error: float
    rot_error: float
    iterations: int
    message: str = ""


class Kinematics:
    """The arm as pinocchio sees it (from the URDF the kit ships): FK, Jacobian and IK of the TCP frame."""

    def __init__(self, urdf: str | Path = URDF, tcp_frame: str = TCP_FRAME, limit_margin: float = 0.0) -> None:
        urdf = Path(urdf)
        if not urdf.is_file():
            raise KinematicsError(f"no URDF at {urdf}: regenerate the robot files with `python -m deploy.model`")
        self.model = pin.buildModelFromUrdf(str(urdf))
        self.data = self.model.createData()
        if not self.model.existFrame(tcp_frame):
            frames = [f.name for f in self.model.frames]
            raise KinematicsError(f"{urdf} has no frame {tcp_frame!r}; it has {frames}")
        self.tcp = self.model.getFrameId(tcp_frame)
        self.nq = self.model.nq
        self.lower = self.model.lowerPositionLimit.copy() + limit_margin
        self.upper = self.model.upperPositionLimit.copy() - limit_margin
        if np.any(self.lower >= self.upper):
            raise KinematicsError(f"limit_margin={limit_margin} rad leaves no range for some joint")

    def fresh(self) -> Kinematics:
        """The same arm with pinocchio data of its own (another thread's FK and IK must not share this one's)."""
        other = copy.copy(self)
        other.data = self.model.createData()
        return other

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and rotation (3, 3) in the base frame for joints q (6,)."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        m = self.data.oMf[self.tcp]
        return m.translation.copy(), m.rotation.copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian (6, 6): rows (v, omega) in base-aligned axes at the TCP."""
        q = np.asarray(q, float)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return pin.getFrameJacobian(self.model, self.data, self.tcp, pin.LOCAL_WORLD_ALIGNED)

    def within_limits(self, q: np.ndarray) -> bool:
        """Whether joints q (6,) lie inside the URDF's limits (with the margin)."""
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def ik(
        self,
        position: np.ndarray,
        rotation: np.ndarray | None,
        q0: np.ndarray,
        cfg: IKConfig = IKConfig(),
    ) -> IKResult:
        """Joints that put the TCP at `position` (3,) with `rotation` (3, 3; None: position only), starting from the
        current joints q0 (6,). Joint limits hold at every iteration; a joint limited to +-2pi that would run past
        its limit continues on its other winding instead. Never raises for an unreachable target: success is False
        and the message says how far off the best answer is."""
        # Per-call numpy overhead is what an iteration costs here (~40 us a one-iteration solve, pinocchio's part
        # ~5 us), so the small operations use their cheapest exact forms (sqrt of a dot for a norm, min/max for clip).
        target = np.asarray(position, float).reshape(3)
        q = np.minimum(np.maximum(np.asarray(q0, float).reshape(self.nq), self.lower), self.upper)
        rows = 6 if rotation is not None else 3
        weight = np.array([1.0, 1.0, 1.0, cfg.rot_weight, cfg.rot_weight, cfg.rot_weight])[:rows]
        rot = np.asarray(rotation, float) if rotation is not None else None
        pos_err = rot_err = math.inf
        e = np.zeros(6)
        for it in range(cfg.max_iterations + 1):
            p, r = self.fk(q)
            e[:3] = target - p
            if rot is not None:
                e[3:] = pin.log3(rot @ r.T)  # world-frame rotation from current to target
            ep, er = e[:3], e[3:]
            pos_err, rot_err = math.sqrt(ep.dot(ep)), math.sqrt(er.dot(er))
            if pos_err <= cfg.pos_tolerance and rot_err <= cfg.rot_tolerance:
                return IKResult(self._unwind(q, q0), True, pos_err, rot_err, it)
            if it == cfg.max_iterations:
                break
            j = self.jacobian(q)[:rows] * weight[:, None]
            err = e[:rows] * weight
            dq = j.T @ np.linalg.solve(j @ j.T + cfg.damping * np.eye(rows), err)
            dq = np.minimum(np.maximum(dq, -cfg.max_step), cfg.max_step)
            q = self._step(q, dq)
        return IKResult(
            q,
            False,
            pos_err,
            rot_err,
            cfg.max_iterations,
            f"IK did not converge in {cfg.max_iterations} iterations: {1000 * pos_err:.1f} mm and {rot_err:.3f} rad "
            "from the target (out of reach, beyond a joint limit, or too far from the warm start)",
        )

    def solve(self, position: np.ndarray, rotation: np.ndarray | None, q0: np.ndarray, cfg: IKConfig = IKConfig()):
        """`ik` that raises KinematicsError instead of returning a failure."""
        result = self.ik(position, rotation, q0, cfg)
        if not result.success:
            raise KinematicsError(result.message)
        return result.q

    def _step(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        q = q + dq
        for i in CONTINUOUS:  # the same joint angle, on the winding that stays inside the limits
            if q[i] > self.upper[i]:
                q[i] -= 2 * math.pi
            elif q[i] < self.lower[i]:
                q[i] += 2 * math.pi
        return np.minimum(np.maximum(q, self.lower), self.upper)

    def _unwind(self, q: np.ndarray, q0: np.ndarray) -> np.ndarray:
        """For the +-2pi joints, the winding nearest the warm start (the same TCP pose, the shortest motion)."""
        q = q.copy()
        for i in CONTINUOUS:
            for cand in (q[i] - 2 * math.pi, q[i] + 2 * math.pi):
                if self.lower[i] <= cand <= self.upper[i] and abs(cand - q0[i]) < abs(q[i] - q0[i]):
                    q[i] = cand
        return q
